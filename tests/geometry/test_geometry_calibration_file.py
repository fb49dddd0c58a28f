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


# --- the predicted error and the tolerance ----------------------------------------------

SPREAD = np.array(
    [[x, y, z] for x in (0.3, 1.2) for y in (-0.8, 0.8) for z in (0.4, 1.4)] + [[0.7, 0.0, 0.9]]
)


def noisy_record(sigma_m: float, rng: np.random.Generator, robot: np.ndarray) -> CalibrationRecord:
    camera = apply_transform(invert_transform(T_TRUE), robot)
    return CalibrationRecord(
        camera_id="cam1",
        width_px=176,
        height_px=144,
        method="least-squares",
        points_camera_m=camera + rng.normal(0.0, sigma_m, camera.shape),
        points_robot_m=robot,
        pixels_rc=np.zeros((len(robot), 2)),
        marker_radius_m=0.1,
        n_frames=50,
        base_centre_rc=(0.0, 0.0),
        base_radius_px=1.0,
    )


def true_workspace_error_m(record: CalibrationRecord) -> float:
    grid = cf.workspace_grid_m()
    mapped = apply_transform(record.T_robot_camera, apply_transform(invert_transform(T_TRUE), grid))
    return float(np.max(np.linalg.norm(mapped - grid, axis=1)))


def test_predicted_error_bounds_the_true_error_at_its_confidence() -> None:
    """Independent noise on every point: the bound holds in (about) 99.9 % of fits."""
    rng = np.random.default_rng(5)
    ratios = []
    for _ in range(300):
        r = noisy_record(0.002, rng, SPREAD)
        ratios.append(true_workspace_error_m(r) / r.predicted_error_m)
    ratios_array = np.array(ratios)
    assert np.count_nonzero(ratios_array > 1.0) <= 2  # 0.3 expected at 99.9 %
    # conservative, yet not by orders of magnitude: typically 3-6 times the true error
    assert 0.1 < float(np.median(ratios_array)) < 0.5


def test_predicted_error_grows_with_noise_and_with_fewer_or_clustered_points() -> None:
    rng = np.random.default_rng(1)
    base = noisy_record(0.002, np.random.default_rng(1), SPREAD).predicted_error_m
    assert noisy_record(0.0, rng, SPREAD).predicted_error_m < 1e-9
    assert noisy_record(0.006, np.random.default_rng(1), SPREAD).predicted_error_m > 2.5 * base
    clustered = 0.7 + 0.25 * (SPREAD - SPREAD.mean(axis=0))
    assert noisy_record(0.002, np.random.default_rng(1), clustered).predicted_error_m > 2 * base
    assert cf.confidence_factor(4) > cf.confidence_factor(8) > cf.confidence_factor(40)
    assert cf.confidence_factor(2) == float("inf")


def test_a_record_above_the_tolerance_is_refused_with_its_figure() -> None:
    good = noisy_record(0.0005, np.random.default_rng(2), SPREAD)
    bad = noisy_record(0.005, np.random.default_rng(2), SPREAD)
    assert good.predicted_error_m < 0.01 < bad.predicted_error_m
    assert good.check_tolerance(0.01) is None
    reason = bad.check_tolerance(0.01)
    assert reason is not None
    figure = f"{bad.predicted_error_m * 1e3:.1f} mm"
    assert reason.startswith(f"calibration of cam1 refused: predicted error {figure} above")
    assert "10 mm tolerance (perception.calibration_error_m)" in reason
    assert "flexfence calibrate --method auto --camera cam1" in reason
    # the figure's own tolerance passes it
    assert bad.check_tolerance(bad.predicted_error_m + 1e-9) is None


def test_the_predicted_error_is_stored_and_must_agree(tmp_path: Path) -> None:
    original = noisy_record(0.002, np.random.default_rng(3), SPREAD)
    path = save_calibration(original, tmp_path / "c.json")
    document = json.loads(path.read_text())
    assert document["format_version"] == 2
    assert document["predicted_error_m"] == pytest.approx(original.predicted_error_m, abs=1e-12)
    assert document["predicted_error_confidence"] == cf.PREDICTION_CONFIDENCE
    assert load_calibration(path).predicted_error_m == pytest.approx(original.predicted_error_m)

    forged = {k: v for k, v in document.items() if k != "sha256"}
    forged["predicted_error_m"] = 0.001  # a better figure than the points give
    forged["sha256"] = cf._checksum(forged)
    (tmp_path / "forged.json").write_text(json.dumps(forged))
    with pytest.raises(DataFileError, match=r"stored predicted_error_m .* does not match"):
        load_calibration(tmp_path / "forged.json")
    missing = {k: v for k, v in forged.items() if k not in ("sha256", "predicted_error_m")}
    missing["sha256"] = cf._checksum(missing)
    (tmp_path / "missing.json").write_text(json.dumps(missing))
    with pytest.raises(DataFileError, match=r"stored predicted_error_m \(missing\)"):
        load_calibration(tmp_path / "missing.json")


def test_a_version_1_file_loads_and_is_judged_by_the_figure_of_its_points(
    tmp_path: Path,
) -> None:
    original = noisy_record(0.005, np.random.default_rng(4), SPREAD)
    document = cf._payload(original)
    del document["predicted_error_m"], document["predicted_error_confidence"]
    document["format_version"] = 1
    document["sha256"] = cf._checksum(document)
    path = tmp_path / "v1.json"
    path.write_text(json.dumps(document))
    loaded = load_calibration(path)
    assert loaded.predicted_error_m == pytest.approx(original.predicted_error_m)
    assert loaded.check_tolerance(0.01) == original.check_tolerance(0.01) is not None


def test_error_factors_refuse_points_on_a_line() -> None:
    with pytest.raises(ValueError, match="on a line"):
        cf.error_factors([[0, 0, 0], [1, 0, 0], [2, 0, 0]], [[0, 0, 0]])
    with pytest.raises(ValueError, match=r"\(N >= 3, 3\)"):
        cf.error_factors([[0, 0, 0], [1, 0, 0]], [[0, 0, 0]])
