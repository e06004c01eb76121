"""Why does (or doesn't) Target Simulation help? Per-component errors of pseudo vs repaired boxes.

    python -m experiments.selftrain.diagnose --source vehicle --target drone [--world hard] [--ckpt PATH] [--n 100]
        [--repair paper|verified] [--score-threshold T]

Loads a source-only checkpoint written by :mod:`experiments.selftrain.ablation` (seed 0 by
default), runs it as the teacher on the default target-train scans (score >= the run's
``pseudo_threshold``, or ``--score-threshold``; a teacher with no box above it is a clear error),
repairs every scan with ``simfuse.repair_scan`` exactly as the ``ts`` arm's first refresh does
(``--repair`` as the ablation's, docs/decisions.md D-14.7: the verified mode calibrates the memory
on the same seeded source-train subset), and compares every pseudo box before and after repair
with its best-IoU GT: 3D / BEV IoU, BEV centre distance, |dz|, relative size error, yaw axis error (mod pi), overall
and by GT point support. Also the memory match rate and the top-1 similarity quantiles.
Prints a table and writes ``<out>/<source>_<target>_diagnose[_<frame>][_verified].json``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

import simfuse
from simfuse.metrics import match_to_gt, yaw_error
from simfuse.synthetic import generate_scenes

from .ablation import car_only
from .config import DetectorConfig, default_config
from .model import BEVDetector
from .repair_modes import REPAIR_MODES, prepare_repair
from .train import predict


def _errors(boxes: np.ndarray, gt: np.ndarray) -> dict:
    m3, mb = match_to_gt(boxes, gt), match_to_gt(boxes, gt, iou="bev")
    g = gt[np.maximum(mb.gt_index, 0)]
    ok = mb.gt_index >= 0
    return {"iou3d": m3.iou, "ioubev": mb.iou, "ok": ok,
            "centre": np.hypot(*(boxes[:, :2] - g[:, :2]).T), "dz": np.abs(boxes[:, 2] - g[:, 2]),
            "size": np.abs(boxes[:, 3:6] / g[:, 3:6] - 1).mean(1),
            "yaw_axis": np.asarray(yaw_error(boxes, g, flip_invariant=True))}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m experiments.selftrain.diagnose", description=__doc__.split("\n\n")[0])
    p.add_argument("--source", default="vehicle")
    p.add_argument("--target", default="drone")
    p.add_argument("--world", choices=("default", "hard"), default="hard",
                   help="the world the checkpoint was trained on (as ablation.py --world)")
    p.add_argument("--ckpt")
    p.add_argument("--n", type=int, default=100, help="target-train scans (the default run's first n)")
    p.add_argument("--out", default="out/selftrain")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--frame", default=None, help="descriptor frame override (e.g. 'ray'); default: MemoryConfig()'s")
    p.add_argument("--score-threshold", type=float, default=None,
                   help="teacher score threshold (default: the run's pseudo_threshold)")
    p.add_argument("--repair", choices=REPAIR_MODES, default="verified",
                   help="the repair to diagnose (as ablation.py --repair, default verified since docs/decisions.md "
                        "D-11.18; D-14.7)")
    a = p.parse_args(argv)
    torch.set_num_threads(a.threads)
    torch.set_flush_denormal(True)
    run = default_config()
    out = Path(a.out)
    ck = Path(a.ckpt) if a.ckpt else out / "ckpt" / f"{a.source}_{a.target}_{a.world}_seed0_source_only.pt"
    state = torch.load(ck, map_location="cpu")
    det = DetectorConfig(**{k: (tuple(v) if isinstance(v, list) else v) for k, v in state["detector"].items()})
    model = BEVDetector(det)
    model.load_state_dict(state["state_dict"])
    b = run.scene_seed
    src = [car_only(s) for s in generate_scenes(a.source, range(b, b + run.n_source_train), world=a.world, progress=False)]
    tgt = [car_only(s) for s in generate_scenes(a.target, range(b + 2 * 10 ** 5, b + 2 * 10 ** 5 + a.n), world=a.world,
                                                progress=False)]
    mem_cfg = simfuse.MemoryConfig()
    if a.frame:
        import dataclasses
        mem_cfg = dataclasses.replace(mem_cfg, descriptor=dataclasses.replace(mem_cfg.descriptor, frame=a.frame))
    memory = simfuse.ObjectMemory.build(list(simfuse.io.instances_from_scenes(src)), mem_cfg, progress=False)
    memory, cfg, _ = prepare_repair(a.repair, a.source, a.target, memory, src, seed=run.scene_seed, log=print)
    thr = run.pseudo_threshold if a.score_threshold is None else a.score_threshold
    dets = predict(model, [s.points for s in tgt], score_threshold=thr)
    rows = {"before": [], "after": []}
    support, sims, simulated = [], [], []
    for s, d in zip(tgt, dets):
        if not d.boxes.shape[0]:
            continue
        rep = simfuse.repair_scan(s.points, d.boxes, d.labels, d.scores, memory, origin=s.origin, config=cfg)
        rows["before"].append(_errors(d.boxes, s.boxes))
        rows["after"].append(_errors(rep.boxes, s.boxes))
        gi = match_to_gt(d.boxes, s.boxes, iou="bev").gt_index
        support.append(np.where(gi >= 0, s.num_points[np.maximum(gi, 0)], -1))
        sims.append(rep.similarity)
        simulated.append(rep.simulated)
    if not rows["before"]:
        p.error(f"the teacher {ck} has no box with score >= {thr:g} on the {len(tgt)} target scans: nothing to "
                "diagnose (a weaker checkpoint needs a lower --score-threshold)")
    cat = {k: {f: np.concatenate([r[f] for r in v]) for f in v[0]} for k, v in rows.items()}
    sup, sim, simm = np.concatenate(support), np.concatenate(sims), np.concatenate(simulated)
    bins = {"0-15": (sup >= 0) & (sup <= 15), "16-30": (sup >= 16) & (sup <= 30), ">=31": sup >= 31, "all": sup >= -1}
    res = {"repair": a.repair, "gate": cfg.gate.name, "n_pseudo": int(sup.size), "match_rate": float(simm.mean()),
           "similarity_quantiles": {q: float(np.quantile(sim[np.isfinite(sim)], q)) for q in (0.05, 0.25, 0.5, 0.75, 0.95)},
           "memory": {"delta_1": memory.config.delta_1, "delta_n": memory.config.delta_n,
                      "frame": memory.config.descriptor.frame}, "bins": {}}
    print(f"{a.source}->{a.target} (descriptor frame {memory.config.descriptor.frame}): {sup.size} pseudo boxes, match rate {100 * simm.mean():.1f} %, top-1 similarity "
          f"median {res['similarity_quantiles'][0.5]:.4f} (delta_1 {memory.config.delta_1})")
    print(f"{'bin':>6} {'n':>5} | {'IoU3D':>11} | {'IoU_BEV':>11} | {'centre m':>11} | {'|dz| m':>11} | "
          f"{'size rel':>11} | {'yaw axis deg':>13}   (pseudo -> repaired, matched rows only)")
    for name, mk in bins.items():
        mk = mk & simm
        d = {}
        for f in ("iou3d", "ioubev", "centre", "dz", "size", "yaw_axis"):
            bv, av = cat["before"][f][mk], cat["after"][f][mk]
            d[f] = [float(np.mean(bv)) if bv.size else None, float(np.mean(av)) if av.size else None]
        res["bins"][name] = {"n": int(mk.sum()), **d}
        if mk.any():
            fmt = lambda f, s=1.0: f"{d[f][0] * s:5.2f}->{d[f][1] * s:5.2f}"  # noqa: E731
            print(f"{name:>6} {int(mk.sum()):>5} | {fmt('iou3d')} | {fmt('ioubev')} | {fmt('centre')} | {fmt('dz')} | "
                  f"{fmt('size')} | {fmt('yaw_axis', 180 / np.pi):>13}")
    out.mkdir(parents=True, exist_ok=True)
    path = out / (f"{a.source}_{a.target}_diagnose{'_' + a.frame if a.frame else ''}"
                  f"{'_verified' if a.repair == 'verified' else ''}.json")
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(res, indent=1, default=str))
    tmp.replace(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
