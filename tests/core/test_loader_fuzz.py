"""Fuzz every loader of a file a user hands flexfence: config, scenario, recording (.npz),
MCAP recording, calibration, background.

Each is given a valid file damaged at random, byte by byte or (deeper) value by value
with its checksum made to match again, and must either load or raise flexfence's own
clear error (:class:`~flexfence.errors.FlexfenceError`): never another exception, never
a warning (the suite turns warnings into errors). ``make fuzz`` runs 20 times the
examples with random draws (tests/conftest.py).
"""

from __future__ import annotations

import hashlib
import json
import tempfile
import tomllib
from collections.abc import Callable, Iterator
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import tomli_w
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from flexfence.config import CellConfig, load_config, to_toml
from flexfence.errors import FlexfenceError
from flexfence.frames import CameraModel, Frame
from flexfence.geometry.calibration_file import load_calibration, save_calibration
from flexfence.perception.background import Background, load_background, save_background
from flexfence.sensors.mcap_recording import McapRecorder, read_mcap_recording
from flexfence.sensors.recording import Recording, read_recording, write_recording
from flexfence.sim.scenario import load_scenario_file
from hypothesis_budget import examples
from planning.fakes import calibration_for

FUZZ = settings(
    max_examples=examples(40),
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)

CAMERA = CameraModel.from_fov(5, 4, 47.5, 39.6, "cam0")


@pytest.fixture(scope="module")
def folder() -> Iterator[Path]:
    with tempfile.TemporaryDirectory() as name:
        yield Path(name)


def _loads_or_refuses(load: Callable[[Path], Any], path: Path, data: bytes) -> None:
    path.write_bytes(data)
    try:
        load(path)
    except FlexfenceError:
        pass  # a clear refusal


# ------------------------------------------------------------------ damage


@st.composite
def damaged(draw: st.DrawFn, original: bytes) -> bytes:
    """``original`` with a few bytes flipped, inserted or deleted, or cut short."""
    data = bytearray(original)
    for _ in range(draw(st.integers(1, 6))):
        operation = draw(st.sampled_from(["flip", "insert", "delete", "truncate"]))
        at = draw(st.integers(0, max(len(data) - 1, 0)))
        if operation == "flip" and data:
            data[at] ^= draw(st.integers(1, 255))
        elif operation == "insert":
            data[at:at] = draw(st.binary(min_size=1, max_size=8))
        elif operation == "delete" and data:
            del data[at : at + draw(st.integers(1, 16))]
        elif operation == "truncate":
            del data[at:]
    return bytes(data)


TOML_VALUES = st.one_of(
    st.integers(-(10**12), 10**12),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=12),
    st.booleans(),
    st.lists(st.floats(-1e6, 1e6), max_size=7),
    st.lists(st.lists(st.floats(-1e4, 1e4), max_size=4), max_size=3),
    st.just([]),
    st.just({}),
)
JSON_VALUES = st.recursive(
    st.none() | st.booleans() | st.floats(allow_nan=False) | st.integers() | st.text(max_size=8),
    lambda inner: st.lists(inner, max_size=5) | st.dictionaries(st.text(max_size=6), inner),
    max_leaves=12,
)


def _leaves(tree: Any, path: tuple[Any, ...] = ()) -> list[tuple[Any, ...]]:
    """Key paths of every value in a tree of dicts and lists (containers included)."""
    out = [path] if path else []
    if isinstance(tree, dict):
        for key, value in tree.items():
            out += _leaves(value, (*path, key))
    elif isinstance(tree, list):
        for index, value in enumerate(tree):
            out += _leaves(value, (*path, index))
    return out


@st.composite
def revalued(draw: st.DrawFn, tree: Any, values: st.SearchStrategy[Any]) -> Any:
    """A deep copy of ``tree`` with a few values replaced or removed."""
    tree = json.loads(json.dumps(tree))
    for _ in range(draw(st.integers(1, 3))):
        paths = _leaves(tree)
        if not paths:
            break
        path = draw(st.sampled_from(paths))
        parent = tree
        for key in path[:-1]:
            parent = parent[key]
        if draw(st.booleans()) or not isinstance(parent, dict):
            parent[path[-1]] = draw(values)
        else:
            del parent[path[-1]]
    return tree


# ------------------------------------------------------------------ config and scenario

CONFIG_TEXT = to_toml(CellConfig())
SCENARIO_PATH = Path(str(resources.files("flexfence.sim") / "scenarios" / "box-left.toml"))
SCENARIO_TEXT = SCENARIO_PATH.read_text()


@FUZZ
@given(data=damaged(CONFIG_TEXT.encode()))
def test_config_bytes(folder: Path, data: bytes) -> None:
    _loads_or_refuses(load_config, folder / "cell.toml", data)


@FUZZ
@given(tree=revalued(tomllib.loads(CONFIG_TEXT), TOML_VALUES))
def test_config_values(folder: Path, tree: Any) -> None:
    _loads_or_refuses(load_config, folder / "cell.toml", _toml(tree))


@FUZZ
@given(data=damaged(SCENARIO_TEXT.encode()))
def test_scenario_bytes(folder: Path, data: bytes) -> None:
    _loads_or_refuses(load_scenario_file, folder / "scenario.toml", data)


@FUZZ
@given(tree=revalued(tomllib.loads(SCENARIO_TEXT), TOML_VALUES))
def test_scenario_values(folder: Path, tree: Any) -> None:
    _loads_or_refuses(load_scenario_file, folder / "scenario.toml", _toml(tree))


def _toml(tree: Any) -> bytes:
    """TOML of ``tree``; a value TOML cannot hold (an empty list of tables, a None) as a
    syntax error the loader has to refuse."""
    try:
        return tomli_w.dumps(tree).encode()
    except (TypeError, ValueError):
        return b"= broken"


# ------------------------------------------------------------------ recordings


def _frames(n: int = 3) -> list[Frame]:
    rng = np.random.default_rng(0)
    return [
        Frame(
            rng.uniform(2.0, 4.0, CAMERA.shape).astype(np.float32),
            rng.integers(100, 9000, CAMERA.shape).astype(np.uint16),
            0.1 * k,
            k,
            "cam0",
        )
        for k in range(n)
    ]


def _npz_bytes() -> bytes:
    frames = _frames()
    recording = Recording(
        np.stack([f.distance for f in frames]),
        np.stack([f.amplitude for f in frames]),
        np.array([f.timestamp for f in frames]),
        CAMERA,
        labels=np.zeros((3, *CAMERA.shape), np.int16),
        robot_joints_rad=np.zeros((3, 6)),
    )
    with tempfile.TemporaryDirectory() as name:
        path = write_recording(Path(name) / "run.npz", recording)
        return path.read_bytes()


def _mcap_bytes() -> bytes:
    with tempfile.TemporaryDirectory() as name:
        path = Path(name) / "run.mcap"
        with McapRecorder(path, cameras=[CAMERA], compression="none") as recorder:
            for frame in _frames():
                recorder.write_frame(frame)
        return path.read_bytes()


NPZ = _npz_bytes()
MCAP = _mcap_bytes()


def test_the_undamaged_files_load(folder: Path) -> None:
    """The seeds of the fuzzing are valid: a damaged copy differs from a loading file."""
    (folder / "ok.npz").write_bytes(NPZ)
    (folder / "ok.mcap").write_bytes(MCAP)
    assert len(read_recording(folder / "ok.npz")) == 3
    assert len(read_mcap_recording(folder / "ok.mcap")) == 3


@FUZZ
@given(data=damaged(NPZ))
def test_npz_bytes(folder: Path, data: bytes) -> None:
    _loads_or_refuses(read_recording, folder / "run.npz", data)


ARRAYS: st.SearchStrategy[np.ndarray] = hnp.arrays(
    dtype=st.sampled_from(
        [np.dtype(t) for t in (np.float32, np.float64, np.int16, np.uint16, np.int64, np.bool_)]
        + [np.dtype("U3")]
    ),
    shape=hnp.array_shapes(min_dims=0, max_dims=4, min_side=0, max_side=5),
)


@FUZZ
@given(
    replaced=st.dictionaries(
        st.sampled_from(
            [
                "distance",
                "amplitude",
                "timestamp",
                "labels",
                "fov_deg",
                "intrinsics",
                "camera_id",
                "label_names",
                "robot_joints_rad",
                "truth_separation_m",
                "truth_contact",
            ]
        ),
        ARRAYS,
        min_size=1,
        max_size=3,
    ),
    removed=st.sets(st.sampled_from(["distance", "amplitude", "timestamp", "fov_deg"])),
)
def test_npz_arrays(folder: Path, replaced: dict[str, Any], removed: set[str]) -> None:
    (folder / "seed.npz").write_bytes(NPZ)
    with np.load(folder / "seed.npz") as data:
        arrays = {key: data[key] for key in data.files}
    arrays.update(replaced)
    for key in removed - set(replaced):
        arrays.pop(key, None)
    path = folder / "run.npz"
    np.savez(path, **arrays)
    _loads_or_refuses(read_recording, path, path.read_bytes())


@FUZZ
@given(data=damaged(MCAP))
def test_mcap_bytes(folder: Path, data: bytes) -> None:
    _loads_or_refuses(read_mcap_recording, folder / "run.mcap", data)


# ------------------------------------------------------------------ calibration, background


def _calibration_document() -> dict[str, Any]:
    with tempfile.TemporaryDirectory() as name:
        path = save_calibration(calibration_for(CellConfig()), Path(name) / "cal.json")
        return dict(json.loads(path.read_text()))


CALIBRATION = _calibration_document()


@FUZZ
@given(data=damaged(json.dumps(CALIBRATION, indent=2).encode()))
def test_calibration_bytes(folder: Path, data: bytes) -> None:
    _loads_or_refuses(load_calibration, folder / "cal.json", data)


@FUZZ
@given(document=revalued({k: v for k, v in CALIBRATION.items() if k != "sha256"}, JSON_VALUES))
def test_calibration_values_with_a_matching_checksum(folder: Path, document: Any) -> None:
    canonical = json.dumps(document, sort_keys=True, separators=(",", ":"))
    document["sha256"] = hashlib.sha256(canonical.encode()).hexdigest()
    _loads_or_refuses(load_calibration, folder / "cal.json", json.dumps(document).encode())


def _background_bytes() -> bytes:
    shape = CAMERA.shape
    background = Background(
        distance_m=np.full(shape, 3.0, np.float32),
        minimum_m=np.full(shape, 2.9, np.float32),
        sigma_m=np.full(shape, 0.01, np.float32),
        invalid_count=np.zeros(shape, np.int32),
        unusable=np.zeros(shape, bool),
        n_frames=5,
        camera_id="cam0",
        width_px=CAMERA.width_px,
        height_px=CAMERA.height_px,
        created_s=1.0,
    )
    with tempfile.TemporaryDirectory() as name:
        return save_background(background, Path(name) / "bg.npz").read_bytes()


BACKGROUND = _background_bytes()


@FUZZ
@given(data=damaged(BACKGROUND))
def test_background_bytes(folder: Path, data: bytes) -> None:
    _loads_or_refuses(load_background, folder / "bg.npz", data)


@FUZZ
@given(
    replaced=st.dictionaries(
        st.sampled_from(
            ["distance_m", "minimum_m", "sigma_m", "invalid_count", "unusable", "never_seen"]
        ),
        ARRAYS,
        max_size=2,
    ),
    metadata=st.data(),
)
def test_background_values_with_a_matching_checksum(
    folder: Path, replaced: dict[str, Any], metadata: st.DataObject
) -> None:
    from flexfence.perception.background import _checksum

    (folder / "seed.npz").write_bytes(BACKGROUND)
    with np.load(folder / "seed.npz") as data:
        arrays = {key: data[key] for key in data.files}
    meta = json.loads(str(arrays.pop("metadata")))
    arrays.pop("checksum")
    meta = metadata.draw(revalued(meta, JSON_VALUES)) if metadata.draw(st.booleans()) else meta
    arrays.update(replaced)
    metadata_json = json.dumps(meta)
    checksum = _checksum(metadata_json, arrays)
    path = folder / "bg.npz"
    np.savez(path, metadata=np.array(metadata_json), checksum=np.array(checksum), **arrays)
    _loads_or_refuses(load_background, path, path.read_bytes())
