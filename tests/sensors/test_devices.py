"""Device sources: RealSense through the real SDK's software device; the ifm and Orbbec
conversions on the frame layouts their documentation gives; a missing SDK names its extra."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from flexfence.errors import DeviceError
from flexfence.frames import CameraModel
from flexfence.sensors.depth import depth_to_radial, ray_scale
from flexfence.sensors.devices.ifm import camera_from_intrinsic_calib, convert_ifm
from flexfence.sensors.devices.orbbec import convert_orbbec

# --- the conversion every z-depth device shares ------------------------------------------


def test_z_depth_becomes_the_length_of_each_pixels_ray() -> None:
    camera = CameraModel(8, 6, 5.0, 5.0, 4.0, 3.0, "cam0")
    z = np.full((6, 8), 2000, np.uint16)
    z[2, 3] = 0
    radial = depth_to_radial(z, camera, scale_m=1e-3)
    # A point at z = 2 m on pixel (0, 0)'s ray, projected back: its distance from the centre.
    ray = np.array([(0.5 - 4.0) / 5.0, (0.5 - 3.0) / 5.0, 1.0])
    assert radial[0, 0] == pytest.approx(2.0 * np.linalg.norm(ray), rel=1e-6)
    points = camera.to_points(radial)
    assert np.nanmax(np.abs(points[..., 2] - 2.0)) < 1e-5  # every valid point is at z = 2 m
    assert np.isnan(radial[2, 3]) and np.isnan(radial).sum() == 1
    with pytest.raises(ValueError, match="does not match camera"):
        depth_to_radial(np.zeros((5, 8), np.uint16), camera)


# --- ifm O3R / O3D -----------------------------------------------------------------------


def test_ifm_o3r_radial_distance_confidence_and_amplitude() -> None:
    """O3R 3D head: 172 x 224 float32 metres (already radial), invalid 0, confidence bit 0
    set on invalid pixels, float32 normalised amplitude (ifm3d buffer documentation)."""
    camera = CameraModel(224, 172, 127.0, 127.0, 112.0, 86.0, "cam0")
    distance = np.full((172, 224), 3.25, np.float32)
    distance[5, 6] = 0.0
    confidence = np.zeros((172, 224), np.uint16)
    confidence[10, 11] = 0b1001  # invalid (bit 0) because of low amplitude (bit 3)
    confidence[12, 13] = 0b110000  # only the exposure-time bits: valid
    amplitude = np.full((172, 224), 812.6, np.float32)
    radial, amp = convert_ifm(distance, camera, amplitude=amplitude, confidence=confidence)
    assert radial.dtype == np.float32 and amp.dtype == np.uint16
    assert radial[0, 0] == np.float32(3.25)  # no z-to-radial conversion: it is radial
    assert np.isnan(radial[5, 6]) and np.isnan(radial[10, 11])
    assert radial[12, 13] == np.float32(3.25)
    assert np.isnan(radial).sum() == 2
    assert amp[0, 0] == 813


def test_ifm_o3d_millimetres_and_intrinsics() -> None:
    """O3D: 132 x 176 uint16 millimetres, uint8 confidence; INTRINSIC_CALIB: model id then
    fx, fy, mx, my, ..."""
    calib = np.array([0.0, 140.0, 141.0, 88.0, 66.0, 0.0] + [0.0] * 27, np.float32)
    camera = camera_from_intrinsic_calib(calib, 176, 132, "cam0")
    assert (camera.fx, camera.fy, camera.cx, camera.cy) == (140.0, 141.0, 88.0, 66.0)
    distance = np.full((132, 176), 2710, np.uint16)
    distance[0, :] = 0
    confidence = np.zeros((132, 176), np.uint8)
    confidence[50, 50] = 1
    radial, amp = convert_ifm(distance, camera, confidence=confidence)
    assert radial[100, 100] == pytest.approx(2.71)
    assert np.isnan(radial[0]).all() and np.isnan(radial[50, 50])
    assert not amp.any()  # no amplitude given: zeros
    with pytest.raises(DeviceError, match="expected float32 or uint16"):
        convert_ifm(distance.astype(np.int32), camera)


# --- Orbbec --------------------------------------------------------------------------------


@pytest.mark.parametrize("scale_mm", [1.0, 0.125])
def test_orbbec_y16_depth_becomes_radial_distance(scale_mm: float) -> None:
    """Y16 depth: uint16 z in units of the frame's depth scale (mm), 0 = no measurement;
    640 x 480 with the stream's intrinsics (pixel centres at integers)."""
    from types import SimpleNamespace

    from flexfence.sensors.devices.orbbec import camera_from_intrinsic

    intrinsic = SimpleNamespace(fx=475.0, fy=475.0, cx=319.5, cy=239.5, width=640, height=480)
    camera = camera_from_intrinsic(intrinsic, "cam0")
    assert (camera.cx, camera.cy) == (320.0, 240.0)
    counts = np.full((480, 640), round(3500 / scale_mm), np.uint16)
    counts[100:110, 200:210] = 0
    radial = convert_orbbec(counts, camera, scale_mm)
    assert radial[240, 320] == pytest.approx(3.5 * ray_scale(camera)[240, 320], rel=1e-6)
    assert radial[0, 0] == pytest.approx(3.5 * ray_scale(camera)[0, 0], rel=1e-6)
    assert radial[0, 0] > 3.5 * 1.1  # the image corner's ray is much longer than its z
    assert np.isnan(radial[100:110, 200:210]).all() and np.isnan(radial).sum() == 100
    with pytest.raises(DeviceError, match="expected uint16"):
        convert_orbbec(counts.astype(np.float32), camera, scale_mm)


# --- without the SDKs ------------------------------------------------------------------------


def test_a_missing_sdk_names_the_extra_and_the_base_install_needs_none(tmp_path: Path) -> None:
    code = (
        "import sys\n"
        "for sdk in ('pyrealsense2', 'ifm3dpy', 'pyorbbecsdk'):\n"
        "    sys.modules[sdk] = None  # as if not installed\n"
        "import flexfence.cli, flexfence.sensors.devices.realsense, "
        "flexfence.sensors.devices.ifm, flexfence.sensors.devices.orbbec\n"
        "from flexfence.config import CameraConfig\n"
        "from flexfence.errors import DeviceError\n"
        "from flexfence.sensors.devices import open_device\n"
        "for kind in ('realsense', 'ifm', 'orbbec'):\n"
        "    try:\n"
        "        open_device(CameraConfig(type=kind))\n"
        "    except DeviceError as exc:\n"
        "        print(exc)\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=False
    )
    assert out.returncode == 0, out.stderr
    lines = out.stdout.splitlines()
    assert len(lines) == 3
    for line, extra in zip(lines, ("realsense", "ifm", "orbbec"), strict=True):
        assert f"pip install 'flexfence[{extra}]'" in line


def test_flexfence_run_on_a_device_without_its_sdk_exits_2(tmp_path: Path) -> None:
    try:
        import pyorbbecsdk  # noqa: F401
    except ImportError:
        pass
    else:  # pragma: no cover - a machine with the orbbec extra
        pytest.skip("the orbbec extra is installed here: its absence cannot be shown")
    config = tmp_path / "cell.toml"
    config.write_text('[[cameras]]\nid = "cam0"\ntype = "orbbec"\n')
    out = subprocess.run(
        [sys.executable, "-m", "flexfence.cli", "run", "--config", str(config)],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
        cwd=tmp_path,
    )
    assert out.returncode == 2
    assert "pip install 'flexfence[orbbec]'" in out.stderr and "Traceback" not in out.stderr


def test_orbbec_without_a_device_says_so() -> None:
    pytest.importorskip("pyorbbecsdk", reason="the orbbec extra is not installed")
    from flexfence.sensors.devices.orbbec import OrbbecSource

    source = OrbbecSource("cam0", width_px=640, height_px=480, frame_rate_hz=30.0)
    with pytest.raises(DeviceError, match="no Orbbec device connected"):
        source.connect()
