"""Calibration file: round trip, transform recomputed on load, refusal of mismatches."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from flexfence.errors import DataFileError
from flexfence.frames import CameraModel
from flexfence.geometry import calibration_file as cf
from flexfence.geometry.calibration_file import (
    CalibrationRecord,
    load_calibration,
    save_calibration,
)
from flexfence.geometry.transforms import apply_transform, invert_transform, make_transform

ROBOT = np.array([[1.05, 0.75, 0.06], [1.05, -0.75, 0.06], [0.35, 0.95, 0.06], [0.2, 0.1, 1.3]])
T_TRUE = make_transform(Rotation.from_rotvec([0.1, 2.9, 0.0]).as_matrix(), [2.0, 0.0, 4.12])
CAMERA = CameraModel.from_fov(176, 144, 47.5, 39.6, camera_id="cam0")


def record(method: str = "least-squares", n: int = 4) -> CalibrationRecord:
    rng = np.random.default_rng(0)
    camera_points = apply_transform(invert_transform(T_TRUE), ROBOT[:n])
    return CalibrationRecord(
        camera_id="cam0",
        width_px=176,
        height_px=144,
        method=method,
        points_camera_m=camera_points + rng.normal(0, 0.001, camera_points.shape),
        points_robot_m=ROBOT[:n],
        pixels_rc=rng.uniform(0, 100, (n, 2)),
        marker_radius_m=0.06,
        n_frames=500,
        base_centre_rc=(45.9, 88.0),
        base_radius_px=12.3,
        created_s=1.7e9,
    )


@pytest.mark.parametrize(("method", "n"), [("least-squares", 4), ("three-point", 3)])
def test_round_trip_recomputes_the_same_transform(tmp_path: Path, method: str, n: int) -> None:
    original = record(method, n)
    path = save_calibration(original, tmp_path / "sub" / "calibration.json")
    loaded = load_calibration(path, CAMERA)
    np.testing.assert_array_equal(loaded.points_camera_m, original.points_camera_m)
    np.testing.assert_array_equal(loaded.pixels_rc, original.pixels_rc)
    np.testing.assert_allclose(loaded.T_robot_camera, original.T_robot_camera, atol=1e-15)
    assert np.linalg.norm(loaded.T_robot_camera[:3, 3] - T_TRUE[:3, 3]) < 0.02
    assert (loaded.camera_id, loaded.width_px, loaded.height_px) == ("cam0", 176, 144)
    assert loaded.base_centre_rc == (45.9, 88.0) and loaded.base_radius_px == 12.3
    assert loaded.created_s == 1.7e9 and loaded.method == method and loaded.n_frames == 500
    document = json.loads(path.read_text())
    assert document["format_version"] == cf.FORMAT_VERSION and len(document["sha256"]) == 64
    assert [p.name for p in path.parent.iterdir()] == ["calibration.json"]  # no temp file left


def test_file_of_another_camera_or_resolution_is_refused(tmp_path: Path) -> None:
    path = save_calibration(record(), tmp_path / "c.json")
    other_id = CameraModel.from_fov(176, 144, 47.5, 39.6, camera_id="cam1")
    with pytest.raises(DataFileError, match="belongs to camera 'cam0', not 'cam1'"):
        load_calibration(path, other_id)
    other_size = CameraModel.from_fov(320, 240, 47.5, 39.6, camera_id="cam0")
    with pytest.raises(DataFileError, match=r"176x144 px.*320x240"):
        load_calibration(path, other_size)


def test_corrupt_edited_and_foreign_files_are_refused(tmp_path: Path) -> None:
    path = save_calibration(record(), tmp_path / "c.json")
    document = json.loads(path.read_text())
    edited = dict(document)
    edited["points_camera_m"] = (np.array(document["points_camera_m"]) + 0.01).tolist()
    (tmp_path / "edited.json").write_text(json.dumps(edited))
    with pytest.raises(DataFileError, match="checksum mismatch"):
        load_calibration(tmp_path / "edited.json")

    # A consistent checksum but a stored matrix that the points do not give.
    forged = {k: v for k, v in document.items() if k != "sha256"}
    forged["T_robot_camera"] = np.eye(4).tolist()
    forged["sha256"] = cf._checksum(forged)
    (tmp_path / "forged.json").write_text(json.dumps(forged))
    with pytest.raises(DataFileError, match="does not match the one recomputed"):
        load_calibration(tmp_path / "forged.json")

    newer = {k: v for k, v in document.items() if k != "sha256"}
    newer["format_version"] = 99
    (tmp_path / "newer.json").write_text(json.dumps(newer))
    with pytest.raises(DataFileError, match="version 99"):
        load_calibration(tmp_path / "newer.json")

    (tmp_path / "broken.json").write_text('{"kind": ')
    with pytest.raises(DataFileError, match="not valid JSON at line 1"):
        load_calibration(tmp_path / "broken.json")
    (tmp_path / "other.json").write_text('{"kind": "something"}')
    with pytest.raises(DataFileError, match="not a flexfence calibration"):
        load_calibration(tmp_path / "other.json")
    with pytest.raises(DataFileError, match="not found"):
        load_calibration(tmp_path / "missing.json")


def test_degenerate_stored_points_are_a_data_file_error(tmp_path: Path) -> None:
    path = save_calibration(record(), tmp_path / "c.json")
    document = json.loads(path.read_text())
    del document["sha256"]
    line = [[0.0, 0.0, 1.0], [0.1, 0.0, 1.0], [0.2, 0.0, 1.0], [0.3, 0.0, 1.0]]
    document["points_camera_m"] = line
    document["sha256"] = cf._checksum(document)
    path.write_text(json.dumps(document))
    with pytest.raises(DataFileError, match=r"give no transform.*collinear"):
        load_calibration(path)


def test_record_checks_its_shapes() -> None:
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        CalibrationRecord(
            "cam0",
            176,
            144,
            "least-squares",
            ROBOT,
            ROBOT[:3],
            np.zeros((4, 2)),
            0.0,
            1,
            (0.0, 0.0),
            1.0,
        )
    with pytest.raises(ValueError, match="method"):
        CalibrationRecord(
            "cam0", 176, 144, "magic", ROBOT, ROBOT, np.zeros((4, 2)), 0.0, 1, (0.0, 0.0), 1.0
        )
