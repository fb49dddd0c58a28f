"""RealSense through the real SDK: depth frames pushed into ``rs.software_device`` come out
of :class:`~flexfence.sensors.devices.realsense.RealSenseSource` as radial distance that the
fence's perception finds an object in."""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import pytest

from flexfence.config import PerceptionConfig
from flexfence.errors import DeviceError
from flexfence.frames import CameraModel
from flexfence.perception.background import BackgroundBuilder
from flexfence.perception.pipeline import PerceptionPipeline
from flexfence.sensors.depth import DeviceFrame, ray_scale

# --- RealSense through the SDK's software device -------------------------------------------

rs: Any = pytest.importorskip(
    "pyrealsense2",
    reason="the realsense extra is not installed (pip install -e '.[realsense]'; make test does)",
)


class SoftwareRealSense:
    """An ``rs.software_device`` with one z16 depth stream of ``camera``'s intrinsics."""

    def __init__(self, camera: CameraModel, serial: str, fps: int = 10) -> None:
        self.device = rs.software_device()
        self.device.register_info(rs.camera_info.serial_number, serial)
        self.sensor = self.device.add_sensor("Depth")
        intrinsics = rs.intrinsics()
        intrinsics.width, intrinsics.height = camera.width_px, camera.height_px
        intrinsics.fx, intrinsics.fy = camera.fx, camera.fy
        intrinsics.ppx, intrinsics.ppy = camera.cx - 0.5, camera.cy - 0.5  # centres at integers
        intrinsics.model = rs.distortion.none
        intrinsics.coeffs = [0.0] * 5
        stream = rs.video_stream()
        stream.type, stream.index, stream.uid = rs.stream.depth, 0, 0
        stream.width, stream.height, stream.fps = camera.width_px, camera.height_px, fps
        stream.bpp, stream.fmt, stream.intrinsics = 2, rs.format.z16, intrinsics
        self.profile = self.sensor.add_video_stream(stream).as_video_stream_profile()
        self.sensor.add_read_only_option(rs.option.depth_units, 0.001)
        self.number = 0
        self._keep: list[np.ndarray] = []

    def push(self, depth_mm: np.ndarray) -> None:
        pixels = np.ascontiguousarray(depth_mm, np.uint16)
        self._keep.append(pixels)  # the SDK reads the buffer after the call returns
        self.number += 1
        frame = rs.software_video_frame()
        frame.pixels = pixels
        frame.stride, frame.bpp = pixels.shape[1] * 2, 2
        frame.timestamp = time.time() * 1000.0
        frame.domain = rs.timestamp_domain.system_time
        frame.frame_number = self.number
        frame.profile = self.profile
        self.sensor.on_video_frame(frame)


@pytest.fixture
def cam0() -> CameraModel:
    """The overhead camera's resolution with intrinsics the SDK stores exactly (float32)."""
    return CameraModel(176, 144, 200.0, 200.0, 88.0, 72.0, "cam0")


def floor_depth_mm(camera: CameraModel, box: bool) -> np.ndarray:
    """The overhead camera's z-depth (mm) of a floor 4.12 m below, optionally with a box
    (1.1 m high, in the middle of the image), and one pixel without a measurement."""
    z = np.full(camera.shape, 4120.0)
    if box:
        z[60:84, 80:100] = 3020.0
    z[0, 0] = 0.0
    return np.rint(z).astype(np.uint16)


def test_realsense_frames_through_the_sdk_are_perceived(cam0: CameraModel) -> None:
    from flexfence.sensors.devices.realsense import RealSenseSource

    device = SoftwareRealSense(cam0, "RS-0042")
    source = RealSenseSource(
        "cam0", width_px=176, height_px=144, frame_rate_hz=10.0, device=device.device
    )
    with source:
        assert source.camera == cam0  # the stream's intrinsics, pixel centres at +0.5
        assert source.serial == "RS-0042"
        builder = BackgroundBuilder(cam0, 5)
        for _ in range(5):
            device.push(floor_depth_mm(cam0, box=False))
            frame = source.read(timeout_s=2.0)
            builder.add(frame.distance, frame.amplitude)
        background = builder.finish(created_s=0.0)
        device.push(floor_depth_mm(cam0, box=True))
        before = time.monotonic()
        frame = source.read(timeout_s=2.0)
    assert isinstance(frame, DeviceFrame)
    assert frame.serial == "RS-0042" and frame.camera == cam0 and frame.camera_id == "cam0"
    assert frame.seq == 6 and frame.timestamp <= before + 1e-3
    assert np.isnan(frame.distance[0, 0])  # the device's 0: no measurement
    scale = ray_scale(cam0)
    assert frame.distance[143, 175] == pytest.approx(4.12 * scale[143, 175], rel=1e-5)
    assert frame.distance[72, 90] == pytest.approx(3.02 * scale[72, 90], rel=1e-5)

    pipeline = PerceptionPipeline(
        cam0, background, config=PerceptionConfig.model_validate({"robot_method": "thesis"})
    )
    result = pipeline.process(frame)
    assert result.object_count == 1
    assert result.intrusion[60:84, 80:100].mean() > 0.9
    outside = result.intrusion.copy()
    outside[58:86, 78:102] = False
    assert not outside.any()


def test_realsense_refuses_a_mode_the_device_lacks(cam0: CameraModel) -> None:
    from flexfence.sensors.devices.realsense import RealSenseSource

    device = SoftwareRealSense(cam0, "RS-0042")
    source = RealSenseSource(
        "cam0", width_px=640, height_px=480, frame_rate_hz=30.0, device=device.device
    )
    with pytest.raises(DeviceError, match=r"no z16 depth mode 640x480@30.*176x144@10"):
        source.connect()


def test_realsense_without_a_device_says_so(cam0: CameraModel) -> None:
    from flexfence.sensors.devices.realsense import RealSenseSource

    source = RealSenseSource("cam0", width_px=176, height_px=144, frame_rate_hz=10.0, serial="X")
    if len(rs.context().query_devices()) == 0:
        with pytest.raises(DeviceError, match="no RealSense device connected"):
            source.connect()
    else:  # pragma: no cover - a machine with a camera plugged in
        with pytest.raises(DeviceError, match="no RealSense with serial X"):
            source.connect()


def test_flexfence_run_on_a_realsense_needs_the_controller_and_the_device(tmp_path) -> None:
    from flexfence.config import CellConfig
    from flexfence.errors import ConfigError
    from flexfence.runtime.source_command import run_on_source
    from flexfence.sim.scenario import load_builtin

    cell = CellConfig.model_validate({"cameras": [{"id": "cam0", "type": "realsense"}]})

    def run(robot: tuple[str, int] | None) -> None:
        run_on_source(
            cell,
            load_builtin("shift"),
            "realsense",
            None,
            "combined",
            robot,
            tmp_path,
            None,
            1.0,
            json_=True,
            echo=print,
            out=print,
        )

    with pytest.raises(ConfigError, match="needs the real controller: give --robot HOST:PORT"):
        run(None)
    if len(rs.context().query_devices()) == 0:
        with pytest.raises(DeviceError, match="camera cam0: no RealSense device connected"):
            run(("127.0.0.1", 9))
