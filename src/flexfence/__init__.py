"""flexfence: a flexible fence for an industrial robot arm watched by depth cameras.

The system of the 2009 thesis "Industrial jointed arm robot evading dynamic
objects" (``shared/spec/thesis.txt``), rebuilt as a package.
"""

from flexfence.errors import (
    CalibrationError,
    ConfigError,
    DataFileError,
    DeviceError,
    FlexfenceError,
    ProtocolError,
)

__version__ = "0.1.0"

__all__ = [
    "CalibrationError",
    "ConfigError",
    "DataFileError",
    "DeviceError",
    "FlexfenceError",
    "ProtocolError",
    "__version__",
]
