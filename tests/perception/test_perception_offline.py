import numpy as np
import pytest

from flexfence.perception.offline import perceive_recording


def recording(camera, n=8):
    rng = np.random.default_rng(0)
    d = (3.0 + 0.003 * rng.standard_normal((n, *camera.shape))).astype(np.float32)
    d[5, 9:15, 20:26] = 1.5  # a person in frame 5
    d[6, 9:15, 14:20] = 1.5  # closer in frame 6
    d[7, 9:15, 8:17] = 1.5  # grown onto the robot base in frame 7, overlapping frame 6
    a = np.full(d.shape, 900, np.uint16)
    return d, a, np.arange(n) * 0.1


def test_perceive_builds_background_from_first_frames(camera):
    d, a, t = recording(camera)
    progress = []
    out = perceive_recording(
        d,
        a,
        t,
        camera,
        background_frames=5,
        base_centre_rc=(12, 5),
        base_radius_px=3,
        progress=lambda stage, done, total: progress.append((stage, done, total)),
    )
    assert out["frame_index"].tolist() == [5, 6, 7]
    assert np.allclose(out["timestamp"], [0.5, 0.6, 0.7])
    assert out["intrusion"].shape == (3, *camera.shape) and out["intrusion"].dtype == bool
    assert out["regions"].dtype == np.int32 and out["robot_region"].dtype == np.int32
    assert out["object_count"].tolist() == [1, 1, 0]
    assert out["distance_px"][:2].tolist() == [12.0, 6.0] and np.isnan(out["distance_px"][2])
    assert out["distance_m"][0] > out["distance_m"][1] > 0 and np.isnan(out["distance_m"][2])
    assert out["collision"].tolist() == [False, False, True]
    assert (out["robot_region"] > 0).all()
    assert progress[0] == ("background", 1, 5) and progress[-1] == ("perception", 3, 3)


def test_perceive_with_given_background_uses_every_frame(camera, background):
    d, a, t = recording(camera)
    out = perceive_recording(d, a, t, camera, background=background, offset_mm=200.0)
    assert out["frame_index"].tolist() == list(range(8))
    assert (out["robot_region"] == 0).all() and out["object_count"][5] == 1


def test_perceive_rejects_malformed_input(camera):
    d, a, t = recording(camera)
    with pytest.raises(ValueError, match="float32"):
        perceive_recording(d.astype(np.float64), a, t, camera)
    with pytest.raises(ValueError, match="uint16"):
        perceive_recording(d, a.astype(np.int32), t, camera)
    with pytest.raises(ValueError, match="timestamps"):
        perceive_recording(d, a, t[:3], camera)
    with pytest.raises(ValueError, match="none to perceive"):
        perceive_recording(d, a, t, camera, background_frames=8)
    with pytest.raises(ValueError, match="shape"):
        perceive_recording(d[:, :10], a[:, :10], t, camera, background_frames=2)
