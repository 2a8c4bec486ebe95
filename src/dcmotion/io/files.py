"""File helpers shared by every command: atomic writes and `.npy` loading with clear errors.

Every output of dcmotion is written to a temporary file in the destination folder and renamed
into place, so an interrupted run never leaves a half-written file and never damages an earlier
output of the same name.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path

import numpy as np

__all__ = [
    "MotionFileError",
    "OutputExistsError",
    "atomic_path",
    "atomic_dir",
    "atomic_write_bytes",
    "atomic_write_text",
    "save_npy",
    "load_npy",
    "read_npy_header",
]


class MotionFileError(ValueError):
    """A file that cannot be used: names the file, what was found and what was expected."""


class OutputExistsError(MotionFileError):
    """An output that exists and may not be replaced (no --force): the command line treats it
    as a usage error."""


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, suffix: str | None = None) -> Iterator[Path]:
    """Yield a temporary path beside `path`; on success it is renamed onto `path`.

    On any exception the temporary file is removed and `path` is left as it was. `suffix`
    defaults to the destination's suffix (some writers choose the format from it).
    """
    path = Path(os.path.normpath(path))  # "a/missing/../b.gif" is a/b.gif: no stray a/missing
    parent = path.parent if str(path.parent) else Path(".")
    if parent.exists() and not parent.is_dir():
        raise MotionFileError(f"{parent}: output folder is a file, expected a directory")
    created = [p for p in (parent, *parent.parents) if not p.exists()]  # deepest first
    parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(
        prefix=f".{path.name}.", suffix=suffix if suffix is not None else path.suffix, dir=parent
    )
    os.close(fd)
    tmp_path = Path(tmp)
    # mkstemp creates 0600; give the result the permissions a plain open() would
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp_path, 0o666 & ~umask)
    try:
        yield tmp_path
        os.replace(tmp_path, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp_path.unlink()
        for folder in created:  # folders made for this file only
            try:
                folder.rmdir()
            except OSError:
                break
        raise


@contextlib.contextmanager
def atomic_dir(path: str | os.PathLike) -> Iterator[Path]:
    """Yield an empty temporary folder beside `path`; on success its files are flushed to disk
    and it replaces `path` (a previous `path` is moved aside first and removed after), so a
    reader sees the old folder or the new one, never a mixture. On any exception the temporary
    folder is removed and `path` is left as it was. Checkpoints and pipeline folders are
    written through it."""
    import shutil
    import time

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.tmp-", dir=path.parent))
    try:
        yield tmp
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o777 & ~umask)  # mkdtemp makes 0700; the result is an ordinary folder
        for p in tmp.iterdir():
            if p.is_file():
                with open(p, "rb") as fh:
                    os.fsync(fh.fileno())
                os.chmod(p, 0o666 & ~umask)
        old = None
        if path.exists():
            old = path.parent / f".{path.name}.old-{os.getpid()}-{time.monotonic_ns()}"
            os.replace(path, old)
        os.replace(tmp, path)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(text, encoding="utf-8")


def save_npy(path: str | os.PathLike, array: np.ndarray) -> None:
    """Write one array as `.npy`, atomically."""
    with atomic_path(path, suffix=".npy") as tmp:
        with open(tmp, "wb") as fh:
            np.save(fh, np.asarray(array), allow_pickle=False)


def read_npy_header(path: str | os.PathLike) -> tuple[tuple[int, ...], np.dtype, int]:
    """(shape, dtype, data offset in bytes) from a `.npy` file's header, without reading the
    data; `MotionFileError` naming the file when the header is damaged."""
    path = Path(path)
    try:
        with open(path, "rb") as fh:
            version = np.lib.format.read_magic(fh)
            if version == (1, 0):
                shape, _, dtype = np.lib.format.read_array_header_1_0(fh)
            else:
                shape, _, dtype = np.lib.format.read_array_header_2_0(fh)
            offset = fh.tell()
    except Exception as exc:  # noqa: BLE001 - numpy raises ValueError/EOFError/SyntaxError
        raise MotionFileError(
            f"{path}: not a readable .npy header ({type(exc).__name__}: "
            f"{exc}); the file may be damaged or of another format"
        ) from None
    return tuple(int(n) for n in shape), dtype, offset


def load_npy(
    path: str | os.PathLike,
    *,
    ndim: int | None = None,
    max_frames: int | None = None,
    max_mb: float | None = None,
) -> np.ndarray:
    """Load a real numeric `.npy` file, raising `MotionFileError` that names the file on any
    problem.

    The header is checked before any data is read: a real (not complex), numeric dtype, and a
    shape whose bytes the file really holds (a damaged header claiming 1e9 frames is refused
    instead of allocated).

    Args:
        path: the file.
        ndim: if given, the number of dimensions expected.
        max_frames: if given, the most entries along the first axis (frames) accepted
            (`dcmotion.io.limits.max_frames`: the message gives the limit in seconds).
        max_mb: if given, the largest file accepted, in MiB.
    """
    path = Path(path)
    if not path.is_file():
        raise MotionFileError(f"{path}: no such file")
    with open(path, "rb") as fh:
        magic = fh.read(6)
    if magic != b"\x93NUMPY":
        raise MotionFileError(
            f"{path}: not a .npy file (it does not start with the NumPy magic bytes); expected an "
            "array saved with numpy.save"
        )
    if max_mb is not None:
        from dcmotion.io.limits import check_file_size

        check_file_size(path, MotionFileError, max_mb)
    shape, dtype, offset = read_npy_header(path)
    if dtype.hasobject or not np.issubdtype(dtype, np.number):
        raise MotionFileError(f"{path}: expected a numeric array, got dtype {dtype}")
    if np.issubdtype(dtype, np.complexfloating):
        raise MotionFileError(
            f"{path}: complex dtype {dtype}; expected real numbers (float or int)"
        )
    if ndim is not None and len(shape) != ndim:
        raise MotionFileError(f"{path}: expected a {ndim}-d array, got shape {shape}")
    if max_frames is not None and shape and shape[0] > max_frames:
        from dcmotion.io.limits import check_frames

        check_frames(shape[0], f"{path} (shape {shape})", MotionFileError)
    need = int(np.prod(shape, dtype=np.float64) * dtype.itemsize)
    have = path.stat().st_size - offset
    if need > have:
        raise MotionFileError(
            f"{path}: not a readable .npy array: the header claims shape "
            f"{shape} of {dtype} ({need:,} "
            f"bytes) but the file holds {have:,} bytes; it is truncated or "
            "damaged"
        )
    try:
        array = np.load(path, allow_pickle=False)
    except Exception as exc:  # numpy raises ValueError/EOFError/OSError/UnpicklingError
        raise MotionFileError(
            f"{path}: not a readable .npy array ({type(exc).__name__}: {exc}); the file may be "
            "truncated or of another format"
        ) from None
    if not isinstance(array, np.ndarray) or not np.issubdtype(array.dtype, np.number):
        raise MotionFileError(f"{path}: expected a numeric array, got dtype {array.dtype}")
    return array
