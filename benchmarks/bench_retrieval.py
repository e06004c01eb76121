"""Benchmark: Object Memory retrieval (simfuse.memory, method.md §2.4).

Goals (issue): on >= 100k entries, recall@5 >= 0.99 against exact cosine search and >= 10x faster
than blocked numpy brute force, with the gate's answer identical to exact search.

A. Synthetic, ``--n`` (100,000) entries + ``--queries`` (1,000) queries drawn from the same
   distribution (``simfuse.memory._retrieval.structured_unit_vectors``, seed 0): clustered unit vectors of
   low intrinsic dimension, x = w m + B (c_a + 0.7 s e), normalised — a mean direction carrying
   95.5% of the energy, 1,000 clusters in a 512-d subspace with a power-law spectrum
   s_i = (i+1)^-0.6, no isotropic noise. The parameters were calibrated to be a little *harder* than
   real Point-NN descriptors of synthetic-world cars (see part B and that function's docstring);
   real nuScenes/Pi3DET descriptors may differ again — rerun part B on them.
   Baseline: ``query_descriptors(exact=True)`` / ``search(exact=True)`` = blocked float32 numpy matmul + argpartition for
   the K' = 32 candidates, then the same exact re-ranking and gate. Shipped: ``MemoryConfig()``
   defaults (HNSW, M=12, ef_construction=200, ef=192, on a 256-d uncentred-PCA projection, then
   exact 2,304-d re-ranking). Both answer the same batches of ``--batch`` queries, interleaved
   batch by batch (the machine is shared); ms/query is the median over batches of batch time /
   batch size. Single-query latency (batch of 1, median of ``--single``) too.
   recall@5 = |approx top-5 ∩ exact top-5| / 5 after re-ranking; "gate agreement" = fraction of
   queries whose whole QueryResult row (accepted, index, similarity, label, neighbours) is equal.
   The gate thresholds are set to the median exact top-1 (delta_1) and the 25% quantile of the
   exact 5th similarity (delta_n), so both outcomes occur.
A'. Plain HNSW on the full 2,304 dims (``index="hnsw"``) on the first ``--full-n`` (20,000)
   entries, to justify the projection: build rate, query time, recall.
B. Real descriptors: a memory of the GT cars of ``--real-scenes`` (150) synthetic vehicle scenes,
   queried with the GT boxes of 40 drone scenes (cross-platform), approx vs exact.

Run: ``python benchmarks/bench_retrieval.py`` (about 3-4 minutes on 2 cores).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from simfuse.memory import _retrieval as R
from simfuse.memory import MemoryConfig, ObjectMemory, QueryResult, SourceInstance

BOX = np.array([0.0, 0.0, 0.0, 4.0, 2.0, 1.5, 0.0])


def _instances(n):
    pt = np.zeros((1, 4), np.float32)
    org = np.zeros(3)
    return [SourceInstance(pt, BOX, 1 + (i % 3), org, f"f{i // 25}", i % 25) for i in range(n)]


def _timed_batches(fn, q, batch):
    times, outs = [], []
    for s in range(0, q.shape[0], batch):
        t0 = time.perf_counter()
        outs.append(fn(q[s:s + batch]))
        times.append((time.perf_counter() - t0) / min(batch, q.shape[0] - s))
    return float(np.median(times)) * 1e3, outs


def _cat(results):
    return type(results[0])(*(np.concatenate([np.asarray(r[i]) for r in results]) for i in range(len(results[0]))))


def _recall(a, e, k=5):
    return float(np.mean([len(set(a[i, :k]) & set(e[i, :k])) / k for i in range(a.shape[0])]))


def _agreement(a: QueryResult, b: QueryResult) -> float:
    same = np.ones(len(a.accepted), bool)
    for x, y in zip(a, b):
        x, y = np.asarray(x), np.asarray(y)
        same &= (x == y).reshape(len(same), -1).all(axis=1)
    return float(same.mean())


def _compare(mem, q, batch, label):
    """Exact vs shipped on the same batches, interleaved batch by batch (so both see the same load
    on a shared machine); returns a dict of results and prints them."""
    ex_s = mem.search(q[:batch], k=5, exact=True)  # warm-up (numba cache, page faults)
    ex_s = _cat([mem.search(q[s:s + batch], k=5, exact=True) for s in range(0, q.shape[0], batch)])
    d1 = float(np.median(ex_s.similarity[:, 0]))
    dn = float(np.quantile(ex_s.similarity[:, 4], 0.25))
    gated = mem.with_config(delta_1=d1, delta_n=dn)
    gated.query_descriptors(q[:batch])
    t = {"ex": [], "ap": [], "gx": [], "ga": []}
    out = {"ex": [], "ap": [], "gx": [], "ga": []}
    calls = {"ex": lambda b: mem.search(b, k=5, exact=True), "ap": lambda b: mem.search(b, k=5),
             "gx": lambda b: gated.query_descriptors(b, exact=True), "ga": lambda b: gated.query_descriptors(b)}
    for s in range(0, q.shape[0], batch):
        b = q[s:s + batch]
        for key, fn in calls.items():
            t0 = time.perf_counter()
            out[key].append(fn(b))
            t[key].append((time.perf_counter() - t0) / b.shape[0] * 1e3)
    ms = {k: float(np.median(v)) for k, v in t.items()}
    ex_s, ap_s, gx, ga = (_cat(out[k]) for k in ("ex", "ap", "gx", "ga"))
    rec = _recall(ap_s.index, ex_s.index)
    agree = _agreement(ga, gx)
    print(f"[{label}] N={len(mem)} Q={q.shape[0]} batch={batch}")
    print(f"  search k=5     exact {ms['ex']:8.3f} ms/query   shipped {ms['ap']:8.3f} ms/query   "
          f"ratio {ms['ex'] / ms['ap']:6.1f}x")
    print(f"  query (gate)   exact {ms['gx']:8.3f} ms/query   shipped {ms['ga']:8.3f} ms/query   "
          f"ratio {ms['gx'] / ms['ga']:6.1f}x")
    print(f"  recall@5 {rec:.5f}   top-1 equal {np.mean(ap_s.index[:, 0] == ex_s.index[:, 0]):.5f}   "
          f"gate agreement {agree:.5f} (delta_1={d1:.5f}, delta_n={dn:.5f}, accepted {gx.accepted.mean():.3f})")
    return {"exact_ms": ms["gx"], "ms": ms["ga"], "recall": rec, "agree": agree}


def part_a(args):
    t0 = time.perf_counter()
    z, _ = R.structured_unit_vectors(args.n + args.queries, seed=0)
    q, z = z[args.n:], z[:args.n]
    print(f"generated {args.n} + {args.queries} structured descriptors in {time.perf_counter() - t0:.1f} s")
    t0 = time.perf_counter()
    mem = ObjectMemory.from_descriptors(z, _instances(args.n), MemoryConfig(), progress=False)
    info = mem.build_info
    print(f"shipped index ({mem.config.index}, pca_dim={mem.config.tuning.pca_dim}, M={mem.config.tuning.hnsw_m}, "
          f"ef={mem.config.tuning.ef_search}): built in {time.perf_counter() - t0:.1f} s "
          f"(projection + HNSW {info['index_seconds']:.1f} s = {args.n / info['index_seconds']:.0f} entries/s)")
    res = _compare(mem, q, args.batch, "A: synthetic structured")
    ex1, ap1 = [], []
    for i in range(args.single):
        ex1.append(_timed_batches(lambda b: mem.search(b, k=5, exact=True), q[i:i + 1], 1)[0])
        ap1.append(_timed_batches(lambda b: mem.search(b, k=5), q[i:i + 1], 1)[0])
    ex1, ap1 = float(np.median(ex1)), float(np.median(ap1))
    print(f"  single query   exact {ex1:8.3f} ms          shipped {ap1:8.3f} ms          ratio {ex1 / ap1:6.1f}x")
    ok = res["recall"] >= 0.99 and res["exact_ms"] / res["ms"] >= 10 and res["agree"] == 1.0
    print(f"  goals (recall@5 >= 0.99, gate >= 10x faster, gate identical): {'MET' if ok else 'NOT MET'}")
    for ef in args.other_ef:
        _compare(mem.with_config(ef_search=ef), q, args.batch, f"A: same index, ef_search={ef}")
    return z, q


def part_a2(args, z, q):
    n = min(args.full_n, z.shape[0])
    t0 = time.perf_counter()
    mem = ObjectMemory.from_descriptors(z[:n], _instances(n), MemoryConfig(index="hnsw"), progress=False)
    bt = mem.build_info["index_seconds"]
    print(f"[A': plain HNSW on 2,304 dims] N={n}: HNSW build {bt:.1f} s = {n / bt:.0f} entries/s "
          f"(total {time.perf_counter() - t0:.1f} s)")
    pca = ObjectMemory.from_descriptors(z[:n], _instances(n), MemoryConfig(), progress=False)
    bt2 = pca.build_info["index_seconds"]
    print(f"  for comparison, shipped PCA-256 index on the same {n}: {bt2:.1f} s = {n / bt2:.0f} entries/s")
    _compare(mem, q[:500], args.batch, "A': plain HNSW, full dim")


def part_b(args):
    from simfuse.descriptor import encode_crops
    from simfuse.io.gt_database import instances_from_scenes
    from simfuse.synthetic import generate_scene

    t0 = time.perf_counter()
    scenes = [generate_scene("vehicle", seed=s) for s in range(args.real_scenes)]
    mem = ObjectMemory.build(instances_from_scenes(scenes), MemoryConfig(), progress=False)
    t1 = time.perf_counter()
    qs = []
    for s in range(40):
        sc = generate_scene("drone", seed=10_000 + s)
        enc = encode_crops(sc.points, sc.boxes, origin=sc.origin)
        qs.append(np.asarray(enc.descriptors)[np.asarray(enc.valid)])
    q = np.concatenate(qs)
    print(f"real descriptors: {len(mem)} vehicle entries ({args.real_scenes} scenes, built in {t1 - t0:.1f} s), "
          f"{q.shape[0]} drone queries")
    _compare(mem, q, args.batch, "B: real Point-NN descriptors, vehicle memory <- drone queries")


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, default=100_000)
    ap.add_argument("--queries", type=int, default=1000)
    ap.add_argument("--batch", type=int, default=100)
    ap.add_argument("--single", type=int, default=20)
    ap.add_argument("--full-n", type=int, default=20_000)
    ap.add_argument("--real-scenes", type=int, default=150)
    ap.add_argument("--other-ef", type=int, nargs="*", default=[128, 256], help="also measure these ef_search values")
    ap.add_argument("--skip", default="", help="comma-separated parts to skip: a2,b")
    args = ap.parse_args()
    skip = set(filter(None, args.skip.split(",")))
    z, q = part_a(args)
    if "a2" not in skip:
        part_a2(args, z, q)
    del z
    if "b" not in skip:
        part_b(args)


if __name__ == "__main__":
    main()
