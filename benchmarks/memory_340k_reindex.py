"""Benchmark: the retrieval defaults at 351k entries (issue 15 item 4, docs/decisions.md D-15.5).

Usage: ``python benchmarks/memory_340k_reindex.py --work WORK [--queries 10000] [--batch 500]``
after ``benchmarks/memory_340k.py --work WORK`` has built ``WORK/exact`` (and ``WORK/compact``).

1. queries: ``--queries`` GT cars of ``drone`` scenes (another platform), the same seeded stream
   as memory_340k.py's (its ``queries.npy`` is extended when it holds fewer).
2. index: the exact memory's index is rebuilt with today's ``MemoryConfig()`` index settings by
   the library's own ``ObjectMemory._build_index`` (PCA fit on the same seeded sample, HNSW
   shards), timed; the memory's arrays are reused as they are (re-encoding 351k crops is what
   memory_340k.py measures).
3. retrieval, interleaved batch by batch (the machine is shared; ms/query = median over batches):
   ``exact`` = blocked float32 brute force + exact re-rank + gate ("full-precision exact search",
   the baseline of every ratio); ``before`` = the index the memory was saved with (one HNSW graph,
   hnswlib ``ip``, M 12) queried as before (``index_candidates = 32``, ef 192); ``shipped`` = the
   rebuilt index with today's defaults; ``compact`` = the compact memory (its codes re-rank) with
   the rebuilt index, when WORK/compact exists and its projection is the same.
   Gate identical = same (accepted, top-1 index, voted label) as ``exact``; recall@5 of the
   re-ranked top 5.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np


def _load() -> str:
    return "load avg {:.1f} / {:.1f} / {:.1f} (1/5/15 min) on {} cores".format(*os.getloadavg(), os.cpu_count())


def queries(work: Path, n: int) -> np.ndarray:
    from simfuse.descriptor import encode_crops
    from simfuse.synthetic import generate_scene

    fn = work / "queries.npy"
    if fn.exists() and np.load(fn, mmap_mode="r").shape[0] >= n:
        return np.load(fn)[:n]
    qs, got, s = [], 0, 0
    while got < n:  # the stream of memory_340k.py part_queries
        sc = generate_scene("drone", seed=900_000 + s)
        enc = encode_crops(sc.points, sc.boxes, origin=sc.origin)
        qs.append(np.asarray(enc.descriptors)[np.asarray(enc.valid)])
        got += qs[-1].shape[0]
        s += 1
    q = np.concatenate(qs)[:n]
    tmp = work / ".queries.tmp.npy"
    np.save(tmp, q)
    os.replace(tmp, fn)
    return q


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--work", type=Path, required=True)
    ap.add_argument("--queries", type=int, default=10_000)
    ap.add_argument("--batch", type=int, default=500)
    args = ap.parse_args()
    from simfuse.memory import MemoryConfig, ObjectMemory
    from simfuse.memory import _retrieval as R

    print(f"start: {_load()}", flush=True)
    q = queries(args.work, args.queries)
    before = ObjectMemory.load(args.work / "exact", mmap=True, verify=False)
    n = len(before)
    print(f"{n} entries, {q.shape[0]} drone queries; saved index: {before._index.n_shards} graph(s), "
          f"space {before._index.space!r}, M {before.config.tuning.hnsw_m}", flush=True)
    new_cfg = MemoryConfig()
    cfg = dataclasses_replace(before.config, new_cfg)
    t0 = time.perf_counter()
    projection, index = ObjectMemory._build_index(before.descriptors, cfg, progress=False)
    build_s = time.perf_counter() - t0
    print(f"index rebuilt with MemoryConfig() settings (M {cfg.tuning.hnsw_m}, {cfg.tuning.hnsw_space}, shard_size "
          f"{cfg.tuning.shard_size} -> {index.n_shards} shards, ef_construction {cfg.tuning.ef_construction}): {build_s:.0f} s "
          f"(PCA fit + projection + HNSW); {_load()}", flush=True)
    same_proj = np.array_equal(projection, before._projection)
    shipped = ObjectMemory._from_state(cfg, before._a, n_skipped=before.n_skipped, n_features=before.n_features,
                                       projection=projection, index=index, info={})
    old = before.with_config(index_candidates=R.candidate_count(before.config.k), ef_search=192)
    calls = {"exact": (shipped, True), "before": (old, False), "shipped": (shipped, False)}
    if (args.work / "compact").exists():
        c = ObjectMemory.load(args.work / "compact", mmap=True, verify=False)
        if c._projection is not None and np.array_equal(c._projection, projection):
            calls["compact"] = (ObjectMemory._from_state(dataclasses_replace(c.config, new_cfg), c._a,
                                                         n_skipped=c.n_skipped, n_features=c.n_features,
                                                         projection=projection, index=index, info={},
                                                         book=c._book), False)
        else:
            print("compact memory's projection differs: compact row skipped", flush=True)
    k = cfg.k
    ok = np.ones(args.batch, bool)

    def ranked(mem, b, ex):
        idx, sim = mem._ranked(b, ok[:b.shape[0]], k, ex)
        return idx, R.gate(idx, sim, np.asarray(mem.labels), k, cfg.delta_1, cfg.delta_n)

    for mem, ex in calls.values():  # warm-up: numba, page faults of the index
        ranked(mem, q[:min(50, len(q))], ex)
    times = {key: [] for key in calls}
    outs = {key: [] for key in calls}
    for s in range(0, q.shape[0], args.batch):
        b = q[s:s + args.batch]
        for key, (mem, ex) in calls.items():
            t1 = time.perf_counter()
            outs[key].append(ranked(mem, b, ex))
            times[key].append((time.perf_counter() - t1) / b.shape[0] * 1e3)
        print(f"  {s + b.shape[0]} queries: " + ", ".join(f"{key} {v[-1]:.2f}" for key, v in times.items())
              + f" ms/query; {_load()}", flush=True)
    ref_idx = np.concatenate([o[0] for o in outs["exact"]])
    ref = [np.concatenate([o[1][f] for o in outs["exact"]]) for f in range(4)]
    res = {"entries": n, "queries": int(q.shape[0]), "build_index_s": build_s, "same_projection": bool(same_proj),
           "shards": index.n_shards, "load": _load()}
    ex_ms = float(np.median(times["exact"]))
    print(f"retrieval, {q.shape[0]} drone queries, batches of {args.batch} ({_load()}):")
    for key in calls:
        idx = np.concatenate([o[0] for o in outs[key]])
        acc, top, lab = (np.concatenate([o[1][f] for o in outs[key]]) for f in (0, 1, 3))
        same = (acc == ref[0]) & (top == ref[1]) & (lab == ref[3])
        rec = float(np.mean([len(set(idx[i, :5]) & set(ref_idx[i, :5])) / 5 for i in range(idx.shape[0])]))
        ms = float(np.median(times[key]))
        res[key] = {"ms_per_query": ms, "speedup": ex_ms / ms, "gate_identical": float(same.mean()),
                    "differ": int((~same).sum()), "accepted_identical": float(np.mean(acc == ref[0])),
                    "top1_identical": float(np.mean(top == ref[1])), "recall5": rec}
        print(f"  {key:8s} {ms:8.3f} ms/query ({ex_ms / ms:5.1f}x brute force)  gate identical {same.mean():.5f} "
              f"({(~same).sum()} differ; accepted {res[key]['accepted_identical']:.5f}, top-1 "
              f"{res[key]['top1_identical']:.5f})  recall@5 {rec:.5f}", flush=True)
    out = args.work / "reindex.json"
    out.write_text(json.dumps(res, indent=1))
    print(f"end: {_load()}; wrote {out}")


def dataclasses_replace(stored, new):
    """``stored`` with ``new``'s index settings (what a build with today's defaults would use)."""
    import dataclasses

    fields = ("hnsw_m", "hnsw_space", "shard_size", "ef_construction", "ef_search", "index_candidates")
    return dataclasses.replace(stored, tuning=dataclasses.replace(
        stored.tuning, **{f: getattr(new.tuning, f) for f in fields}))


if __name__ == "__main__":
    sys.exit(main())
