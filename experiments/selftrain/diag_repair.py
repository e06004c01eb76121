"""Where does the verified repair move the teacher's boxes? The first ST3D refresh of a testbed
transfer, repaired with the default and with single parts of it switched off.

    python -m experiments.selftrain.diag_repair --source vehicle --target drone_pi3det --sensor-frame --seed 0
        [--init source|ros] [--size-shift] [--memory plain|teacher] [--cache /work/cache/selftrain]

Loads the cached source model of the testbed (``experiments.selftrain.source.cached_source``; it
trains one when the cache has none), runs it as the teacher on the target-train scans with ST3D's
band (the first refresh: no memory ensemble yet), and repairs the positives with each variant:
``default`` (the arm's ``RepairConfig.verified()``), ``no_register`` (the BEV registration off:
the pseudo box's centre), ``dims_pseudo`` (the replacement box keeps the pseudo box's size, the
registration footprint follows it) and ``pseudo_box`` (both). For the objects every variant
replaced (the same objects: the gate's acceptance does not depend on them), against their
best-IoU target GT: mean IoU_3D / IoU_BEV before and after, BEV centre error, |dz|, mean relative
size error, yaw axis error. Target labels are read for this measurement only (a diagnosis on the
testbed, as the refresh statistics are); nothing trains on them. Prints one table.
"""

from __future__ import annotations

import argparse
import sys
from typing import Dict, List

import numpy as np
import torch

import simfuse
from simfuse.gate import VerifiedGate
from simfuse.metrics import match_to_gt
from simfuse.simulation import SimulationConfig
from simfuse.synthetic import sensor_preset

from .ablation import _gt_samples, sn_memory, testbed_scenes
from .diagnose import _errors
from .model import BEVDetector
from .objscale import size_shifted_worlds
from .repair_modes import CALIBRATION_FRAMES, prepare_repair
from .source import SourceSpec, cached_source
from .st3d import band_split, ensemble_or_replace
from .testbed import WORLD, testbed_config
from .train import predict

VARIANTS = ("default", "no_register", "dims_pseudo", "pseudo_box")


def _outside_label(points: np.ndarray, cars: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """(M, 2) int — per object: the points of the (edited) scan in its real car's region (the GT box
    ``cars[m]`` grown by 0.1 m, above its bottom face + 0.2 m) that lie outside its label box
    ``labels[m]``, and all the region's points. points: (N, 3+C); cars, labels: (M, 7)."""
    grown = cars.copy()
    grown[:, 3:6] += 0.2
    region = simfuse.points_in_boxes_mask(points, grown)
    region &= points[:, 2][None, :] > (cars[:, 2] - cars[:, 5] / 2 + 0.2)[:, None]
    inside = simfuse.points_in_boxes_mask(points, labels)
    return np.stack([(region & ~inside).sum(1), region.sum(1)], axis=1)


def variant_config(name: str) -> simfuse.RepairConfig:
    """The verified arm's repair with one part switched off (module docstring)."""
    register = name not in ("no_register", "pseudo_box")
    dims = "pseudo" if name in ("dims_pseudo", "pseudo_box") else "mean"
    return simfuse.RepairConfig.verified(gate=VerifiedGate(thresholds="calibration", register=register),
                                         simulation=SimulationConfig(heading="pseudo", cone="box", box_dims=dims))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m experiments.selftrain.diag_repair", description=__doc__.split("\n\n")[0])
    p.add_argument("--source", required=True)
    p.add_argument("--target", required=True)
    p.add_argument("--sensor-frame", action="store_true")
    p.add_argument("--size-shift", action="store_true")
    p.add_argument("--init", choices=("source", "ros"), default="source")
    p.add_argument("--memory", choices=("plain", "teacher"), default="plain")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--cache", default="/work/cache/selftrain")
    p.add_argument("--threads", type=int, default=1)
    a = p.parse_args(argv)
    torch.set_num_threads(a.threads)
    torch.set_flush_denormal(True)
    run = testbed_config().replace(seeds=(a.seed,))
    src, tgt = a.source, a.target
    if a.sensor_frame:
        src, tgt = sensor_preset(src, frame="sensor"), sensor_preset(tgt, frame="sensor")
    sw = tw = WORLD
    if a.size_shift:
        sw, tw, _ = size_shifted_worlds(WORLD, a.source, a.target)
    g, base = run.detector.grid_range, run.scene_seed
    # the run's own source-train, source-test and target-train sets (ablation.testbed_scenes)
    src_train = testbed_scenes(src, base, run.n_source_train, sw, g)
    src_test = testbed_scenes(src, base + 10 ** 5, run.n_source_test, sw, g)
    tgt_train = testbed_scenes(tgt, base + 2 * 10 ** 5, run.n_target_train, tw, g)
    sm = cached_source(SourceSpec(a.init), _gt_samples(src_train), src_train, src_test, a.seed, run, a.cache, log=print)
    model = BEVDetector(run.detector)
    model.load_state_dict(sm.state)
    dets = predict(model, [s.points for s in tgt_train], score_threshold=run.st3d.neg_thresh)
    sets = [ensemble_or_replace(None, band_split(d.boxes, d.scores, run.st3d), run.st3d) for d in dets]
    pos = [(ps.boxes[ps.positive], ps.scores[ps.positive]) for ps in sets]
    names = (getattr(src, "name", src), getattr(tgt, "name", tgt))
    if a.memory == "teacher":  # as the arm's first refresh builds it (ablation.sn_memory, D-22.24)
        res = simfuse.memory.size_residual(np.concatenate([s.boxes for s in src_train]),
                                           np.concatenate([b for b, _ in pos]))
        print(f"teacher-sized memory: residual {np.round(res, 3).tolist()} m")
        memory = sn_memory(src_train, res, "verified", *names, n_frames=CALIBRATION_FRAMES, seed=run.scene_seed)
    else:
        memory = simfuse.ObjectMemory.build(list(simfuse.io.instances_from_scenes(src_train)), simfuse.MemoryConfig(),
                                            progress=False)
        memory = prepare_repair("verified", *names, memory, src_train, seed=run.scene_seed).memory
    before: List[np.ndarray] = []
    after: Dict[str, List[np.ndarray]] = {v: [] for v in VARIANTS}
    sim: Dict[str, List[np.ndarray]] = {v: [] for v in VARIANTS}
    agree: Dict[str, List[np.ndarray]] = {v: [] for v in VARIANTS}
    gts: List[np.ndarray] = []  # each kept scene's GT boxes
    matched: List[np.ndarray] = []
    for s, (boxes, scores) in zip(tgt_train, pos):
        if boxes.shape[0] == 0 or s.boxes.shape[0] == 0:
            continue
        before.append(boxes)
        gts.append(s.boxes)
        gi = match_to_gt(boxes, s.boxes).gt_index
        matched.append(gi >= 0)
        car = s.boxes[np.maximum(gi, 0)]  # unmatched rows are left out below
        for v in VARIANTS:
            rep = simfuse.repair_scan(s.points, boxes, np.ones(boxes.shape[0], np.int64), scores, memory,
                                      origin=s.origin, config=variant_config(v))
            after[v].append(rep.boxes)
            sim[v].append(rep.simulated)
            agree[v].append(_outside_label(rep.points, car, rep.boxes))
    both = np.logical_and.reduce([np.concatenate(sim[v]) for v in VARIANTS])
    print(f"{a.source} -> {a.target}{' (sensor frames)' if a.sensor_frame else ''}, seed {a.seed}, init {a.init}, "
          f"memory {a.memory}: {both.size} positives, replaced by every variant {int(both.sum())}")

    def errs(per_scene):
        rows = [_errors(b, gt) for b, gt in zip(per_scene, gts)]
        return {k: np.concatenate([r[k] for r in rows]) for k in rows[0]}
    e0 = errs(before)
    print("\nThe edited scan against its labels, replaced objects: non-ground points of the edited scan in the "
          "real car's region (its GT box grown by 0.1 m, above its bottom + 0.2 m) that lie outside the object's "
          "label box (mean per replaced object with a GT car; share of the region's points)")
    real = both & np.concatenate(matched)
    for v in VARIANTS:
        o = np.concatenate(agree[v])[real]
        print(f"  {v:<12} outside the label {o[:, 0].mean():6.1f} of {o[:, 1].mean():6.1f} points "
              f"({100 * o[:, 0].sum() / max(o[:, 1].sum(), 1):.1f} %)")
    print("| boxes | IoU_3D | IoU_BEV | IoU_3D >= 0.7 | BEV centre (m) | abs dz (m) | size err | yaw axis (deg) |")
    print("|---|--:|--:|--:|--:|--:|--:|--:|")
    for name, e in [("teacher (before)", e0)] + [(v, errs(after[v])) for v in VARIANTS]:
        m = both & e0["ok"]
        print(f"| {name} | {e['iou3d'][m].mean():.3f} | {e['ioubev'][m].mean():.3f} | {100 * (e['iou3d'][m] >= 0.7).mean():.1f} % | "
              f"{e['centre'][m].mean():.3f} | {e['dz'][m].mean():.3f} | {e['size'][m].mean():.3f} | "
              f"{np.degrees(e['yaw_axis'][m]).mean():.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
