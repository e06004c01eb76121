"""Repair quality on the synthetic world (and the real KITTI frame), and the per-pair presets of
Target Simulation's ``tau_az``, ``tau_el``, ``n_min``, ``phi_max`` (method.md §3).

For each platform pair: a memory from source scenes, teacher pseudo labels on target scenes
(``emulate_teacher``), the memory queried once per frame, then Target Simulation run with every
configuration of a small grid. Box metrics (IoU, yaw) do not depend on the four parameters — the
replacement box comes from the source GT and the ray alignment — so the grid is scored on the
*points*: the view fidelity of the inserted points, i.e. the symmetric Chamfer distance (in the
box frame) between the simulated object and what the target sensor really saw of the GT car the
pseudo box belongs to (synthetic: the GT car's points in the target scan). The lowest median
Chamfer wins; the repair report (match rate, IoU/yaw before/after, points per object,
box-point consistency) is printed for the winner and for the provisional default.

    python benchmarks/repair_quality.py                      # all pairs + the KITTI frame
    python benchmarks/repair_quality.py --pairs vehicle:drone --frames 20 --quick

The nuscenes_hdl32 source goes through the real file formats: its scenes are written as an
OpenPCDet nuScenes gt database (5 columns, intensity 0-255, time lag) and read back with the
importer, then repair 4-column KITTI-like targets (intensity rescaled by 1/255).
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import sys
import tempfile
import time
from pathlib import Path
from typing import Dict, List, Tuple

import numpy as np
from scipy.spatial import cKDTree

from simfuse.boxes import points_in_boxes_mask, points_to_box_frame
from simfuse.io import instances_from_scenes, iter_openpcdet_gt_database, write_openpcdet_gt_database
from simfuse.memory import MemoryConfig, ObjectMemory
from simfuse.metrics import RepairAccumulator, match_to_gt
from simfuse.repair import RepairConfig, repair_scan
from simfuse.simulation import SimulationConfig
from simfuse.synthetic import Scene, emulate_teacher, generate_scenes, sensor_preset
from simfuse.simulation.view_filters import BeamPattern, Visibility

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
DEG = np.pi / 180.0
GRID = {
    "tau_az": [5 * DEG, 10 * DEG, 20 * DEG, 180 * DEG],
    "tau_el": [3 * DEG, 6 * DEG, 12 * DEG, 90 * DEG],
    "n_min": [8, 32],
    "phi_max": [0.0, 5 * DEG, 10 * DEG],
}


def chamfer(a: np.ndarray, b: np.ndarray) -> float:
    """Symmetric mean nearest-neighbour distance between two (n, 3) point sets (inf if one is empty)."""
    if a.shape[0] == 0 or b.shape[0] == 0:
        return float("inf")
    d1, _ = cKDTree(b).query(a)
    d2, _ = cKDTree(a).query(b)
    return float(0.5 * (d1.mean() + d2.mean()))


def source_memory(source: str, n_frames: int, seed: int, progress: bool, memory_config: MemoryConfig) -> Tuple[ObjectMemory, RepairConfig]:
    scenes = generate_scenes(source, list(range(seed, seed + n_frames)), progress=progress)
    if source == "nuscenes_hdl32":
        with tempfile.TemporaryDirectory() as tmp:
            pkl = write_openpcdet_gt_database(scenes, tmp, dataset="nuscenes")
            instances = list(iter_openpcdet_gt_database(pkl, tmp, num_point_features=5))
        # KITTI-like targets carry intensity in [0, 1]; the nuScenes database stores 0-255.
        scale = (1.0 / 255.0,)
    else:
        instances = list(instances_from_scenes(scenes))
        scale = None
    memory = ObjectMemory.build(instances, config=memory_config, progress=progress)
    return memory, RepairConfig(feature_scale=scale)


def target_frames(target: str, n_frames: int, seed: int, progress: bool) -> List[Tuple[Scene, object]]:
    scenes = generate_scenes(target, list(range(200_000 + seed, 200_000 + seed + n_frames)), progress=progress)
    return [(s, emulate_teacher(s, seed=seed + i)) for i, s in enumerate(scenes)]


def kitti_frame() -> Tuple[Scene, object]:
    d = SHARED / "data" / "kitti_000008"
    pts = np.load(d / "points.npy").astype(np.float32)
    boxes = np.load(d / "boxes.npy").astype(np.float64)
    labels = np.load(d / "labels.npy").astype(np.int64)
    scene = Scene(points=pts, boxes=boxes, labels=labels, num_points=points_in_boxes_mask(pts, boxes).sum(1),
                  origin=np.zeros(3), platform="kitti_real_000008", frame_id="000008", sensor_height=1.73,
                  roll=0.0, pitch=0.0)
    return scene, emulate_teacher(scene, seed=8)


def _fidelity(out, scene: Scene, pseudo) -> List[float]:
    """Chamfer (box frame) between each simulated object and the GT car's real target points."""
    res = []
    gt_idx = match_to_gt(pseudo.boxes, scene.boxes, iou="bev").gt_index if scene.boxes.shape[0] else None
    for e in range(out.edit.n_objects):
        r = int(out.edit.rows[e])
        g = int(gt_idx[r]) if gt_idx is not None else -1
        if g < 0:
            continue
        truth = scene.points[points_in_boxes_mask(scene.points, scene.boxes[[g]])[0]]
        if truth.shape[0] < 5:
            continue
        sim = out.edit.points[out.edit.offsets[e]:out.edit.offsets[e + 1]]
        a = points_to_box_frame(sim[:, :3], out.edit.boxes[e])
        b = points_to_box_frame(truth[:, :3], scene.boxes[g])
        res.append(chamfer(np.asarray(a, np.float64), np.asarray(b, np.float64)))
    return res


def evaluate(frames, memory, base: RepairConfig, sims: Dict[str, SimulationConfig]) -> Dict[str, dict]:
    queries = [memory.query(s.points, p.boxes, origin=s.origin) if p.boxes.shape[0] else None for s, p in frames]
    out: Dict[str, dict] = {}
    for name, sim in sims.items():
        cfg = RepairConfig(simulation=sim, feature_scale=base.feature_scale, beam_pattern=base.beam_pattern,
                           visibility=base.visibility)
        acc = RepairAccumulator()
        fid: List[float] = []
        for (scene, pl), q in zip(frames, queries):
            if q is None:
                continue
            r = repair_scan(scene.points, pl.boxes, pl.labels, pl.scores, memory, origin=scene.origin, config=cfg,
                            query=q)
            acc.add(scene.boxes, pl.boxes, r.boxes, r.simulated, scene.points, r.points, origin=scene.origin)
            fid += _fidelity(r, scene, pl)
        f = np.asarray(fid)
        out[name] = {"config": {k: (round(v / DEG, 2) if isinstance(v, float) else v) for k, v in sim.__dict__.items()},
                     "fidelity_chamfer_median_m": round(float(np.median(f)), 4) if f.size else None,
                     "fidelity_n": int(f.size), "report": acc.report().as_dict()}
    return out


def grid_configs(quick: bool, heading: str = "aligned") -> Dict[str, SimulationConfig]:
    grid = GRID if not quick else {k: v[::2] for k, v in GRID.items()}
    cfgs = {}
    for ta, te, nm, ph in itertools.product(grid["tau_az"], grid["tau_el"], grid["n_min"], grid["phi_max"]):
        cfgs[f"az{ta / DEG:.0f}_el{te / DEG:.0f}_n{nm}_phi{ph / DEG:.0f}"] = SimulationConfig(
            tau_az=ta, tau_el=te, n_min=nm, phi_max=ph, heading=heading)
    return cfgs


def run_pair(source: str, target: str, n_src: int, n_tgt: int, seed: int, quick: bool, progress: bool,
             memory_config: MemoryConfig, heading: str = "aligned") -> dict:
    t0 = time.perf_counter()
    memory, base = source_memory(source, n_src, seed, progress, memory_config)
    frames = target_frames(target, n_tgt, seed, progress) if target != "kitti_real" else [kitti_frame()]
    sims = {"default": SimulationConfig(heading=heading), **grid_configs(quick, heading)}
    res = evaluate(frames, memory, base, sims)
    scored = {k: v for k, v in res.items() if k != "default" and v["fidelity_chamfer_median_m"] is not None}
    best = min(scored, key=lambda k: scored[k]["fidelity_chamfer_median_m"]) if scored else "default"
    extra, extra_bp = {}, {}
    if best in res:
        # the beyond-the-paper visibility filter, measured on top of the winner
        vis = RepairConfig(simulation=sims[best], feature_scale=base.feature_scale, visibility=Visibility())
        extra = evaluate(frames, memory, vis, {f"{best}+visibility": sims[best]})
        # the beyond-the-paper beam-pattern filter, with the target sensor's nominal (level) beams
        sensor = sensor_preset("kitti_hdl64" if target == "kitti_real" else target)
        bp = RepairConfig(simulation=sims[best], feature_scale=base.feature_scale,
                          beam_pattern=BeamPattern(elevations=tuple(np.asarray(sensor.beam_elevations))))
        extra_bp = evaluate(frames, memory, bp, {f"{best}+beam_pattern": sims[best]})
    return {"pair": f"{source}->{target}", "memory_entries": len(memory), "frame": memory.config.descriptor.frame,
            "heading": heading,
            "delta_1": memory.config.delta_1, "delta_n": memory.config.delta_n, "frames": len(frames),
            "best": best, "best_result": res[best], "default_result": res["default"],
            "visibility_result": next(iter(extra.values()), None),
            "beam_pattern_result": next(iter(extra_bp.values()), None) if extra else None,
            "grid": {k: v["fidelity_chamfer_median_m"] for k, v in res.items()},
            "seconds": round(time.perf_counter() - t0, 1)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--pairs", nargs="+", default=["vehicle:drone", "vehicle:quadruped", "nuscenes_hdl32:kitti_hdl64",
                                                   "nuscenes_hdl32:kitti_real"])
    ap.add_argument("--source-frames", type=int, default=60)
    ap.add_argument("--frames", type=int, default=30, help="target frames per pair")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--quick", action="store_true", help="half the grid")
    ap.add_argument("--out", type=Path, default=Path("out/repair_quality.json"))
    ap.add_argument("--frame", choices=("box_center", "ray"), default=None,
                    help="descriptor frame (default: MemoryConfig()'s)")
    ap.add_argument("--delta-1", type=float, default=None, help="gate threshold (default: MemoryConfig()'s)")
    ap.add_argument("--delta-n", type=float, default=None, help="voter threshold (default: MemoryConfig()'s)")
    ap.add_argument("--heading", choices=("aligned", "pseudo"), default="aligned",
                    help="replacement heading (SimulationConfig.heading)")
    ap.add_argument("--quiet", action="store_true")
    a = ap.parse_args(argv)
    mcfg = MemoryConfig()
    if a.delta_1 is not None or a.delta_n is not None:
        mcfg = dataclasses.replace(mcfg, delta_1=a.delta_1 if a.delta_1 is not None else mcfg.delta_1,
                                   delta_n=a.delta_n if a.delta_n is not None else mcfg.delta_n)
    if a.frame is not None:
        mcfg = dataclasses.replace(mcfg, descriptor=dataclasses.replace(mcfg.descriptor, frame=a.frame))
    results = []
    for pair in a.pairs:
        src, tgt = pair.split(":")
        if tgt == "kitti_real" and not (SHARED / "data" / "kitti_000008").is_dir():
            print(f"skipping {pair}: {SHARED / 'data/kitti_000008'} not found")
            continue
        r = run_pair(src, tgt, a.source_frames, a.frames, a.seed, a.quick, not a.quiet, mcfg, a.heading)
        results.append(r)
        b, d = r["best_result"], r["default_result"]
        print(f"\n== {r['pair']}: memory {r['memory_entries']} entries, {r['frames']} target frames, {r['seconds']} s")
        print(f"best preset {r['best']}: chamfer {b['fidelity_chamfer_median_m']} m (default "
              f"{d['fidelity_chamfer_median_m']} m)")
        if r["visibility_result"]:
            print(f"  + visibility filter: chamfer {r['visibility_result']['fidelity_chamfer_median_m']} m")
        if r["beam_pattern_result"]:
            print(f"  + beam-pattern filter: chamfer {r['beam_pattern_result']['fidelity_chamfer_median_m']} m")
        print(json.dumps(b["report"], indent=1)[:3000])
    a.out.parent.mkdir(parents=True, exist_ok=True)
    tmp = a.out.with_suffix(".tmp")
    tmp.write_text(json.dumps(results, indent=2, default=float))
    tmp.replace(a.out)
    print(f"\nwrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
