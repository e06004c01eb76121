"""Benchmark: a nuScenes-sized Object Memory (issue 15), exact and compact storage side by side.

1. database: an OpenPCDet nuScenes-layout gt database of ``--scenes`` synthetic ``nuscenes_hdl32``
   sweeps, each also written ``--rotations - 1`` more times turned about the sensor axis
   (benchmarks/_nuscenes_scale.py), by ``simfuse.io.write_openpcdet_gt_database``; defaults give
   ~345k cars. Reused when ``--db`` already holds it.
2. exact build: ``simfuse memory build --storage exact`` on it in a child process, end to end
   (reading, encoding, PCA + HNSW, writing): wall time, the child's peak RSS (``wait4``).
3. compact build: ``ObjectMemory.from_descriptors(..., MemoryConfig(storage="compact"), path=...)``
   with the exact memory's descriptors, in a child process: everything but the encoding, so a
   compact build from the database costs the exact build's encoding seconds plus this (the two
   builds share every step up to the descriptors; encoding 340k crops twice did not fit the run).
4. sizes on disk per entry (descriptor data; whole directory) and ``ObjectMemory.load(mmap=True)``
   (sha256 of every file, the default, and ``verify=False``), each in a fresh process.
5. retrieval: ``--queries`` (10,000) GT cars of ``drone`` scenes (another platform). Baseline:
   ``exact=True`` = blocked float32 brute force over the exact memory's descriptors + exact
   re-ranking and the gate, "full-precision exact search". Shipped: the default query of each
   memory. Interleaved batch by batch (the machine is shared); ms/query = median over batches.
   Gate agreement = same (accepted, top-1 index, voted label); recall@5 of the re-ranked top 5.
The load average of the machine is printed at the start and the end of every part.

Run: ``python benchmarks/memory_340k.py --db /tmp/nus340k --work /tmp/mem340k`` (about 30 min on
two quiet cores; much longer on a shared machine).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
PKL = "nuscenes_dbinfos_10sweeps_withvelo.pkl"


def _load() -> str:
    return "load avg {:.1f} / {:.1f} / {:.1f} (1/5/15 min) on {} cores".format(*os.getloadavg(), os.cpu_count())


def _child(argv, env=None):
    """Run a command; returns (wall seconds, peak RSS MB of that child, stdout)."""
    t0 = time.perf_counter()
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, env=env, text=True)
    out = proc.stdout.read()
    _, status, usage = os.wait4(proc.pid, 0)
    proc.returncode = os.waitstatus_to_exitcode(status)
    if proc.returncode:
        raise RuntimeError(f"{argv[:4]} failed with exit code {proc.returncode}")
    return time.perf_counter() - t0, usage.ru_maxrss / 1024, out


def _py(part, args):
    return [sys.executable, __file__, "--part", part, "--db", str(args.db), "--work", str(args.work),
            "--queries", str(args.queries), "--batch", str(args.batch)]


def _dir_bytes(d: Path) -> dict:
    return {f.name: f.stat().st_size for f in d.iterdir()}


# --------------------------------------------------------------------------------- child parts
def part_compact(args):
    from simfuse.memory import MemoryConfig, ObjectMemory

    exact = ObjectMemory.load(args.work / "exact", mmap=True, verify=False)

    class Lazy:  # the entries one by one, never all in RAM
        def __len__(self):
            return len(exact)

        def __iter__(self):
            return (exact.instance(j) for j in range(len(exact)))

    t0 = time.perf_counter()
    mem = ObjectMemory.from_descriptors(exact.descriptors, Lazy(), MemoryConfig(storage="compact"), progress=False,
                                        path=args.work / "compact")
    return {"wall_s": time.perf_counter() - t0, "entries": len(mem), "index_s": mem.build_info["index_seconds"]}


def part_load(args, which, verify):
    from simfuse.memory import ObjectMemory

    t0 = time.perf_counter()
    mem = ObjectMemory.load(args.work / which, mmap=True, verify=verify)
    return {"load_s": time.perf_counter() - t0, "entries": len(mem)}


def part_queries(args):
    from simfuse.descriptor import encode_crops
    from simfuse.synthetic import generate_scene

    out = args.work / "queries.npy"
    if not out.exists():
        qs, n, s = [], 0, 0
        while n < args.queries:
            sc = generate_scene("drone", seed=900_000 + s)
            enc = encode_crops(sc.points, sc.boxes, origin=sc.origin)
            qs.append(np.asarray(enc.descriptors)[np.asarray(enc.valid)])
            n += qs[-1].shape[0]
            s += 1
        np.save(out, np.concatenate(qs)[:args.queries])
    return {"queries": int(np.load(out, mmap_mode="r").shape[0])}


def part_retrieval(args):
    from simfuse.memory import ObjectMemory
    from simfuse.memory import _retrieval as R

    q = np.load(args.work / "queries.npy")
    exact = ObjectMemory.load(args.work / "exact", mmap=True, verify=False)
    compact = ObjectMemory.load(args.work / "compact", mmap=True, verify=False)
    ok = np.ones(q.shape[0], bool)
    cfg = exact.config

    def ranked(mem, b, ex):
        idx, sim = mem._ranked(b, ok[:b.shape[0]], cfg.k, ex)
        return idx, sim, R.gate(idx, sim, np.asarray(mem.labels), cfg.k, cfg.delta_1, cfg.delta_n)

    for mem in (exact, compact):  # warm-up: numba caches, page faults of the index
        ranked(mem, q[:args.batch], False)
    ranked(exact, q[:8], True)
    calls = {"exact": lambda b: ranked(exact, b, True), "shipped_exact": lambda b: ranked(exact, b, False),
             "shipped_compact": lambda b: ranked(compact, b, False)}
    times = {k: [] for k in calls}
    outs = {k: [] for k in calls}
    for s in range(0, q.shape[0], args.batch):
        b = q[s:s + args.batch]
        for key, fn in calls.items():
            t0 = time.perf_counter()
            outs[key].append(fn(b))
            times[key].append((time.perf_counter() - t0) / b.shape[0] * 1e3)
    res = {"queries": int(q.shape[0]), "load": _load()}
    ref_i = np.concatenate([o[0] for o in outs["exact"]])
    ref_g = [np.concatenate([o[2][f] for o in outs["exact"]]) for f in range(3)] + \
            [np.concatenate([o[2][3] for o in outs["exact"]])]
    for key in calls:
        ms = float(np.median(times[key]))
        idx = np.concatenate([o[0] for o in outs[key]])
        acc = np.concatenate([o[2].accepted for o in outs[key]])
        top = np.concatenate([o[2].index for o in outs[key]])
        lab = np.concatenate([o[2].label for o in outs[key]])
        same = (acc == ref_g[0]) & (top == ref_g[1]) & (lab == ref_g[3])
        rec = float(np.mean([len(set(idx[i, :5]) & set(ref_i[i, :5])) / 5 for i in range(idx.shape[0])]))
        res[key] = {"ms_per_query": ms, "gate_identical": float(same.mean()),
                    "accepted_identical": float(np.mean(acc == ref_g[0])),
                    "top1_identical": float(np.mean(top == ref_g[1])), "recall5": rec,
                    "accepted": float(acc.mean())}
    return res


# -------------------------------------------------------------------------------------- driver
def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--db", type=Path, required=True, help="gt database root (written when absent)")
    ap.add_argument("--work", type=Path, required=True, help="directory for the memories and queries")
    ap.add_argument("--scenes", type=int, default=2550)
    ap.add_argument("--rotations", type=int, default=6)
    ap.add_argument("--queries", type=int, default=10_000)
    ap.add_argument("--batch", type=int, default=500)
    ap.add_argument("--part", default="all")
    args = ap.parse_args()
    if args.part != "all":
        fn = {"compact": part_compact, "queries": part_queries, "retrieval": part_retrieval,
              "load_exact": lambda a: part_load(a, "exact", True), "load_compact": lambda a: part_load(a, "compact", True),
              "load_exact_nv": lambda a: part_load(a, "exact", False),
              "load_compact_nv": lambda a: part_load(a, "compact", False)}[args.part]
        print(json.dumps(fn(args)))
        return
    args.work.mkdir(parents=True, exist_ok=True)
    report = {}
    print(f"start: {_load()}", flush=True)
    if not (args.db / PKL).exists():
        from _nuscenes_scale import write_database  # benchmarks/_nuscenes_scale.py (scripts run from this folder)

        t0 = time.perf_counter()
        write_database(args.db, args.scenes, args.rotations)
        print(f"database written in {time.perf_counter() - t0:.0f} s", flush=True)
    if not (args.work / "exact" / "manifest.json").exists():
        wall, rss, _ = _child([sys.executable, "-m", "simfuse", "--quiet", "memory", "build", "--dbinfos",
                               str(args.db / PKL), "--classes", "car", "--num-point-features", "5", "--out",
                               str(args.work / "exact"), "--storage", "exact"])
        report["build_exact"] = {"wall_s": wall, "peak_rss_mb": rss, "load": _load()}
        print(f"exact build: {wall:.0f} s, peak RSS {rss:.0f} MB; {_load()}", flush=True)
    manifest = json.loads((args.work / "exact" / "manifest.json").read_text())
    info = manifest["build_info"]
    n = manifest["counts"]["entries"]
    print(f"  {n} entries from {info['received']} instances; encoding {info['encode_seconds']:.0f} s "
          f"({n / info['encode_seconds']:.0f} entries/s), PCA + HNSW {info['index_seconds']:.0f} s", flush=True)
    wall, rss, out = _child(_py("compact", args))
    c = json.loads(out.strip().splitlines()[-1])
    report["build_compact"] = {"wall_s": wall, "peak_rss_mb": rss, **c, "load": _load()}
    print(f"compact from descriptors: {c['wall_s']:.0f} s (PCA + HNSW + codes {c['index_s']:.0f} s), peak RSS "
          f"{rss:.0f} MB -> a compact build from the database ~ {info['encode_seconds'] + c['wall_s']:.0f} s; "
          f"{_load()}", flush=True)
    for which in ("exact", "compact"):
        sizes = _dir_bytes(args.work / which)
        desc = sum(v for k, v in sizes.items() if k.startswith(("descriptors", "codes", "code_")))
        total = sum(sizes.values())
        report[f"size_{which}"] = {"descriptor_bytes_per_entry": desc / n, "store_bytes_per_entry": total / n,
                                   "files": sizes}
        print(f"{which:8s} on disk: descriptor data {desc / n:7.0f} B/entry, whole store {total / n:7.0f} B/entry "
              f"({total / 2**30:.2f} GiB): " + ", ".join(f"{k} {v / n:.0f}" for k, v in sorted(sizes.items())),
              flush=True)
        for verify in (True, False):
            _, _, out = _child(_py(f"load_{which}" + ("" if verify else "_nv"), args))
            r = json.loads(out.strip().splitlines()[-1])
            report[f"load_{which}_{'verify' if verify else 'noverify'}"] = r
            print(f"  ObjectMemory.load(mmap=True, verify={verify}): {r['load_s']:.2f} s", flush=True)
    _child(_py("queries", args))
    _, rss, out = _child(_py("retrieval", args))
    r = json.loads(out.strip().splitlines()[-1])
    report["retrieval"] = r
    ex = r["exact"]["ms_per_query"]
    print(f"retrieval, {r['queries']} drone queries, batches of {args.batch} ({r['load']}):")
    for key in ("exact", "shipped_exact", "shipped_compact"):
        x = r[key]
        print(f"  {key:16s} {x['ms_per_query']:8.3f} ms/query  ({ex / x['ms_per_query']:5.1f}x brute force)  "
              f"gate identical {x['gate_identical']:.5f} (accepted {x['accepted_identical']:.5f}, top-1 "
              f"{x['top1_identical']:.5f})  recall@5 {x['recall5']:.5f}  accepted {x['accepted']:.3f}")
    print(f"end: {_load()}")
    (args.work / "report.json").write_text(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
