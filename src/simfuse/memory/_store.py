"""On-disk format of :class:`simfuse.ObjectMemory` (private): a directory of ``.npy`` files, an
optional hnswlib index file and a versioned ``manifest.json``.

Layout (format version 2; version 1, written by simfuse 0.1, is the ``storage="exact"`` layout
and still loads)::

    manifest.json    format name and version, simfuse version, MemoryConfig (with its
                     DescriptorConfig and ``storage``), counts, index parameters (ef is not in
                     hnswlib's file), and per file: byte size, sha256, npy shape and dtype; a
                     plain dict, readers ignore top-level keys they do not know; optional
                     ``calibration`` (D-11.18) and ``class_names`` (D-23.10; absent in older
                     memories, which load with ``class_names = None``)
    offsets.npy      (N+1,) int64, entry j's points are rows offsets[j]:offsets[j+1]
    boxes.npy        (N, 7) float64
    labels.npy       (N,) int64
    origins.npy      (N, 3) float64
    frame_ids.npy    (N,) fixed-width unicode
    box_index.npy    (N,) int64
    projection.npy   (D, r) float32, PCA-projected index only
    index.bin        hnswlib index (its first shard; shard s > 0 in index.<s>.bin, the names
                     listed under manifest index.files), unless the memory is exact-only
  storage="exact":
    descriptors.npy  (N, D) float32 unit descriptors
    points.npy       (sum P, 3+C) float32 packed source points
  storage="compact" (simfuse.memory._codes):
    codes_hi.npy     (N, h) int16, codes_lo.npy (N, r-h) int8 — PCA codes of the descriptors
    code_mean.npy    (D,) float64, code_basis.npy (D, r) float32, code_step_hi.npy (h,) and
                     code_step.npy (r-h,) float64 — the code book
    points_xyz.npy   (sum P, 3) int16 — offsets from the box centre in units of points_scale
    points_scale.npy (N, 3) float32 — one step (metres) per entry and axis
    points_feat.npy  (sum P, C) float16 — the feature columns

Every ``.npy`` can be opened with ``np.load(mmap_mode='r')``, so a large memory need not sit in RAM.

Writing is atomic at directory level: everything goes into a hidden sibling directory, each file
and the directory are fsync'ed, the manifest is written last, then the directory is renamed onto
the target (an existing memory is swapped out with ``renameat2(RENAME_EXCHANGE)`` where Linux
offers it, else renamed aside first and restored on failure) and only then deleted. A failure at
any point before the swap leaves the target untouched and removes the temporary directory.

Reading checks, naming the offending file in every error: the manifest parses and is ours and not
from a newer format; every listed file exists with the recorded byte size (truncation) and npy
header (shape, dtype); with ``verify=True`` every file's sha256; the index file is always hashed, because hnswlib does
not validate what it loads. The mechanics are :mod:`simfuse.memory._files`.

A streaming build (``ObjectMemory.build(..., path=...)``) writes its large columns straight into
the hidden sibling (:func:`staging_dir`) and commits it like a save (:func:`commit_store`).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Dict, Optional, Tuple

import numpy as np

from ._codes import HI, CodeBook
# the directory mechanics, re-exported: callers (and tests) reach them as _store.<name>
from ._files import (FORMAT_NAME, FORMAT_VERSION, INDEX_FILE, MANIFEST, MemoryFormatError, _fsync_dir,  # noqa: F401
                     commit_store, read_manifest, read_store, sha256_file, staging_dir, write_store)

__all__ = [
    "FORMAT_NAME",
    "FORMAT_VERSION",
    "MANIFEST",
    "INDEX_FILE",
    "MemoryFormatError",
    "write_store",
    "staging_dir",
    "commit_store",
    "STORAGE_ARRAYS",
    "memory_arrays",
    "memory_manifest",
    "read_store",
    "sha256_file",
    "read_manifest",
    "save_memory",
    "load_memory",
]

# ----------------------------------------------------------------------- ObjectMemory <-> store
_COMMON = ("offsets", "boxes", "labels", "origins", "frame_ids", "box_index")
#: the per-entry arrays of each storage mode (MemoryConfig.storage)
STORAGE_ARRAYS = {"exact": ("descriptors", "points") + _COMMON,
                  "compact": ("codes_hi", "codes_lo", "points_xyz", "points_feat", "points_scale") + _COMMON}
_CODEBOOK = ("code_mean", "code_basis", "code_step_hi", "code_step")


def memory_arrays(memory: Any) -> Dict[str, np.ndarray]:
    """name -> array of everything :func:`save_memory` writes as ``.npy`` (index file aside)."""
    arrays = {name: memory._a[name] for name in STORAGE_ARRAYS[memory.config.storage]}
    if memory._projection is not None:
        arrays["projection"] = memory._projection
    if memory._book is not None:
        b = memory._book
        arrays.update(code_mean=b.mean, code_basis=b.basis.astype(np.float32), code_step_hi=b.step_hi,
                      code_step=b.step)
    return arrays


def memory_manifest(memory: Any) -> Dict[str, Any]:
    """The manifest of :func:`save_memory` without its ``files`` table: a plain dict, so other
    parts (e.g. a stored calibration) can add their own top-level keys; readers ignore keys they
    do not know."""
    from .._version import __version__

    cfg = memory.config
    index = memory._index
    n_points = int(memory._a["offsets"][-1]) if len(memory._a["offsets"]) else 0
    manifest = {
        "format": FORMAT_NAME,
        "format_version": FORMAT_VERSION,
        "simfuse_version": __version__,
        "config": cfg.to_dict(),
        "counts": {"entries": len(memory), "points": n_points,
                   "features": memory.n_features, "dim": memory.dim, "skipped": memory.n_skipped},
        "build_info": {k: v for k, v in memory.build_info.items() if isinstance(v, (int, float, str))},
        "index": None if index is None else {"kind": cfg.index, "library": "hnswlib", "space": index.space,
                                             "phi": index.phi,
                                             "dim": index.dim, "ef_search": cfg.tuning.ef_search,
                                             "M": cfg.tuning.hnsw_m, "ef_construction": cfg.tuning.ef_construction,
                                             "seed": cfg.tuning.seed, "file": INDEX_FILE, "shards": index.n_shards,
                                             "files": index.file_names(INDEX_FILE)},
    }
    if getattr(memory, "calibration", None) is not None:  # the verified gate's thresholds (issue 11)
        manifest["calibration"] = memory.calibration.to_dict()
    if getattr(memory, "class_names", None) is not None:  # D-23.10; absent = no names (older memories)
        manifest["class_names"] = list(memory.class_names)
    return manifest


def save_memory(memory: Any, path: Any, *, overwrite: bool = True, staging: Optional[Tuple[Path, Path]] = None,
                staged: Tuple[str, ...] = ()) -> Path:
    """Write an :class:`~simfuse.memory.ObjectMemory` (see the module docstring for the layout).
    ``staging = (target, tmp)`` from :func:`staging_dir` commits a directory a streaming build has
    filled; ``staged`` names the arrays whose ``.npy`` files are already in it."""
    arrays = memory_arrays(memory)
    done = {name: arrays.pop(name) for name in staged}
    index = memory._index
    target, tmp = staging if staging is not None else staging_dir(path, overwrite=overwrite)
    return commit_store(target, tmp, arrays, memory_manifest(memory), staged=done,
                        index_writer=None if index is None else (lambda d: index.save(d, INDEX_FILE)))


def _fail(root: Path, name: str, message: str) -> MemoryFormatError:
    return MemoryFormatError(root / name, message)


def load_memory(cls: Any, path: Any, *, mmap: bool, verify: bool, config: Any) -> Any:
    """Open a directory written by :func:`save_memory` as ``cls`` (an ObjectMemory)."""
    from ._config import QUERY_FIELDS, MemoryConfig, config_diff, replace_flat
    from ._retrieval import HnswIndex

    root, manifest = read_manifest(path)
    try:
        stored = MemoryConfig.from_dict(manifest["config"])
        counts = manifest["counts"]
        n, n_points = int(counts["entries"]), int(counts["points"])
        n_features, dim, skipped = int(counts["features"]), int(counts["dim"]), int(counts["skipped"])
    except Exception as exc:
        raise _fail(root, MANIFEST, f"corrupt: bad config or counts ({type(exc).__name__}: {exc})") from None
    skip = QUERY_FIELDS
    if "shard_size" not in manifest["config"]:  # written before D-15.5: one "ip" graph
        stored = replace_flat(stored, {"shard_size": max(n, 1), "hnsw_space": "ip"})
        skip = skip + ("shard_size", "hnsw_space")
    if config is not None:
        if not isinstance(config, MemoryConfig):
            raise TypeError(f"config: expected a MemoryConfig, got {type(config).__name__}")
        diff = config_diff(stored, config, skip=skip)
        if diff:
            raise _fail(root, MANIFEST, "built with another configuration (stored vs requested: "
                                        + "; ".join(diff) + ")")
        flat = config.to_dict()
        stored = replace_flat(stored, {f: flat[f] for f in QUERY_FIELDS})
    need_index = stored.index != "exact" and n > 0
    compact = stored.storage == "compact"
    if compact and manifest["format_version"] < 2:
        raise _fail(root, MANIFEST, "corrupt: storage 'compact' in a format-1 directory")
    names = STORAGE_ARRAYS[stored.storage] + (_CODEBOOK if compact else ())
    _, arrays, index_path = read_store(root, names, ("projection",), mmap=mmap, verify=verify,
                                       need_index=need_index)
    d = stored.descriptor.dim
    expect = {"offsets": (n + 1,), "boxes": (n, 7), "labels": (n,), "origins": (n, 3), "frame_ids": (n,),
              "box_index": (n,)}
    if compact:
        r = min(stored.tuning.code_dim, d)
        h = min(HI, r)
        expect.update(codes_hi=(n, h), codes_lo=(n, r - h), points_xyz=(n_points, 3),
                      points_feat=(n_points, n_features), points_scale=(n, 3), code_mean=(d,),
                      code_basis=(d, r), code_step_hi=(h,), code_step=(r - h,))
    else:
        expect.update(descriptors=(n, d), points=(n_points, 3 + n_features))
    for name, shape in expect.items():
        if tuple(arrays[name].shape) != shape:
            raise _fail(root, f"{name}.npy", f"inconsistent: shape {tuple(arrays[name].shape)}, expected {shape} "
                                              f"from manifest.json counts")
    if dim != d:
        raise _fail(root, MANIFEST, f"inconsistent: counts.dim {dim} but descriptor config gives {d}")
    off = np.asarray(arrays["offsets"])
    if off.size and (off[0] != 0 or off[-1] != n_points or np.any(np.diff(off) < 0)):
        raise _fail(root, "offsets.npy", "inconsistent: offsets must start at 0, never decrease and end at "
                                         f"the point count {n_points}")
    projection, index = None, None
    if need_index:
        if stored.index == "hnsw_pca":
            if "projection" not in arrays or tuple(arrays["projection"].shape) != (d, stored.tuning.pca_dim):
                raise _fail(root, "projection.npy", f"missing or wrong shape (expected {(d, stored.tuning.pca_dim)})")
            projection = np.array(arrays["projection"], dtype=np.float32)
            projection.setflags(write=False)
        idim = stored.tuning.pca_dim if stored.index == "hnsw_pca" else d
        info = manifest.get("index") or {}
        if info.get("dim") != idim:
            raise _fail(root, MANIFEST, f"inconsistent: index dim {info.get('dim')}, expected {idim}")
        if info.get("space", "ip") != stored.tuning.hnsw_space:
            raise _fail(root, MANIFEST, f"inconsistent: index space {info.get('space', 'ip')!r}, config "
                                        f"hnsw_space {stored.tuning.hnsw_space!r}")
        try:
            index = HnswIndex.load(index_path, dim=idim, n=n, space=info.get("space", "ip"),
                                   phi=float(info.get("phi", 1.0)))
        except Exception as exc:
            raise _fail(root, INDEX_FILE, f"corrupt: hnswlib cannot load the index ({exc})") from None
    book = None
    if compact:
        book = CodeBook(*(np.array(arrays.pop(name), np.float64) for name in _CODEBOOK))
    build_info = dict(manifest.get("build_info") or {})
    build_info["loaded_from"] = os.fspath(root)
    memory = cls._from_state(stored, arrays, n_skipped=skipped, n_features=n_features, projection=projection,
                             index=index, info=build_info, book=book)
    if manifest.get("calibration") is not None:  # the verified gate's thresholds (issue 11)
        from ._calibration import GateCalibration

        try:
            cal = GateCalibration.from_dict(manifest["calibration"])
        except Exception as exc:
            raise _fail(root, MANIFEST, f"corrupt: bad calibration ({type(exc).__name__}: {exc})") from None
        memory = memory.with_calibration(cal)
    if manifest.get("class_names") is not None:  # D-23.10; memories written before it have no key
        try:
            memory = memory.with_class_names(manifest["class_names"])
        except (TypeError, ValueError) as exc:
            raise _fail(root, MANIFEST, f"corrupt: bad class_names ({exc})") from None
    from ._manifest import remember_store

    remember_store(memory, root, manifest)  # so that saving it back here rewrites only the manifest
    return memory
