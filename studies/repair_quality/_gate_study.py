"""The acceptance and replacement study of studies/repair_quality/repair_quality.py (issue 11 item 4).

Per pseudo object (teacher emulator on synthetic or real frames) and configuration: accepted or
not, by category (well-localised IoU_3D >= 0.5 / poorly localised / false positive), whether the
inserted source's size is > 25 % off the GT on any axis (wrong-size), the same for the replacement
box's own size (wrong-box-size: it differs from the source's with ``SimulationConfig.box_dims``),
IoU_3D / IoU_BEV and dims error (L1 over dx, dy, dz, metres) before -> after, the ratio of
inserted points to the points the target sensor really recorded on that GT object (the GT box's
points in the target scan), and the box-frame Chamfer distance of the inserted points to those
real points.

Raw points left inside accepted replacement boxes (issue 11 item 3, D-11.8): after the edit, the
raw (not inserted) points inside the replacement box, split by the scan's local ground estimate
(:func:`simfuse.repair.clear_regions` with ``ClearReplacement()``, the same for every config) into
ground, *own* (non-ground, inside the object's GT box grown by ``OWN_MARGIN``: the real object's
part the pseudo box missed; the margin because range noise puts a tight box's surface points just
outside it — without it most "foreign" points on the synthetic world were the car's own) and
*foreign* (non-ground, outside it: neighbours, clutter; everything for a false positive); the raw
points of *other* GT objects the edit removed (collateral); and, against the GT object's real
points (its tight box), the Chamfer distance of everything inside the replacement box (inserted +
raw left, ``content_chamfer``: what a detector sees inside the label box) and the ratio of its
non-ground points to the real ones (``content_ratio``).
"""

from __future__ import annotations

import dataclasses
import pickle
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np
from scipy.spatial import cKDTree

from simfuse.boxes import enlarge_boxes, iou_3d, iou_bev, points_in_boxes_mask, points_to_box_frame
from simfuse.gate import VerifyConfig
from simfuse.memory import ObjectMemory, SourceInstance
from simfuse.gate._calibrate import _fit_bin
from simfuse.repair import ClearReplacement, RepairConfig, clear_mask, clear_regions, repair_scan
from simfuse.simulation import Resample, SimulationConfig
from simfuse.synthetic import Scene, TeacherConfig, emulate_teacher

WRONG_SIZE = float(np.log(1.25))
OWN_MARGIN = 0.1  # metres (module docstring)


def chamfer(a: np.ndarray, b: np.ndarray) -> float:
    if a.shape[0] == 0 or b.shape[0] == 0:
        return float("inf")
    return float(0.5 * (cKDTree(b).query(a)[0].mean() + cKDTree(a).query(b)[0].mean()))


def faithful(base: RepairConfig, **changes) -> RepairConfig:
    """The proposed configuration: verified gate, pseudo heading, box-extent cone, resampling."""
    return RepairConfig.verified(**{"feature_scale": base.feature_scale, **changes})


def box_size_variants(base: RepairConfig, prefix: str = "verified_faithful", **changes) -> Dict[str, RepairConfig]:
    """The verified configuration with each replacement-size policy (``SimulationConfig.box_dims`` /
    ``fit``, docs/decisions.md D-11.12) and the registration in that same box
    (``VerifyConfig.footprint``, D-11.16), keyed ``<prefix>_dims_<policy>``."""
    ref = faithful(base, **changes)
    out = {}
    for dims, fit in (("source", "scale"), ("pseudo", "scale"), ("pseudo", "crop"), ("mean", "scale")):
        name = f"{prefix}_dims_{dims}" + ("_crop" if fit == "crop" else "")
        # the registration fits in the box the label will have (VerifyConfig.footprint, D-11.16)
        out[name] = dataclasses.replace(ref, simulation=dataclasses.replace(ref.simulation, box_dims=dims, fit=fit))
    return out


def categories(scene: Scene, pl) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(cat (P,) str, gt row (P,), IoU_3D to it (P,)) for the teacher's pseudo boxes."""
    g = np.asarray(pl.gt_index, np.int64)
    iou = np.zeros(g.shape[0])
    if scene.boxes.shape[0] and g.size:
        full = np.asarray(iou_3d(pl.boxes, scene.boxes))
        iou = np.where(g >= 0, full[np.arange(g.size), np.maximum(g, 0)], 0.0)
    cat = np.where(g < 0, "fp", np.where(iou >= 0.5, "well", "poor"))
    return cat, g, iou


def evaluate(frames: Sequence, memory: ObjectMemory, cfg: RepairConfig, cache: Optional[dict] = None) -> List[dict]:
    """Per-object records of one configuration over ``frames`` [(scene, pseudo labels)].

    cache: optional dict reused across calls: the verified gate's result per (memory, verify
    config, frame), so that configurations differing only after the gate (box size policy,
    resampling, ``clear_replacement``: the clear region is built from the replacement box after
    the gate) query it once."""
    rows: List[dict] = []
    mboxes = np.asarray(memory.boxes)
    for fi, (scene, pl) in enumerate(frames):
        if pl.boxes.shape[0] == 0:
            continue
        q = None
        if cache is not None and cfg.gate.name == "verified":
            key = (id(memory), cfg.active_gate, id(scene), fi)
            if key not in cache:
                from simfuse.gate._verified import verified_query

                cache[key] = verified_query(memory, scene.points, np.asarray(pl.boxes, np.float64),
                                            np.asarray(scene.origin, np.float64), cfg.active_gate)
            q = cache[key]
        r = repair_scan(scene.points, pl.boxes, pl.labels, pl.scores, memory, origin=scene.origin, config=cfg,
                        query=q)
        cat, g, iou_b = categories(scene, pl)
        edit_row = {int(row): e for e, row in enumerate(r.edit.rows)}
        left = _left_points(scene, r, g)
        for i in range(pl.boxes.shape[0]):
            rec = {"cat": str(cat[i]), "accepted": bool(r.simulated[i]), "iou3d_before": float(iou_b[i])}
            if i in edit_row:
                rec.update(left[edit_row[i]])
            if r.simulated[i] and g[i] >= 0:
                gt = scene.boxes[g[i]]
                j = int(r.memory_index[i])
                rec["wrong_size"] = bool(np.max(np.abs(np.log(mboxes[j, 3:6] / gt[3:6]))) > WRONG_SIZE)
                # the label's own size (differs from the source's with SimulationConfig.box_dims != "source")
                rec["wrong_box_size"] = bool(np.max(np.abs(np.log(r.boxes[i, 3:6] / gt[3:6]))) > WRONG_SIZE)
                rec["iou3d_after"] = float(np.asarray(iou_3d(r.boxes[i][None], gt[None]))[0, 0])
                rec["ioubev_before"] = float(np.asarray(iou_bev(pl.boxes[i][None], gt[None]))[0, 0])
                rec["ioubev_after"] = float(np.asarray(iou_bev(r.boxes[i][None], gt[None]))[0, 0])
                rec["dims_before"] = float(np.abs(pl.boxes[i, 3:6] - gt[3:6]).sum())
                rec["dims_after"] = float(np.abs(r.boxes[i, 3:6] - gt[3:6]).sum())
                e = edit_row[i]
                ins = r.edit.points[r.edit.offsets[e]:r.edit.offsets[e + 1]]
                truth = scene.points[points_in_boxes_mask(scene.points, gt[None])[0]]
                rec["ratio"] = ins.shape[0] / truth.shape[0] if truth.shape[0] else None
                if truth.shape[0] >= 5:
                    rec["chamfer"] = chamfer(np.asarray(points_to_box_frame(ins[:, :3], r.boxes[i]), np.float64),
                                             np.asarray(points_to_box_frame(truth[:, :3], gt), np.float64))
            rows.append(rec)
    return rows


def _left_points(scene: Scene, r, g: np.ndarray) -> List[dict]:
    """Per edited object: raw points left inside / removed around its replacement box (module docstring)."""
    edit, pts = r.edit, scene.points
    if edit.n_objects == 0:
        return []
    removed = np.asarray(points_in_boxes_mask(pts, edit.clear_boxes), bool)  # (E, N)
    if edit.clear_regions is not None:
        for e in range(edit.n_objects):
            removed[e] |= clear_mask(pts, edit.clear_regions[e:e + 1])
    kept = ~removed.any(axis=0)
    floors = clear_regions(pts, edit.boxes, ClearReplacement())[:, 7]
    in_new = np.asarray(points_in_boxes_mask(pts, edit.boxes), bool)
    none = np.zeros((0, pts.shape[0]), bool)
    in_gt = np.asarray(points_in_boxes_mask(pts, scene.boxes), bool) if scene.boxes.shape[0] else none
    near_gt = (np.asarray(points_in_boxes_mask(pts, enlarge_boxes(scene.boxes, OWN_MARGIN)), bool)
               if scene.boxes.shape[0] else none)
    out = []
    for e, row in enumerate(edit.rows):
        gi = int(g[row]) if row < g.size else -1
        own = near_gt[gi] if gi >= 0 else np.zeros(pts.shape[0], bool)
        other = (in_gt.any(axis=0) & ~own) if in_gt.shape[0] else np.zeros(pts.shape[0], bool)
        stay = kept & in_new[e]
        above = pts[:, 2] > floors[e]
        rec = {"left_ground": int((stay & ~above).sum()), "left_own": int((stay & above & own).sum()),
               "left_foreign": int((stay & above & ~own).sum()), "collateral": int((removed[e] & other).sum())}
        if gi >= 0:
            truth = pts[in_gt[gi]]
            if truth.shape[0] >= 5:
                ins = edit.points[edit.offsets[e]:edit.offsets[e + 1]]
                rec["content_ratio"] = (int((stay & above).sum()) + ins.shape[0]) / truth.shape[0]
                content = np.concatenate([pts[stay][:, :3], ins[:, :3]], axis=0)
                rec["content_chamfer"] = chamfer(np.asarray(points_to_box_frame(content, edit.boxes[e]), np.float64),
                                                 np.asarray(points_to_box_frame(truth[:, :3], scene.boxes[gi]),
                                                            np.float64))
        out.append(rec)
    return out


def _mean(v) -> Optional[float]:
    v = [x for x in v if x is not None]
    return round(float(np.mean(v)), 4) if v else None


def _median(v) -> Optional[float]:
    v = [x for x in v if x is not None and np.isfinite(x)]
    return round(float(np.median(v)), 4) if v else None


def summarise(rows: List[dict]) -> dict:
    out = {"n": {c: sum(r["cat"] == c for r in rows) for c in ("well", "poor", "fp")}}
    for c in ("well", "poor", "fp"):
        sel = [r for r in rows if r["cat"] == c]
        out[f"accept_{c}"] = round(sum(r["accepted"] for r in sel) / len(sel), 4) if sel else None
    acc = [r for r in rows if r["accepted"] and "iou3d_after" in r]
    out["n_accepted_with_gt"] = len(acc)
    out["wrong_size_share"] = round(sum(r["wrong_size"] for r in acc) / len(acc), 4) if acc else None
    out["wrong_box_size_share"] = round(sum(r["wrong_box_size"] for r in acc) / len(acc), 4) if acc else None
    for k in ("iou3d", "ioubev", "dims"):
        out[f"{k}_before"] = _mean([r.get(f"{k}_before") for r in acc])
        out[f"{k}_after"] = _mean([r.get(f"{k}_after") for r in acc])
    out["ratio_median"] = _median([r.get("ratio") for r in acc])
    out["chamfer_median"] = _median([r.get("chamfer") for r in acc])
    edited = [r for r in rows if r["accepted"] and "left_foreign" in r]
    for k in ("left_foreign", "left_own", "left_ground", "collateral"):
        out[f"{k}_median"] = _median([r[k] for r in edited])
        out[f"{k}_mean"] = _mean([r[k] for r in edited])
    fp = [r["left_foreign"] for r in edited if r["cat"] == "fp"]
    out["left_foreign_mean_fp"] = _mean(fp)
    out["content_chamfer_median"] = _median([r.get("content_chamfer") for r in acc])
    out["content_ratio_median"] = _median([r.get("content_ratio") for r in acc])
    return out


def target_tuned_thresholds(frames: Sequence, memory: ObjectMemory, config: VerifyConfig = VerifyConfig(),
                            negative_weight: float = 0.5, min_positives: int = 5):
    """The same per-bin rule as ``ObjectMemory.calibrate``, fitted on target GT (well = positive,
    poor and false positives = negative): the reference the calibration is compared against."""
    open_cfg = dataclasses.replace(config, register=False, thresholds=((-1.0, 1.0, -1.0),) * config.n_bins)
    cov, fs, cos, sup, pos = [], [], [], [], []
    for scene, pl in frames:
        if pl.boxes.shape[0] == 0:
            continue
        res = memory.query_verified(scene.points, pl.boxes, origin=scene.origin, config=open_cfg)
        cat, _, _ = categories(scene, pl)
        cov.append(res.coverage), fs.append(res.free_space), sup.append(res.support), pos.append(cat == "well")
        cos.append(np.where(res.index >= 0, res.similarity, -1.0))
    cov, fs, cos = (np.concatenate(x).astype(np.float64) for x in (cov, fs, cos))
    bins, pos = config.bin_of(np.concatenate(sup)), np.concatenate(pos)
    fitted = {b: _fit_bin(cov[bins == b], fs[bins == b], cos[bins == b], pos[bins == b], negative_weight)
              for b in range(config.n_bins) if (pos & (bins == b)).sum() >= min_positives}
    if not fitted:
        return None
    return tuple(fitted[b] if b in fitted else fitted[min(fitted, key=lambda c: (abs(c - b), -c))]
                 for b in range(config.n_bins))


# ------------------------------------------------------------------------------- real frames
def shared_dir(here: Path) -> Optional[Path]:
    """``../shared`` beside the checkout (a worktree under /work/wt/<name> looks two levels up)."""
    for p in (here.parents[2].parent / "shared", here.parents[2].parent.parent / "shared"):
        if (p / "data").is_dir():
            return p
    return None


def real_scenes(shared: Path) -> List[Scene]:
    """kitti_000008 (6 cars) and the six openpcdet_kitti_mini frames (5 cars; the Truck, Cyclist,
    Pedestrians and Misc object are clutter the emulated teacher fires false positives on)."""
    out = []
    d = shared / "data" / "kitti_000008"
    if d.is_dir():
        pts = np.load(d / "points.npy").astype(np.float32)
        boxes = np.load(d / "boxes.npy").astype(np.float64)
        out.append(Scene(points=pts, boxes=boxes, labels=np.ones(len(boxes), np.int64),
                         num_points=points_in_boxes_mask(pts, boxes).sum(1), origin=np.zeros(3),
                         platform="kitti_real", frame_id="kitti_000008", sensor_height=1.73, roll=0.0, pitch=0.0))
    m = shared / "data" / "openpcdet_kitti_mini"
    if (m / "kitti_infos_train.pkl").is_file():
        seen = set()
        for name in ("kitti_infos_train.pkl", "kitti_infos_val.pkl"):
            for info in pickle.load(open(m / name, "rb")):
                idx = info["point_cloud"]["lidar_idx"]
                if idx in seen:
                    continue
                seen.add(idx)
                a = info["annos"]
                b = np.asarray(a["gt_boxes_lidar"], np.float64).reshape(-1, 7)
                names = np.asarray(a["name"])[:b.shape[0]]
                pts = np.fromfile(m / "training" / "velodyne" / f"{idx}.bin", np.float32).reshape(-1, 4)
                cars = b[names == "Car"]
                out.append(Scene(points=pts, boxes=cars, labels=np.ones(len(cars), np.int64),
                                 num_points=points_in_boxes_mask(pts, cars).sum(1) if len(cars) else np.zeros(0),
                                 origin=np.zeros(3), platform="kitti_real", frame_id=f"kitti_mini_{idx}",
                                 sensor_height=1.73, roll=0.0, pitch=0.0, clutter_boxes=b[names != "Car"]))
    return out


def real_frames(scenes: Sequence[Scene], seed: int) -> List:
    """Teacher pseudo labels on the real scenes; every clutter object yields a car-sized false
    positive (fp_prob = 1: the real frames have few of them)."""
    cfg = TeacherConfig(fp_prob=1.0)
    return [(s, emulate_teacher(s, seed=seed + i, config=cfg)) for i, s in enumerate(scenes)]


def real_instances(scenes: Sequence[Scene], skip: str) -> List[SourceInstance]:
    out = []
    for s in scenes:
        if s.frame_id == skip:
            continue
        masks = points_in_boxes_mask(s.points, s.boxes) if s.boxes.shape[0] else np.zeros((0, 0), bool)
        for k, b in enumerate(s.boxes):
            if masks[k].any():
                out.append(SourceInstance(s.points[masks[k]], b, 1, np.zeros(3), s.frame_id, k))
    return out
