"""The directory store under an Object Memory (private; the layout it holds:
:mod:`simfuse.memory._store`): atomic directory commits (hidden sibling, fsync, manifest last,
``renameat2(RENAME_EXCHANGE)`` swap), the manifest and its per-file table, and checked reads
(sizes, npy headers, sha256) that name the offending file in every error."""

from __future__ import annotations

import ctypes
import errno
import hashlib
import json
import os
import shutil
import uuid
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional, Tuple

import numpy as np

__all__ = ["FORMAT_NAME", "FORMAT_VERSION", "MANIFEST", "INDEX_FILE", "MemoryFormatError", "write_store",
           "staging_dir", "commit_store", "read_store", "sha256_file", "read_manifest"]

FORMAT_NAME = "simfuse.ObjectMemory"
FORMAT_VERSION = 2
MANIFEST = "manifest.json"
INDEX_FILE = "index.bin"
_CHUNK = 8 << 20


class MemoryFormatError(ValueError):
    """A memory directory is missing, corrupt, truncated, foreign, from a newer format, or was built
    with another configuration. ``path`` is the offending file.

    >>> err = MemoryFormatError("mem/manifest.json", "not a simfuse memory")
    >>> str(err), isinstance(err, ValueError)
    ('mem/manifest.json: not a simfuse memory', True)
    """

    def __init__(self, path: Any, message: str) -> None:
        self.path = os.fspath(path)
        super().__init__(f"{self.path}: {message}")


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while True:
            b = f.read(_CHUNK)
            if not b:
                break
            h.update(b)
    return h.hexdigest()


def _fsync_file(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY | os.O_DIRECTORY)
    except OSError:  # pragma: no cover - platforms without directory fds
        return
    try:
        os.fsync(fd)
    except OSError:  # pragma: no cover
        pass
    finally:
        os.close(fd)


def _is_store(path: Path) -> bool:
    try:
        with open(path / MANIFEST, "r", encoding="utf-8") as f:
            return json.load(f).get("format") == FORMAT_NAME
    except (OSError, ValueError, AttributeError):
        return False


def _exchange(a: Path, b: Path) -> bool:
    """Atomically swap two paths with renameat2(RENAME_EXCHANGE); False when unsupported."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        fn = libc.renameat2
    except (OSError, AttributeError):
        return False
    at_fdcwd, rename_exchange = -100, 2
    fn.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
    rc = fn(at_fdcwd, os.fsencode(a), at_fdcwd, os.fsencode(b), rename_exchange)
    if rc == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.ENOSYS, errno.EINVAL, errno.ENOTSUP, errno.EOPNOTSUPP):
        return False
    raise OSError(err, os.strerror(err), os.fspath(b))


def staging_dir(path: Any, *, overwrite: bool = True) -> Tuple[Path, Path]:
    """Check that ``path`` may be (re)written and create the hidden sibling that a save or a
    streaming build fills: ``(target, staging)``. Checked before any work, so a long build fails
    at once on a target it would refuse to replace."""
    target = Path(os.fspath(path)).absolute()
    if target.exists():
        if not target.is_dir():
            raise FileExistsError(f"{target}: exists and is not a directory")
        if any(target.iterdir()) and not _is_store(target):
            raise FileExistsError(f"{target}: exists, is not empty and is not a simfuse ObjectMemory "
                                  f"directory; refusing to replace it")
        if not overwrite:
            raise FileExistsError(f"{target}: exists (pass overwrite=True to replace it)")
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = target.parent / f".{target.name}.tmp-{uuid.uuid4().hex[:12]}"
    tmp.mkdir()
    return target, tmp


def _file_entry(fn: Path, arr: Optional[np.ndarray]) -> Dict[str, Any]:
    entry: Dict[str, Any] = {"bytes": fn.stat().st_size, "sha256": sha256_file(fn)}
    if arr is not None:
        entry.update(shape=list(arr.shape), dtype=np.dtype(arr.dtype).str)
    return entry


def commit_store(target: Path, tmp: Path, arrays: Dict[str, np.ndarray], manifest: Dict[str, Any], *,
                 staged: Dict[str, np.ndarray] = {}, index_writer: Optional[Callable[[str], List[str]]] = None) -> Path:
    """Write ``arrays`` (name -> array, as ``name.npy``) and the index (``index_writer(tmp)``
    writes its files into ``tmp`` and returns their names) into the staging directory
    ``tmp``, which may already hold ``staged`` (name -> its finished ``name.npy``, e.g. columns a
    streaming build wrote), then the manifest (with a ``files`` table) last, and swap ``tmp`` in
    for ``target``. On any failure ``tmp`` is removed and ``target`` is untouched."""
    try:
        files: Dict[str, Dict[str, Any]] = {}
        for name, arr in staged.items():
            files[f"{name}.npy"] = _file_entry(tmp / f"{name}.npy", arr)
        for name, arr in arrays.items():
            fn = tmp / f"{name}.npy"
            with open(fn, "wb") as f:
                np.save(f, arr, allow_pickle=False)
                f.flush()
                os.fsync(f.fileno())
            files[fn.name] = _file_entry(fn, arr)
        if index_writer is not None:
            for name in index_writer(os.fspath(tmp)):
                _fsync_file(tmp / name)
                files[name] = _file_entry(tmp / name, None)
        full = dict(manifest)
        full["files"] = files
        with open(tmp / MANIFEST, "w", encoding="utf-8") as f:
            json.dump(full, f, indent=1, sort_keys=True)
            f.write("\n")
            f.flush()
            os.fsync(f.fileno())
        _fsync_dir(tmp)
        if not target.exists():
            os.rename(tmp, target)
        elif _exchange(tmp, target):
            pass  # tmp now holds the old memory
        else:
            old = target.parent / f".{target.name}.old-{uuid.uuid4().hex[:12]}"
            os.rename(target, old)
            try:
                os.rename(tmp, target)
            except BaseException:
                os.rename(old, target)
                raise
            os.rename(old, tmp)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    _fsync_dir(target.parent)
    shutil.rmtree(tmp, ignore_errors=True)
    return target


def write_store(path: Any, arrays: Dict[str, np.ndarray], manifest: Dict[str, Any], *,
                index_writer: Optional[Callable[[str], List[str]]] = None, overwrite: bool = True) -> Path:
    """Write ``arrays`` (name -> array, saved as ``name.npy``), the index and the manifest into
    ``path`` atomically; returns the target path. ``manifest`` gets a ``files`` entry added."""
    target, tmp = staging_dir(path, overwrite=overwrite)
    return commit_store(target, tmp, arrays, manifest, index_writer=index_writer)


def read_manifest(path: Any) -> Tuple[Path, Dict[str, Any]]:
    root = Path(os.fspath(path))
    if not root.exists():
        raise FileNotFoundError(f"{root}: no such memory directory")
    if not root.is_dir():
        raise MemoryFormatError(root, "not a directory (an ObjectMemory is saved as a directory)")
    mf = root / MANIFEST
    if not mf.is_file():
        raise MemoryFormatError(mf, "missing: not a simfuse ObjectMemory directory (or an unfinished save)")
    try:
        with open(mf, "r", encoding="utf-8") as f:
            manifest = json.load(f)
    except (ValueError, UnicodeDecodeError) as exc:
        raise MemoryFormatError(mf, f"corrupt: not valid JSON ({exc})") from None
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT_NAME:
        got = manifest.get("format") if isinstance(manifest, dict) else type(manifest).__name__
        raise MemoryFormatError(mf, f"foreign: format is {got!r}, expected {FORMAT_NAME!r}")
    version = manifest.get("format_version")
    if not isinstance(version, int) or version < 1:
        raise MemoryFormatError(mf, f"corrupt: bad format_version {version!r}")
    if version > FORMAT_VERSION:
        raise MemoryFormatError(mf, f"format version {version} is newer than this simfuse reads "
                                    f"(up to {FORMAT_VERSION}); upgrade simfuse")
    if not isinstance(manifest.get("files"), dict):
        raise MemoryFormatError(mf, "corrupt: no 'files' table")
    return root, manifest


def _check_file(root: Path, name: str, info: Dict[str, Any], verify: bool) -> Path:
    fn = root / name
    if not fn.is_file():
        raise MemoryFormatError(fn, "missing (listed in manifest.json)")
    size = fn.stat().st_size
    if size != info.get("bytes"):
        what = "truncated" if size < int(info.get("bytes", 0)) else "wrong size"
        raise MemoryFormatError(fn, f"{what}: {size} bytes, manifest.json says {info.get('bytes')}")
    if verify and sha256_file(fn) != info.get("sha256"):
        raise MemoryFormatError(fn, "corrupt: sha256 does not match manifest.json")
    return fn


def read_store(path: Any, names: Tuple[str, ...], optional: Tuple[str, ...] = (), *, mmap: bool = True,
               verify: bool = True, need_index: bool = False) -> Tuple[Dict[str, Any], Dict[str, np.ndarray], Optional[List[str]]]:
    """Open a memory directory: ``(manifest, arrays, index paths (one per shard) or None)``; see the
    module docstring."""
    root, manifest = read_manifest(path)
    files = manifest["files"]
    arrays: Dict[str, np.ndarray] = {}
    for name in names + optional:
        key = f"{name}.npy"
        if key not in files:
            if name in optional:
                continue
            raise MemoryFormatError(root / MANIFEST, f"corrupt: does not list required file {key}")
        info = files[key]
        fn = _check_file(root, key, info, verify)
        try:
            arr = np.load(fn, mmap_mode="r" if mmap else None, allow_pickle=False)
        except Exception as exc:
            raise MemoryFormatError(fn, f"corrupt: not a readable .npy file ({exc})") from None
        if list(arr.shape) != list(info.get("shape", [])) or np.dtype(arr.dtype).str != info.get("dtype"):
            raise MemoryFormatError(fn, f"corrupt: holds {arr.dtype.str}{list(arr.shape)}, manifest.json "
                                        f"says {info.get('dtype')}{info.get('shape')}")
        if not mmap:
            arr.setflags(write=False)
        arrays[name] = arr
    index_path = None
    if need_index:
        info = manifest.get("index") or {}
        names = info.get("files", [info.get("file", INDEX_FILE)])
        if not isinstance(names, list) or not names or not all(isinstance(x, str) for x in names):
            raise MemoryFormatError(root / MANIFEST, f"corrupt: index.files must be a non-empty list of names, got {names!r}")
        index_path = []
        for name in names:
            if name not in files:
                raise MemoryFormatError(root / MANIFEST, f"corrupt: does not list the index file {name}")
            index_path.append(os.fspath(_check_file(root, name, files[name], verify=True)))
    return manifest, arrays, index_path
