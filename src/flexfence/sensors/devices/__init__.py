"""Real depth cameras behind :class:`~flexfence.sensors.base.FrameSource`, each from an
optional extra (docs/cameras.md).

``cameras[k].type`` selects the source: ``simulated`` (the simulated cell), ``replay``
(an MCAP recording) or a device type of :data:`DEVICE_TYPES`. A device type whose SDK is
not installed is refused with the extra to install; the base install needs none of them.
"""

from __future__ import annotations

import importlib
from pathlib import Path
from types import ModuleType

from flexfence.config import CameraConfig, CellConfig
from flexfence.errors import ConfigError, DeviceError
from flexfence.sensors.base import FrameSource

DEVICE_TYPES: dict[str, tuple[str, str, str]] = {
    # type: (flexfence module, SDK module, extra)
    "realsense": ("flexfence.sensors.devices.realsense", "pyrealsense2", "realsense"),
    "ifm": ("flexfence.sensors.devices.ifm", "ifm3dpy", "ifm"),
    "orbbec": ("flexfence.sensors.devices.orbbec", "pyorbbecsdk", "orbbec"),
}
"""Each device type of ``cameras.type``: its module here, its SDK's module, its extra."""


def require_sdk(kind: str) -> ModuleType:
    """The SDK module of device type ``kind``; a :class:`DeviceError` naming the extra to
    install when it is missing or does not load."""
    _, sdk, extra = DEVICE_TYPES[kind]
    try:
        return importlib.import_module(sdk)
    except ImportError as exc:
        raise DeviceError(
            f"cameras type {kind!r} needs the {sdk} SDK: pip install 'flexfence[{extra}]' ({exc})"
        ) from None


def open_device(camera: CameraConfig) -> FrameSource:
    """The frame source of a device camera (not yet connected; ``connect()`` opens it)."""
    if camera.type not in DEVICE_TYPES:
        raise ConfigError(f"camera {camera.id!r}: type {camera.type!r} is not a device type")
    require_sdk(camera.type)
    module = importlib.import_module(DEVICE_TYPES[camera.type][0])
    source: FrameSource = module.open_source(camera)
    return source


def camera_source_kind(config: CellConfig, replay: Path | None) -> tuple[str, Path | None]:
    """Which source a run uses: ``("simulated", None)``, ``("replay", FILE)`` or
    ``(DEVICE_TYPE, None)``; a :class:`ConfigError` for a combination that cannot run.

    ``replay``: ``flexfence run --replay FILE``, which plays FILE whatever the config says.
    """
    if replay is not None:
        return "replay", replay
    kinds = {camera.type for camera in config.cameras}
    if kinds == {"simulated"}:
        return "simulated", None
    if len(kinds) > 1:
        raise ConfigError(
            "cameras: every camera of a cell needs the same type, got "
            + ", ".join(f"{c.id} {c.type}" for c in config.cameras)
        )
    kind = kinds.pop()
    if kind == "replay":
        files = {camera.replay_file for camera in config.cameras}
        if None in files or len(files) != 1:
            raise ConfigError(
                "cameras: type 'replay' needs one replay_file = 'RECORDING.mcap' for every "
                "camera (the recording holds them all), or flexfence run --replay FILE"
            )
        (path,) = files
        assert path is not None
        return "replay", path
    require_sdk(kind)
    if len(config.cameras) > 1:
        raise ConfigError(
            f"cameras: a live run on {kind} devices takes one camera; the config has "
            f"{len(config.cameras)}"
        )
    return kind, None
