"""The one error hierarchy of flexfence (ARCHITECTURE.md, Errors).

Messages say what was wrong, where (file, key, byte offset) and what to do.
The CLI prints them without a traceback and exits non-zero.
"""


class FlexfenceError(Exception):
    """Base of every error flexfence raises on purpose."""


class ConfigError(FlexfenceError):
    """A configuration or scenario file is malformed or holds an invalid value."""


class DeviceError(FlexfenceError):
    """A camera or robot device failed or reported an error."""


class ProtocolError(FlexfenceError):
    """A message on a link could not be parsed or broke the protocol."""


class CalibrationError(FlexfenceError):
    """Calibration input is insufficient or degenerate."""


class DataFileError(FlexfenceError):
    """A data file (recording, background, calibration) is malformed or does not match."""


class NotBuiltError(FlexfenceError, NotImplementedError):
    """A part of the system that is specified but not built yet."""
