"""The similarity study that sets the gate thresholds ``delta_1`` / ``delta_n`` (method.md §2.4).

The paper gives no values. This script measures, on the synthetic world:

1. leave-one-out similarities of the source memory against itself (``memory.similarity_study``:
   each entry against all entries of *other* frames), top-1 and top-K;
2. on a cross-platform transfer (default vehicle -> drone), the top-1 similarity of emulated
   teacher pseudo objects, split into *true* (3D IoU >= 0.5 to a GT car), *poor* (a car, IoU < 0.5)
   and *false* (false positives on clutter);

and prints the threshold that best separates real cars (true and poor: Target Simulation fixes
the size and heading of both) from false pseudo objects (Youden's J), the acceptance rates around
it, and the recommended defaults: ``delta_1`` = that threshold floored to 0.01, ``delta_n`` = the
5 % quantile of the K-th leave-one-out neighbour's similarity (a voter must be as similar as the
source's own neighbours usually are), capped at ``delta_1``.

    python studies/similarity/similarity_study.py --source vehicle --target drone --out out/similarity_study.json
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np

from simfuse.boxes import iou_3d
from simfuse.descriptor import encode_crops
from simfuse.io import instances_from_scenes
from simfuse.memory import MemoryConfig, ObjectMemory, similarity_study
from simfuse.synthetic import emulate_teacher, generate_scenes

QUANTILES = (0.01, 0.05, 0.1, 0.25, 0.5, 0.75, 0.9, 0.95, 0.99)


def _q(x: np.ndarray) -> dict:
    x = x[np.isfinite(x)]
    if x.size == 0:
        return {"n": 0}
    return {"n": int(x.size), **{f"q{int(q * 100):02d}": round(float(np.quantile(x, q)), 4) for q in QUANTILES}}


def youden(pos: np.ndarray, neg: np.ndarray) -> tuple:
    """Threshold t maximising TPR(pos >= t) - FPR(neg >= t), over all observed values."""
    cand = np.unique(np.r_[pos, neg])
    best = (-1.0, float(cand[0]) if cand.size else 0.0)
    for t in cand:
        j = float(np.mean(pos >= t) - np.mean(neg >= t))
        if j > best[0]:
            best = (j, float(t))
    return best


def run(source: str, target: str, n_source: int, n_target: int, seed: int, progress: bool,
        frame: str = "box_center") -> dict:
    t0 = time.perf_counter()
    src = generate_scenes(source, list(range(seed, seed + n_source)), progress=progress)
    cfg = MemoryConfig()
    cfg = dataclasses.replace(cfg, descriptor=dataclasses.replace(cfg.descriptor, frame=frame))
    memory = ObjectMemory.build(instances_from_scenes(src), config=cfg, progress=progress)
    k = memory.config.k
    loo = similarity_study(memory, n_queries=min(3000, len(memory)), seed=seed)
    loo_top1 = np.asarray(loo.similarity)[:, 0]
    loo_topk = np.asarray(loo.similarity)[:, k - 1]

    tgt = generate_scenes(target, list(range(100_000 + seed, 100_000 + seed + n_target)), progress=progress)
    top1, ious, is_fp, npts = [], [], [], []
    for i, scene in enumerate(tgt):
        pl = emulate_teacher(scene, seed=seed + i)
        if pl.boxes.shape[0] == 0:
            continue
        enc = encode_crops(scene.points, pl.boxes, origin=scene.origin, config=memory.config.descriptor)
        res = memory.search(enc.descriptors, k=k, valid=enc.valid)
        sim = np.asarray(res.similarity)[:, 0].astype(np.float64)
        sim[~np.asarray(enc.valid)] = -np.inf
        top1.append(sim)
        iou = iou_3d(pl.boxes, scene.boxes).max(axis=1) if scene.boxes.shape[0] else np.zeros(pl.boxes.shape[0])
        ious.append(iou)
        is_fp.append(np.asarray(pl.gt_index) < 0)
        npts.append(np.asarray(enc.n_points))
    top1, ious, is_fp, npts = (np.concatenate(a) for a in (top1, ious, is_fp, npts))
    true_ = (~is_fp) & (ious >= 0.5)
    poor = (~is_fp) & (ious < 0.5)
    enc_ok = np.isfinite(top1)
    # The gate should pass real cars (well- or poorly-localised: Target Simulation fixes the size
    # and heading of both) and stop false positives on clutter.
    car = ~is_fp
    j, t_star = youden(top1[car & enc_ok], top1[is_fp & enc_ok])
    j_true, t_true = youden(top1[true_ & enc_ok], top1[is_fp & enc_ok])
    sweep = {}
    for t in np.round(np.arange(0.70, 1.0, 0.02), 2):
        sweep[f"{t:.2f}"] = {
            "accept_true": round(float(np.mean(top1[true_] >= t)), 3),
            "accept_poor": round(float(np.mean(top1[poor] >= t)), 3),
            "accept_false": round(float(np.mean(top1[is_fp] >= t)), 3) if is_fp.any() else None,
        }
    delta_1 = float(np.floor(t_star * 100) / 100)
    # A voter must itself be an acceptable match in the source's own distribution: the 5 % quantile
    # of the K-th leave-one-out neighbour, but never above delta_1 (method.md §2.4, docs/decisions.md).
    delta_n = float(min(delta_1, np.floor(float(np.quantile(loo_topk.astype(np.float64), 0.05)) * 100) / 100))
    return {
        "source": source, "target": target, "frame": frame, "source_frames": n_source, "target_frames": n_target, "seed": seed,
        "memory_entries": len(memory), "memory_skipped": int(memory.n_skipped), "k": k,
        "source_loo_top1": _q(loo_top1), "source_loo_topk": _q(loo_topk),
        "target_true_top1": _q(top1[true_]), "target_poor_top1": _q(top1[poor]), "target_false_top1": _q(top1[is_fp]),
        "counts": {"true": int(true_.sum()), "poor": int(poor.sum()), "false": int(is_fp.sum()),
                   "unencodable": int((~enc_ok).sum())},
        "youden_j_cars_vs_false": round(j, 4), "youden_threshold_cars_vs_false": round(t_star, 4),
        "youden_j_true_vs_false": round(j_true, 4), "youden_threshold_true_vs_false": round(t_true, 4),
        "acceptance_sweep": sweep,
        "recommended": {"delta_1": delta_1, "delta_n": delta_n},
        "seconds": round(time.perf_counter() - t0, 1),
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--source", default="vehicle")
    ap.add_argument("--target", default="drone")
    ap.add_argument("--source-frames", type=int, default=200)
    ap.add_argument("--target-frames", type=int, default=80)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--frame", choices=("box_center", "ray"), default="box_center", help="descriptor frame")
    ap.add_argument("--quiet", action="store_true")
    a = ap.parse_args(argv)
    rep = run(a.source, a.target, a.source_frames, a.target_frames, a.seed, not a.quiet, a.frame)
    text = json.dumps(rep, indent=2)
    print(text)
    if a.out is not None:
        a.out.parent.mkdir(parents=True, exist_ok=True)
        tmp = a.out.with_suffix(a.out.suffix + ".tmp")
        tmp.write_text(text)
        tmp.replace(a.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
