"""Atomic writes: all or nothing."""

from pathlib import Path

import pytest

from flexfence.persistence import atomic_open


def test_a_failed_write_leaves_the_old_file_and_no_temporary(tmp_path: Path) -> None:
    target = tmp_path / "data.bin"
    target.write_bytes(b"old")
    with pytest.raises(RuntimeError), atomic_open(target) as handle:
        handle.write(b"half")
        raise RuntimeError("disk full")
    assert target.read_bytes() == b"old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["data.bin"]


def test_only_whole_file_modes() -> None:
    with pytest.raises(ValueError, match="whole files"), atomic_open("x", "a"):
        pass


def test_the_file_gets_the_usual_permissions(tmp_path: Path) -> None:
    import os

    umask = os.umask(0o022)
    try:
        with atomic_open(tmp_path / "f.bin") as handle:
            handle.write(b"x")
    finally:
        os.umask(umask)
    assert (tmp_path / "f.bin").stat().st_mode & 0o777 == 0o644


def test_a_directory_in_place_of_the_file_is_refused_and_kept(tmp_path: Path) -> None:
    from flexfence.errors import DataFileError

    target = tmp_path / "background-cam0.npz"
    target.mkdir()
    with pytest.raises(DataFileError, match="is a directory"):
        with atomic_open(target) as handle:
            handle.write(b"x")
    assert target.is_dir() and not list(tmp_path.glob(".*.tmp"))
    blocked = tmp_path / "file"
    blocked.write_text("")
    with pytest.raises(DataFileError, match="cannot write"):
        with atomic_open(blocked / "inside.json", "w") as handle:
            handle.write("x")
