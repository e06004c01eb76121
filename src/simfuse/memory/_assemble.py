"""The body of :meth:`simfuse.ObjectMemory.build` (private): validate and encode instances chunk by
chunk, pack them (in RAM or streamed to a staging directory), then fit the index projection, build
the HNSW shards and, for ``storage="compact"``, the code book and codes (docs/method.md §2.3;
docs/decisions.md D-15.3, D-15.5)."""

from __future__ import annotations

import logging
import os
import time
from typing import Any, Dict, Iterable, NamedTuple, Optional, Tuple

import numpy as np

from . import _codes
from . import _retrieval as _r
from ._build import Column, Packer, check_instance, row_blocks, unit_rows
from ._config import MemoryConfig, SourceInstance
from ..descriptor import encode_crops_packed

__all__ = ["Assembled", "assemble", "build_codes", "build_index"]

_log = logging.getLogger("simfuse.memory")


class Assembled(NamedTuple):
    """What :func:`assemble` hands to ``ObjectMemory._from_state``."""
    arrays: Dict[str, np.ndarray]
    n_skipped: int
    n_features: int
    projection: Optional[np.ndarray]
    index: Any
    info: dict
    book: Optional[_codes.CodeBook]


def assemble(instances: Iterable[Any], config: MemoryConfig, given: Optional[np.ndarray], progress: bool,
             staging: Any, class_names: Optional[Tuple[str, ...]] = None) -> Assembled:
    """Validate, encode (unless ``given`` descriptors), pack, index and code ``instances``: the body of
    :meth:`ObjectMemory.build` / ``from_descriptors``; ``staging`` streams the arrays to disk.
    ``class_names`` (validated names) bounds every label to ``1..len(class_names)``, checked per
    instance so that a long build fails at the first bad one."""
    from tqdm.auto import tqdm

    t0 = time.perf_counter()
    try:
        total = len(instances)  # type: ignore[arg-type]
    except TypeError:
        total = None
    packer = Packer(config.descriptor.dim, config.storage, staging)
    n_seen = n_empty = n_unenc = n_sparse_no_ctx = 0
    chunk: list = []
    bar = tqdm(total=total, desc="ObjectMemory: encoding", unit="entry", disable=not progress)

    def flush() -> None:
        nonlocal n_empty, n_unenc
        if not chunk:
            return
        keep = [c for c in chunk if c[1][0].shape[0] > 0]
        n_empty += len(chunk) - len(keep)
        if keep:
            if given is None:
                crops = [c[1][6] if c[1][6] is not None else c[1][0] for c in keep]
                sizes = np.array([p.shape[0] for p in crops], np.int64)
                off = np.zeros(len(crops) + 1, np.int64)
                np.cumsum(sizes, out=off[1:])
                width = min(p.shape[1] for p in crops)
                pts = np.concatenate([p[:, :width] for p in crops], axis=0)
                enc = encode_crops_packed(pts, off, np.stack([c[1][1] for c in keep]),
                                          origin=np.stack([c[1][3] for c in keep]), config=config.descriptor)
                z, ok = enc.descriptors, np.asarray(enc.valid, bool)
                ok &= unit_rows(z, "descriptors (encoder output)", allow_zero=True)
            else:
                z = given[[c[0] for c in keep]]
                ok = np.any(z != 0, axis=1)
            n_unenc += int(np.count_nonzero(~ok))
            packer.add(z[ok], [c[1] for c, o in zip(keep, ok) if o])
        bar.update(len(chunk))
        chunk.clear()

    try:
        for i, inst in enumerate(instances):
            checked = check_instance(inst, i, SourceInstance)
            if class_names is not None and checked[2] > len(class_names):
                raise ValueError(f"instances[{i}] (frame {checked[4]!r}).label: expected a class id in "
                                 f"1..{len(class_names)} (class_names {list(class_names)}), got {checked[2]}")
            packer.check_features(checked[0], f"instances[{i}] (frame {checked[4]!r})")
            # Queries re-crop sparse boxes from the whole scan (docs/method.md §2.1 step 2); an entry
            # can only do so when it carries its neighbourhood in `context`.
            if given is None and checked[6] is None and 0 < checked[0].shape[0] < config.descriptor.sparse_threshold:
                n_sparse_no_ctx += 1
            chunk.append((i, checked))
            n_seen += 1
            if len(chunk) >= config.tuning.chunk_size:
                flush()
        flush()
    except BaseException:
        packer.close()
        raise
    finally:
        bar.close()
    arrays = packer.finish()
    t1 = time.perf_counter()
    projection, index = build_index(arrays["descriptors"], config, progress)
    book = None
    if config.storage == "compact":
        z = arrays.pop("descriptors")
        book, codes = build_codes(z, config, staging)
        arrays.update(codes)
        if isinstance(z, np.memmap):  # the float32 rows were only needed to fit and code
            fn = z.filename
            del z
            os.remove(fn)
    t2 = time.perf_counter()
    n = arrays["labels"].shape[0]
    info = {"received": n_seen, "entries": n, "skipped_empty": n_empty, "skipped_unencodable": n_unenc,
            "sparse_without_context": n_sparse_no_ctx, "encode_seconds": t1 - t0, "index_seconds": t2 - t1}
    if n_sparse_no_ctx:
        _log.warning("ObjectMemory.build: %d sparse entries (< %d points) have no context, so unlike sparse "
                     "queries they are encoded without the enlarged-box re-crop (docs/method.md §2.1 step 2)",
                     n_sparse_no_ctx, config.descriptor.sparse_threshold)
    _log.info("ObjectMemory.build: %d entries from %d instances (skipped %d empty, %d unencodable), "
              "%.1f s encoding, %.1f s indexing", n, n_seen, n_empty, n_unenc, t1 - t0, t2 - t1)
    return Assembled(arrays, n_empty + n_unenc, packer.n_features or 0, projection, index, info, book)


def build_codes(z: np.ndarray, config: MemoryConfig, staging: Any):
    """The compact storage's code book and codes of ``z: (N, D) float32`` (streamed to ``staging``)."""
    t = config.tuning
    book = _codes.fit_codebook(z, t.code_dim, sample=t.pca_sample, seed=t.seed)
    for a in book:
        a.setflags(write=False)
    h = book.hi
    cols = {"codes_hi": Column(np.int16, (h,), None if staging is None else staging / "codes_hi.npy"),
            "codes_lo": Column(np.int8, (t.code_dim - h,),
                               None if staging is None else staging / "codes_lo.npy")}
    try:
        for _, block in row_blocks(z, 16384):
            hi, lo = _codes.encode_codes(block, book)
            cols["codes_hi"].append(hi)
            cols["codes_lo"].append(lo)
    except BaseException:
        for c in cols.values():
            c.close()
        raise
    return book, {name: c.finish() for name, c in cols.items()}


def build_index(z: np.ndarray, config: MemoryConfig, progress: bool):
    """``(projection or None, HnswIndex or None)`` for ``z: (N, D) float32`` (D-15.5's shards)."""
    if config.index == "exact" or z.shape[0] == 0:
        return None, None
    from tqdm.auto import tqdm

    t = config.tuning
    projection = None
    if config.index == "hnsw_pca":
        projection = _r.fit_projection(z, t.pca_dim, sample=t.pca_sample, seed=t.seed)
        projection.setflags(write=False)
    vectors = np.empty((z.shape[0], z.shape[1] if projection is None else projection.shape[1]), np.float32)
    for s, block in row_blocks(z, 16384):  # plain reads: a memory-mapped staging file stays on disk
        vectors[s:s + block.shape[0]] = block if projection is None else block @ projection
    with tqdm(total=z.shape[0], desc="ObjectMemory: indexing", unit="obj", disable=not progress) as bar:
        index = _r.HnswIndex.build(vectors, m=t.hnsw_m, ef_construction=t.ef_construction,
                                   seed=t.seed, num_threads=config.num_threads,
                                   shard_size=t.shard_size, space=t.hnsw_space, progress=bar)
    return projection, index
