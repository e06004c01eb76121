"""Atomic file and directory writes (docs/conventions.md "Files").

* :func:`atomic_write_bytes`, :func:`atomic_write_text`, :func:`atomic_pickle`,
  :func:`atomic_tofile`: write into a temp file in the target's directory, flush and fsync it,
  then ``os.replace`` it onto the target. A reader sees the old file or the new one, never a
  half-written one; on any failure the temp file is removed and the target is untouched.
* :func:`staged_directory`: a context manager that yields a fresh temp directory beside the
  target; when the block exits without an exception the staged directory replaces the target
  (an existing target is first renamed aside, then deleted), otherwise the staged directory is
  deleted and the target is untouched. The swap is two renames, so for a moment the target path
  may be missing, but it is never half-populated.

Writers in :mod:`simfuse.io` stage every data directory, write their index pickle into a temp
file, swap the directories in, and ``os.replace`` the index last.
"""

from __future__ import annotations

import contextlib
import os
import pickle
import shutil
import tempfile
from pathlib import Path
from typing import Any, Callable, Iterator, Union

import numpy as np

__all__ = [
    "atomic_write_bytes",
    "atomic_write_text",
    "atomic_pickle",
    "atomic_tofile",
    "staged_directory",
    "as_path",
]

PathLike = Union[str, "os.PathLike[str]"]

_TMP_PREFIX = ".simfuse-tmp-"


def as_path(path: Any, name: str) -> Path:
    """``path`` (str or os.PathLike) as a :class:`Path`; ``TypeError`` naming ``name`` otherwise."""
    if isinstance(path, (str, os.PathLike)) and not isinstance(path, bytes):
        p = Path(path)
        if str(p) == "":
            raise ValueError(f"{name}: expected a non-empty path, got {path!r}")
        return p
    raise TypeError(f"{name}: expected a str or os.PathLike path, got {type(path).__name__}")


def _umask() -> int:
    old = os.umask(0)
    os.umask(old)
    return old


def _public_file(fd: int) -> None:
    # mkstemp creates 0600 files; the result should get the usual umask-derived mode (e.g. 0644).
    os.fchmod(fd, 0o666 & ~_umask())


def _public_dir(path: Path) -> Path:
    # mkdtemp creates 0700 directories; likewise.
    os.chmod(path, 0o777 & ~_umask())
    return path


def _write_via_temp(path: Path, write: Callable[[Any], None]) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=_TMP_PREFIX + path.name + ".", dir=path.parent)
    try:
        _public_file(fd)
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    return path


def atomic_write_bytes(path: PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically (temp file in the same directory + ``os.replace``)."""
    return _write_via_temp(Path(path), lambda f: f.write(data))


def atomic_write_text(path: PathLike, text: str) -> Path:
    """Write ``text`` (UTF-8, newlines as given) to ``path`` atomically."""
    return atomic_write_bytes(path, text.encode("utf-8"))


def atomic_pickle(path: PathLike, obj: Any) -> Path:
    """Pickle ``obj`` to ``path`` atomically (the object is pickled fully before the rename)."""
    return _write_via_temp(Path(path), lambda f: pickle.dump(obj, f, protocol=pickle.HIGHEST_PROTOCOL))


def atomic_tofile(path: PathLike, array: np.ndarray, dtype: Any = np.float32) -> Path:
    """Write ``array.astype(dtype)`` as raw C-order bytes (``ndarray.tofile`` layout) atomically."""
    data = np.ascontiguousarray(np.asarray(array).astype(dtype, copy=False)).tobytes()
    return atomic_write_bytes(path, data)


def _swap_in(staged: Path, target: Path) -> None:
    """Move directory ``staged`` onto ``target`` (both in the same parent)."""
    if target.is_symlink() or (target.exists() and not target.is_dir()):
        raise FileExistsError(f"cannot replace {target}: it exists and is not a directory")
    if not target.exists():
        os.replace(staged, target)
        return
    aside = Path(tempfile.mkdtemp(prefix=_TMP_PREFIX + target.name + ".old.", dir=target.parent))
    os.rmdir(aside)
    os.replace(target, aside)
    try:
        os.replace(staged, target)
    except BaseException:
        os.replace(aside, target)  # put the old directory back
        raise
    shutil.rmtree(aside, ignore_errors=True)


@contextlib.contextmanager
def staged_directory(target: PathLike) -> Iterator[Path]:
    """Yield an empty temp directory beside ``target``; on success it replaces ``target``.

    Usage::

        with staged_directory(root / "gt_database") as tmp:
            ...  # write every file into tmp
        # here root / "gt_database" is the complete new directory

    On an exception inside the block the temp directory is removed and ``target`` is untouched.
    """
    target = Path(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = _public_dir(Path(tempfile.mkdtemp(prefix=_TMP_PREFIX + target.name + ".", dir=target.parent)))
    try:
        yield tmp
        _swap_in(tmp, target)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


class _DirectoryBatch:
    """Several staged directories (and index files) committed together: every directory is
    written into its own temp dir first; :meth:`commit` swaps them all in, then replaces the
    index files in the order they were added. Nothing is visible at the targets before commit."""

    def __init__(self) -> None:
        self._dirs: list = []  # (staged, target)
        self._files: list = []  # (temp, target)

    def directory(self, target: Path) -> Path:
        target = Path(target)
        target.parent.mkdir(parents=True, exist_ok=True)
        tmp = _public_dir(Path(tempfile.mkdtemp(prefix=_TMP_PREFIX + target.name + ".", dir=target.parent)))
        self._dirs.append((tmp, target))
        return tmp

    def file(self, target: Path, data: bytes) -> None:
        """Stage ``data`` for ``target`` (written to a fsynced temp file now, renamed at commit)."""
        target = Path(target)
        target.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=_TMP_PREFIX + target.name + ".", dir=target.parent)
        self._files.append((Path(tmp), target))
        _public_file(fd)
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())

    def commit(self) -> None:
        for tmp, target in self._dirs:
            _swap_in(tmp, target)
        self._dirs = []
        for tmp, target in self._files:
            os.replace(tmp, target)
        self._files = []

    def abort(self) -> None:
        for tmp, _ in self._dirs:
            shutil.rmtree(tmp, ignore_errors=True)
        for tmp, _ in self._files:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(tmp)
        self._dirs, self._files = [], []


@contextlib.contextmanager
def _batch() -> Iterator[_DirectoryBatch]:
    """Context manager around :class:`_DirectoryBatch`: commit on success, abort on error."""
    b = _DirectoryBatch()
    try:
        yield b
        b.commit()
    except BaseException:
        b.abort()
        raise
