"""Benchmark: building, saving and loading an Object Memory (simfuse.memory, method.md §2.3).

Each part runs in its own process so that its peak RSS (``resource.getrusage(RUSAGE_SELF).ru_maxrss``)
is its own; "inputs" is the RSS once the inputs exist, before the measured step.

1. encode: ``ObjectMemory.build`` on the GT cars of ``--scenes`` (200) synthetic vehicle scenes,
   real Point-NN encoding (numba) + PCA projection + HNSW: entries/s of each stage.
2. 100k: ``ObjectMemory.from_descriptors`` on ``--n`` (100,000) entries with *precomputed* synthetic
   descriptors (``simfuse.memory._retrieval.structured_unit_vectors``; encoding 100k real crops would take
   ~n / (rate of part 1) s on its own, printed as an estimate) and synthetic points, 4 columns, per-entry
   counts resampled from the GT cars of 30 vehicle scenes: validation + packing, PCA + HNSW,
   peak RSS; then ``save`` (with sha256 of every file).
3. load: ``ObjectMemory.load`` of that directory with ``mmap=True`` and ``mmap=False`` (separate
   processes), RSS after loading and after 1,000 queries, split into anonymous memory (must sit in
   RAM) and file-backed pages (memory-mapped files: page cache the kernel can drop).

The baseline the build is compared with is the size of what it stores (descriptors + points).
Run: ``python benchmarks/bench_memory_build.py`` (about 3-4 minutes on 2 cores).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time

import numpy as np


def _rss_mb(field: str = "VmRSS") -> float:
    """Current resident memory in MB: ``VmRSS`` (all), ``RssAnon`` (heap: what must sit in RAM) or
    ``RssFile`` (file-backed pages, e.g. a memory map: page cache the kernel can drop)."""
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field + ":"):
                return int(line.split()[1]) / 1024
    return float("nan")


def _peak_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def part_encode(args) -> dict:
    from simfuse.io.gt_database import instances_from_scenes
    from simfuse.memory import MemoryConfig, ObjectMemory
    from simfuse.synthetic import generate_scene

    scenes = [generate_scene("vehicle", seed=s) for s in range(args.scenes)]
    inst = list(instances_from_scenes(scenes))
    del scenes
    ObjectMemory.build(inst[:8], MemoryConfig(index="exact"), progress=False)  # numba warm-up
    rss0 = _rss_mb()
    t0 = time.perf_counter()
    mem = ObjectMemory.build(inst, MemoryConfig(), progress=False)
    wall = time.perf_counter() - t0
    info = mem.build_info
    return {"entries": len(mem), "wall_s": wall, "encode_s": info["encode_seconds"], "index_s": info["index_seconds"],
            "encode_rate": len(mem) / info["encode_seconds"], "rate": len(mem) / wall,
            "inputs_mb": rss0, "peak_mb": _peak_mb()}


def part_100k(args) -> dict:
    from simfuse.memory import _retrieval as R
    from simfuse.io.gt_database import instances_from_scenes
    from simfuse.memory import MemoryConfig, ObjectMemory, SourceInstance
    from simfuse.synthetic import generate_scene

    counts_pool = np.array([i.points.shape[0] for i in
                            instances_from_scenes(generate_scene("vehicle", seed=900 + s) for s in range(30))])
    rng = np.random.default_rng(0)
    z, cl = R.structured_unit_vectors(args.n, seed=0)
    counts = rng.choice(counts_pool, size=args.n)
    pts_all = rng.normal(0, 1, (int(counts.sum()), 4)).astype(np.float32)
    off = np.concatenate([[0], np.cumsum(counts)])
    box = np.array([0.0, 0.0, 0.0, 4.2, 1.8, 1.5, 0.0])
    org = np.zeros(3)
    inst = [SourceInstance(pts_all[off[i]:off[i + 1]], box, 1 + int(cl[i] % 3), org, f"frame_{i // 25:06d}", i % 25)
            for i in range(args.n)]
    rss0 = _rss_mb()
    stored_mb = (z.nbytes + pts_all.nbytes) / 2**20
    t0 = time.perf_counter()
    mem = ObjectMemory.from_descriptors(z, inst, MemoryConfig(), progress=False)
    wall = time.perf_counter() - t0
    info = mem.build_info
    peak = _peak_mb()
    t1 = time.perf_counter()
    mem.save(args.dir)
    save_s = time.perf_counter() - t1
    size_mb = sum(os.path.getsize(os.path.join(args.dir, f)) for f in os.listdir(args.dir)) / 2**20
    return {"entries": len(mem), "points": int(counts.sum()), "wall_s": wall, "pack_s": info["encode_seconds"],
            "index_s": info["index_seconds"], "rate": len(mem) / wall, "inputs_mb": rss0, "peak_mb": peak,
            "stored_mb": stored_mb, "save_s": save_s, "dir_mb": size_mb}


def part_load(args, mmap: bool) -> dict:
    from simfuse.memory import _retrieval as R
    from simfuse.memory import ObjectMemory

    q = R.structured_unit_vectors(args.n + 1000, seed=0)[0][args.n:].copy()
    rss0 = _rss_mb()
    t0 = time.perf_counter()
    mem = ObjectMemory.load(args.dir, mmap=mmap, verify=True)
    load_s = time.perf_counter() - t0
    rss_loaded = (_rss_mb(), _rss_mb("RssAnon"), _rss_mb("RssFile"))
    mem.query_descriptors(q[:10])  # warm-up (numba cache load)
    t1 = time.perf_counter()
    r = mem.query_descriptors(q)
    query_s = time.perf_counter() - t1
    t2 = time.perf_counter()
    ObjectMemory.load(args.dir, mmap=mmap, verify=False)
    fast_s = time.perf_counter() - t2
    return {"mmap": mmap, "load_s": load_s, "load_noverify_s": fast_s, "rss_before_mb": rss0,
            "rss_loaded_mb": rss_loaded, "rss_after_queries_mb": (_rss_mb(), _rss_mb("RssAnon"), _rss_mb("RssFile")),
            "query_s": query_s,
            "accepted": float(np.mean(r.accepted))}


def _child(part: str, args) -> dict:
    cmd = [sys.executable, __file__, "--part", part, "--n", str(args.n), "--scenes", str(args.scenes), "--dir", args.dir]
    out = subprocess.run(cmd, check=True, capture_output=True, text=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, default=100_000)
    ap.add_argument("--scenes", type=int, default=200)
    ap.add_argument("--part", default="all", choices=["all", "encode", "100k", "load_mmap", "load_ram"])
    ap.add_argument("--dir", default="")
    args = ap.parse_args()
    if args.part != "all":
        fn = {"encode": part_encode, "100k": part_100k, "load_mmap": lambda a: part_load(a, True),
              "load_ram": lambda a: part_load(a, False)}[args.part]
        print(json.dumps(fn(args)))
        return
    tmp = tempfile.mkdtemp(prefix="simfuse_bench_memory_")
    args.dir = os.path.join(tmp, "memory")
    try:
        e = _child("encode", args)
        print(f"1. build with encoding: {e['entries']} entries in {e['wall_s']:.1f} s = {e['rate']:.0f} entries/s "
              f"(encoding {e['encode_rate']:.0f} entries/s, PCA + HNSW {e['index_s']:.1f} s); "
              f"RSS inputs {e['inputs_mb']:.0f} MB, peak {e['peak_mb']:.0f} MB")
        b = _child("100k", args)
        print(f"2. from_descriptors: {b['entries']} entries ({b['points']} points) in {b['wall_s']:.1f} s = "
              f"{b['rate']:.0f} entries/s (validate + pack {b['pack_s']:.1f} s, PCA + HNSW {b['index_s']:.1f} s)")
        print(f"   RSS inputs {b['inputs_mb']:.0f} MB (stored arrays {b['stored_mb']:.0f} MB), peak {b['peak_mb']:.0f} MB "
              f"-> build overhead {b['peak_mb'] - b['inputs_mb']:.0f} MB = "
              f"{(b['peak_mb'] - b['inputs_mb']) / b['stored_mb']:.2f} x stored")
        est = b["entries"] / e["encode_rate"] + b["wall_s"]
        print(f"   estimated full build of {b['entries']} real crops: {est:.0f} s = {b['entries'] / est:.0f} entries/s "
              f"(encoding at part 1's rate + this part)")
        print(f"   save: {b['save_s']:.1f} s for {b['dir_mb']:.0f} MB (fsync + sha256 of every file)")
        for part in ("load_mmap", "load_ram"):
            r = _child(part, args)
            la, qa = r["rss_loaded_mb"], r["rss_after_queries_mb"]
            print(f"3. load mmap={r['mmap']!s:5}: {r['load_s']:.2f} s with sha256 ({r['load_noverify_s']:.2f} s without); "
                  f"RSS {r['rss_before_mb']:.0f} MB before -> {la[0]:.0f} MB loaded (anon {la[1]:.0f} + file {la[2]:.0f}) "
                  f"-> {qa[0]:.0f} MB after 1000 queries (anon {qa[1]:.0f} + file {qa[2]:.0f}; "
                  f"{r['query_s']:.3f} ms/query)")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
