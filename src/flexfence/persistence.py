"""Atomic file writes (ARCHITECTURE.md, Persistence): a temporary file, then a rename.

A reader never sees a half-written background, calibration or recording: the
data goes to a temporary file in the same folder, is flushed to disk, and only
then replaces the target in one ``os.replace``.
"""

from __future__ import annotations

import os
import tempfile
import zipfile
import zlib
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import IO, Any

import numpy as np

from flexfence.errors import DataFileError


@contextmanager
def atomic_open(path: str | Path, mode: str = "wb") -> Iterator[IO[Any]]:
    """Open a temporary file beside ``path`` for writing; on success it becomes ``path``.

    On any exception the temporary file is removed and ``path`` is left as it was. A
    ``path`` that is a directory, or a folder that cannot be made or written, raises
    :class:`~flexfence.errors.DataFileError`.

    >>> import tempfile, pathlib
    >>> target = pathlib.Path(tempfile.mkdtemp()) / "x.txt"
    >>> with atomic_open(target, "w") as handle:
    ...     _ = handle.write("done")
    >>> target.read_text()
    'done'
    """
    if mode not in ("w", "wb"):
        raise ValueError(f"atomic_open writes whole files: mode 'w' or 'wb', got {mode!r}")
    path = Path(path)
    if path.is_dir():
        raise DataFileError(f"{path}: is a directory; cannot write a file in its place")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp_name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    except OSError as exc:
        raise DataFileError(f"{path}: cannot write: {exc.strerror or exc}") from exc
    try:
        encoding = "utf-8" if mode == "w" else None
        with os.fdopen(fd, mode, encoding=encoding) as handle:
            yield handle
            handle.flush()
            os.fsync(handle.fileno())
        # mkstemp makes the file private (0600); give it the mode a plain open() would.
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp_name, 0o666 & ~umask)
        os.replace(tmp_name, path)
    except BaseException:
        Path(tmp_name).unlink(missing_ok=True)
        raise


# --- reading .npz data files with bounds ------------------------------------------------

MAX_NPZ_BYTES = 2 * 1024**3
"""Largest decompressed size (bytes) of all arrays in one ``.npz`` data file.

chosen: 2 GiB, about 17 minutes of one 176 x 144 camera at 10 fps with labels (8 bytes a
pixel; docs/recording-format.md, "Limits"); larger claims are refused before anything is
decompressed, so a small file that unpacks to gigabytes (a zip bomb) costs no memory.
"""

_ZIP_MAGIC = (b"PK\x03\x04", b"PK\x05\x06")  # a local file header, or an empty archive
_MCAP_MAGIC = b"\x89MCAP"


def _npz_kind_problem(head: bytes) -> str | None:
    """Why the first bytes of a file are not those of a ``.npz`` archive, or None."""
    if not head:
        return "the file is empty"
    if head.startswith(_MCAP_MAGIC):
        return "this is an MCAP recording, not a .npz file"
    if not head.startswith(_ZIP_MAGIC):
        return "not a .npz file (no zip archive)"
    return None


def is_mcap(path: str | Path) -> bool:
    """The file at ``path`` begins as an MCAP file does (False when it cannot be read)."""
    try:
        with Path(path).open("rb") as handle:
            return handle.read(len(_MCAP_MAGIC)) == _MCAP_MAGIC
    except OSError:
        return False


def load_npz(path: str | Path, what: str, max_bytes: int = MAX_NPZ_BYTES) -> dict[str, Any]:
    """Every array of the ``.npz`` file ``path``, by name (without ``.npy``).

    Nothing is decompressed before each member's header is read and checked: a
    member that is no ``.npy`` array, an object (pickled) array, or arrays that
    together claim more than ``max_bytes`` are refused. ``what`` names the kind of
    file in messages ("recording", "background file").

    Raises
    ------
    FileNotFoundError
        No such file (the caller says what to do about it).
    DataFileError
        Anything else: a directory, unreadable, empty, no zip archive, an MCAP file,
        a corrupt member, pickled data, too large.
    """
    path = Path(path)
    if path.is_dir():
        raise DataFileError(f"{path}: is a directory, not a {what}")
    try:
        with path.open("rb") as handle:
            problem = _npz_kind_problem(handle.read(8))
            if problem is not None:
                raise DataFileError(f"{path}: not a readable {what}: {problem}")
            handle.seek(0)
            with zipfile.ZipFile(handle) as archive:
                return _read_members(archive, path, what, max_bytes)
    except FileNotFoundError:
        raise
    except DataFileError:
        raise
    except (
        OSError,
        EOFError,
        ValueError,
        zipfile.BadZipFile,
        zlib.error,
        NotImplementedError,
    ) as exc:
        # OSError: unreadable; BadZipFile, EOFError, ValueError, zlib.error: a damaged
        # archive, member or array; NotImplementedError: a compression zipfile cannot undo.
        reason = exc.strerror if isinstance(exc, OSError) and exc.strerror else exc
        raise DataFileError(f"{path}: not a readable {what}: {reason}") from exc
    except MemoryError as exc:  # pragma: no cover - the bound above makes this rare
        raise DataFileError(f"{path}: not a readable {what}: out of memory") from exc


def _read_members(
    archive: zipfile.ZipFile, path: Path, what: str, max_bytes: int
) -> dict[str, Any]:
    """The members of an open archive as arrays, each header checked before its data."""
    claimed = 0
    arrays: dict[str, Any] = {}
    for info in archive.infolist():
        if info.is_dir():
            continue
        name = info.filename
        if not name.endswith(".npy"):
            raise DataFileError(f"{path}: not a readable {what}: member {name!r} is no array")
        with archive.open(info) as member:
            version = np.lib.format.read_magic(member)
            if version == (1, 0):
                shape, _fortran, dtype = np.lib.format.read_array_header_1_0(member)
            elif version in ((2, 0), (3, 0)):
                shape, _fortran, dtype = np.lib.format.read_array_header_2_0(member)
            else:  # pragma: no cover - read_magic refuses unknown versions itself
                raise DataFileError(f"{path}: array {name!r}: unknown .npy version {version}")
            key = name[: -len(".npy")]
            if dtype.hasobject:
                raise DataFileError(
                    f"{path}: array {key!r} holds Python objects (pickled data), which "
                    f"flexfence never loads: not a {what}"
                )
            size = int(np.prod(shape, dtype=np.int64)) * dtype.itemsize if shape else dtype.itemsize
            claimed += size
            if claimed > max_bytes:
                raise DataFileError(
                    f"{path}: its arrays hold more than {max_bytes / 1024**3:g} GiB "
                    f"(array {key!r} of shape {tuple(shape)}, {dtype}): too large for a {what}"
                )
            if size > info.file_size:
                raise DataFileError(
                    f"{path}: array {key!r} claims {size} bytes but its member holds "
                    f"{info.file_size}: the file is corrupt"
                )
            member.seek(0)
            arrays[key] = np.lib.format.read_array(member, allow_pickle=False)
    return arrays
