"""Real cross-sensor repair: KITTI HDL-64E <-> aiMotive Pandar64 (issue 25; docs/real_cross_sensor.md).

Two real labelled sets of two sensors (``../shared/data/kitti_tiny30``: 30 frames, 64 cars;
``../shared/data/aimotive_pandar64``: 35 frames, 175 cars). Per direction ``source -> target``:

1. the Object Memory holds the source set's labelled cars (``instances_from_scenes``) and is
   calibrated on the source frames only (``ObjectMemory.calibrate``; no target label is read);
2. on every target frame the emulated teacher (``simfuse.synthetic.emulate_teacher``, defaults
   but ``fp_prob=1``: each non-car object of the frame — KITTI Van / Truck / Pedestrian / Cyclist /
   Tram / Misc, aiMotive VAN / TRUCK — is clutter it fires a car-like false positive on, as in
   D-11.7's real frames) turns the real GT cars into pseudo labels;
3. the paper's repair (``RepairConfig.paper()``) and the default (verified) repair
   (``RepairConfig()``) repair them; against the target's real GT each pseudo object is
   well-localised (IoU_3D >= 0.5), poorly localised or a false positive.

Reported per direction and repair: acceptance of each category; IoU_3D / IoU_BEV and dims error
(L1 of dx, dy, dz in metres) before -> after over all pseudo objects with GT (a row not replaced
keeps its box) and over the replaced ones; false positives among the replaced; inserted points /
the points the target sensor really recorded on that car (median of the replaced); the box-frame
Chamfer distance of inserted to recorded points (median, cars with >= 5 recorded points); the
share of inserted points outside their own replacement box (any distance, and > 1 cm) and the
largest distance outside. Per-frame records go to ``benchmarks/results/real_cross_sensor/``.

Held-out honesty: any setting (the in-box fix of D-25.2 included) is chosen on KITTI -> aiMotive
only; aiMotive -> KITTI is reported as it comes out.

    cd /work/wt/<branch> && SIMFUSE_SHARED=/work/shared PYTHONPATH=src:. nice -n 10 python benchmarks/real_cross_sensor.py
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from pathlib import Path
from typing import Dict, List, Sequence

import numpy as np
from scipy.spatial import cKDTree

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # `python benchmarks/real_cross_sensor.py` from the checkout
    sys.path.insert(0, str(ROOT))

from simfuse.boxes import iou_3d, iou_bev, points_in_boxes_mask, points_to_box_frame  # noqa: E402
from simfuse.io import instances_from_scenes, read_kitti_frame  # noqa: E402
from simfuse.gate import VerifiedGate, calibrate  # noqa: E402
from simfuse.memory import ObjectMemory, normalize_sizes, size_residual  # noqa: E402
from simfuse.repair import RepairConfig, repair_scan  # noqa: E402
from simfuse.simulation import Resample  # noqa: E402
from simfuse.synthetic import Scene, TeacherConfig, emulate_teacher  # noqa: E402

from benchmarks._aimotive import aimotive_frame_ids, read_aimotive_frame  # noqa: E402

SHARED = Path(os.environ.get("SIMFUSE_SHARED", ROOT.parent / "shared"))
RESULTS = ROOT / "benchmarks" / "results" / "real_cross_sensor"
DIRECTIONS = ("kitti:aimotive", "aimotive:kitti")
#: the direction settings may be chosen on; the other is held out (module docstring)
SELECTION = "kitti:aimotive"
CONFIGS = {"paper": RepairConfig.paper, "default": RepairConfig}
OUTSIDE_TOL = 0.01  # metres: the goal, no inserted point more than 1 cm outside its box
#: D-11.7's real-frame teacher: every clutter object yields a false-positive candidate
TEACHER = TeacherConfig(fp_prob=1.0)


#: frame id -> the names of its clutter boxes (the non-car objects), to say what a false positive sat on
CLUTTER_NAMES: Dict[str, List[str]] = {}


def _scene(frame_id: str, points: np.ndarray, boxes: np.ndarray, names: Sequence[str], car: str,
           origin: np.ndarray, platform: str, height: float) -> Scene:
    is_car = np.array([n == car for n in names], bool).reshape(-1)
    CLUTTER_NAMES[frame_id] = [n for n, c in zip(names, is_car) if not c]
    cars = boxes[is_car].reshape(-1, 7)
    return Scene(points=points, boxes=cars, labels=np.ones(len(cars), np.int64),
                 num_points=points_in_boxes_mask(points, cars).sum(1) if len(cars) else np.zeros(0, np.int64),
                 origin=np.asarray(origin, np.float64), platform=platform, frame_id=frame_id, sensor_height=height,
                 roll=0.0, pitch=0.0, clutter_boxes=boxes[~is_car].reshape(-1, 7))


def kitti_scenes(shared: Path) -> List[Scene]:
    """The 30 kitti_tiny30 frames: Car boxes as GT, every other labelled object as clutter."""
    root = shared / "data" / "kitti_tiny30"
    out = []
    for p in sorted((root / "label_2").glob("*.txt")):
        f = read_kitti_frame(root, p.stem)
        out.append(_scene(f"kitti_{f.frame_id}", f.points, f.boxes, f.names, "Car", np.zeros(3), "kitti_hdl64", 1.73))
    return out


def aimotive_scenes(shared: Path) -> List[Scene]:
    """The 35 aimotive_pandar64 frames: CAR boxes as GT, VAN / TRUCK as clutter, LiDAR origin."""
    root = shared / "data" / "aimotive_pandar64"
    out = []
    for i in aimotive_frame_ids(root):
        f = read_aimotive_frame(root, i)
        out.append(_scene(f"aimotive_{i}", f.points, f.boxes, f.names, "CAR", f.origin, "aimotive_pandar64",
                          float(f.origin[2])))
    return out


def outside_distance(points: np.ndarray, box: np.ndarray) -> np.ndarray:
    """(P,) float64 — metres from each point to the closed box (0 inside), in float64."""
    local = np.asarray(points_to_box_frame(np.asarray(points[:, :3], np.float64), box), np.float64)
    excess = np.maximum(np.abs(local) - np.asarray(box[3:6], np.float64) / 2.0, 0.0)
    return np.linalg.norm(excess, axis=1)


def chamfer(a: np.ndarray, b: np.ndarray) -> float:
    return float(0.5 * (cKDTree(b).query(a)[0].mean() + cKDTree(a).query(b)[0].mean()))


def evaluate_frame(scene: Scene, pseudo, memory: ObjectMemory, config: RepairConfig) -> List[dict]:
    """Per pseudo object of one frame: category, acceptance, box quality before / after, points."""
    r = repair_scan(scene.points, pseudo.boxes, pseudo.labels, pseudo.scores, memory, origin=scene.origin,
                    config=config)
    g = np.asarray(pseudo.gt_index, np.int64)
    edit_row = {int(row): e for e, row in enumerate(r.edit.rows)}
    rows = []
    for i in range(pseudo.boxes.shape[0]):
        rec = {"frame": scene.frame_id, "row": i, "replaced": bool(r.simulated[i])}
        if g[i] >= 0:
            gt = scene.boxes[g[i]]
            before, after = pseudo.boxes[i], r.boxes[i]
            rec["iou3d_before"] = float(np.asarray(iou_3d(before[None], gt[None]))[0, 0])
            rec["iou3d_after"] = float(np.asarray(iou_3d(after[None], gt[None]))[0, 0])
            rec["ioubev_before"] = float(np.asarray(iou_bev(before[None], gt[None]))[0, 0])
            rec["ioubev_after"] = float(np.asarray(iou_bev(after[None], gt[None]))[0, 0])
            rec["dims_before"] = float(np.abs(before[3:6] - gt[3:6]).sum())
            rec["dims_after"] = float(np.abs(after[3:6] - gt[3:6]).sum())
            rec["cat"] = "well" if rec["iou3d_before"] >= 0.5 else "poor"
        else:
            rec["cat"] = "fp"
            # the teacher puts a false positive's centre in its clutter box's footprint
            cl = scene.clutter_boxes.copy()
            cl[:, 2], cl[:, 5] = pseudo.boxes[i, 2], 1.0
            hit = np.nonzero(points_in_boxes_mask(pseudo.boxes[i:i + 1, :3], cl)[:, 0])[0] if len(cl) else []
            names = CLUTTER_NAMES.get(scene.frame_id, [])
            rec["on"] = names[int(hit[0])] if len(hit) and int(hit[0]) < len(names) else None
        if i in edit_row:
            e = edit_row[i]
            ins = r.edit.points[r.edit.offsets[e]:r.edit.offsets[e + 1]]
            d = outside_distance(ins, r.edit.boxes[e])
            # outside: fails simfuse's own closed in-box test (the one the detectors' ops mirror)
            out_mask = ~points_in_boxes_mask(ins, r.edit.boxes[e][None])[0] if ins.shape[0] else np.zeros(0, bool)
            rec.update(inserted=int(ins.shape[0]), outside=int(out_mask.sum()),
                       outside_1cm=int((d > OUTSIDE_TOL).sum()), outside_max=float(d.max()) if d.size else 0.0)
            if g[i] >= 0:
                gt = scene.boxes[g[i]]
                truth = scene.points[points_in_boxes_mask(scene.points, gt[None])[0]]
                rec["recorded"] = int(truth.shape[0])
                if truth.shape[0] >= 5:
                    rec["chamfer"] = chamfer(np.asarray(points_to_box_frame(ins[:, :3], r.boxes[i]), np.float64),
                                             np.asarray(points_to_box_frame(truth[:, :3], gt), np.float64))
        rows.append(rec)
    return rows


def _mean(v) -> float:
    return round(float(np.mean(v)), 4) if len(v) else float("nan")


def summarise(rows: List[dict]) -> dict:
    """The issue's figures over one direction and repair (module docstring)."""
    out: Dict[str, object] = {"n": {c: sum(r["cat"] == c for r in rows) for c in ("well", "poor", "fp")}}
    for c in ("well", "poor", "fp"):
        sel = [r for r in rows if r["cat"] == c]
        out[f"accept_{c}"] = round(sum(r["replaced"] for r in sel) / len(sel), 4) if sel else None
    gt_rows = [r for r in rows if r["cat"] != "fp"]
    rep = [r for r in gt_rows if r["replaced"]]
    replaced = [r for r in rows if r["replaced"]]
    out["n_replaced"] = len(replaced)
    on = sorted({str(r.get("on")) for r in replaced if r["cat"] == "fp"})
    out["replaced_fp_on"] = {k: sum(str(r.get("on")) == k for r in replaced if r["cat"] == "fp") for k in on}
    out["fp_share_of_replaced"] = round(sum(r["cat"] == "fp" for r in replaced) / len(replaced), 4) if replaced else None
    for k in ("iou3d", "ioubev", "dims"):
        out[f"all_{k}_before"], out[f"all_{k}_after"] = _mean([r[f"{k}_before"] for r in gt_rows]), _mean(
            [r[f"{k}_after"] for r in gt_rows])
        out[f"replaced_{k}_before"], out[f"replaced_{k}_after"] = _mean([r[f"{k}_before"] for r in rep]), _mean(
            [r[f"{k}_after"] for r in rep])
    ratios = [r["inserted"] / r["recorded"] for r in rep if r.get("recorded")]
    out["inserted_over_recorded_median"] = round(float(np.median(ratios)), 4) if ratios else None
    out["inserted_total"] = int(sum(r.get("inserted", 0) for r in replaced))
    out["recorded_total"] = int(sum(r.get("recorded", 0) for r in rep))
    ch = [r["chamfer"] for r in rep if "chamfer" in r]
    out["chamfer_median"] = round(float(np.median(ch)), 4) if ch else None
    n_in = max(1, out["inserted_total"])
    out["outside_share"] = round(sum(r.get("outside", 0) for r in replaced) / n_in, 5)
    out["outside_1cm_share"] = round(sum(r.get("outside_1cm", 0) for r in replaced) / n_in, 5)
    out["outside_max_m"] = round(max([r.get("outside_max", 0.0) for r in replaced] + [0.0]), 4)
    return out


def goals(s: dict) -> Dict[str, bool]:
    """The issue's goals for one direction's default repair."""
    return {"replaced_iou3d_+0.03": s["replaced_iou3d_after"] >= s["replaced_iou3d_before"] + 0.03,
            "all_iou3d_not_lower": s["all_iou3d_after"] >= s["all_iou3d_before"],
            "fp_<=5%_of_replaced": (s["fp_share_of_replaced"] or 0.0) <= 0.05,
            "replaced_dims_not_larger": s["replaced_dims_after"] <= s["replaced_dims_before"],
            "all_dims_not_larger": s["all_dims_after"] <= s["all_dims_before"],
            "no_point_>1cm_outside": s["outside_1cm_share"] == 0.0}


def size_normalised(scenes: List[Scene], size_res: np.ndarray) -> List[Scene]:
    """SN of the source scenes (``simfuse.memory.normalize_sizes``, D-25.12): every car box plus
    ``size_res``, its points with it; the support counts recomputed. Clutter boxes are left."""
    out = []
    for s in scenes:
        p, b = normalize_sizes(s.points, s.boxes, size_res)
        out.append(dataclasses.replace(s, points=p, boxes=b.astype(s.boxes.dtype),
                                       num_points=points_in_boxes_mask(p, b).sum(1) if len(b) else s.num_points))
    return out


def run_direction(source: List[Scene], target: List[Scene], seed: int, progress: bool,
                  teacher: TeacherConfig = TEACHER, configs=None, size_norm: bool = False) -> Dict[str, dict]:
    """Every config of ``configs`` (name -> RepairConfig factory) on the target frames with a memory
    of the source cars calibrated on the source frames; ``size_norm``: also with the memory built and
    calibrated on SN'd source frames (``<name>+sn``), the residual taken from the teacher's own pseudo
    boxes on the target frames (no target label is read; D-25.12)."""
    frames = [(s, emulate_teacher(s, seed=seed + i, config=teacher)) for i, s in enumerate(target)]
    memories = {"": source}
    out: Dict[str, dict] = {}
    if size_norm:
        res = size_residual(np.concatenate([s.boxes for s in source]), np.concatenate([pl.boxes for _, pl in frames]))
        memories["+sn"] = size_normalised(source, res)
        out["size_res"] = [round(float(v), 4) for v in res]
    for suffix, src in memories.items():
        memory = ObjectMemory.build(instances_from_scenes(src), progress=progress)
        memory = calibrate(memory, src, seed=seed, progress=progress)  # source labels only
        for name, make in (CONFIGS if configs is None else configs).items():
            cfg = make()
            it = frames
            if progress:
                from tqdm import tqdm

                it = tqdm(frames, desc=f"{name}{suffix} repair", unit="frame", leave=False)
            rows = [rec for scene, pl in it for rec in evaluate_frame(scene, pl, memory, cfg)]
            out[name + suffix] = {"summary": summarise(rows), "frames": rows}
        if not suffix:
            out["memory_entries"] = len(memory)
    return out


def pool(results: List[dict]) -> Dict[str, Dict[str, dict]]:
    """``{direction: {repair: summary + goals}}`` over the per-object rows of several runs (one per
    teacher seed) pooled; a repair counts only where every run has it."""
    out: Dict[str, Dict[str, dict]] = {}
    for d in DIRECTIONS:
        runs = [r["directions"][d] for r in results if d in r["directions"]]
        if not runs:
            continue
        names = [n for n, v in runs[0].items() if isinstance(v, dict) and "frames" in v and all(n in x for x in runs)]
        out[d] = {}
        for n in names:
            s = summarise([row for x in runs for row in x[n]["frames"]])
            out[d][n] = {"summary": s, "goals": goals(s), "runs": len(runs)}
    return out


def pooled_report(results: List[dict], files: Sequence[str]) -> str:
    """Markdown lines of :func:`pool` (the command's ``--pool`` output)."""
    lines = [f"pooled over {len(results)} run(s): {', '.join(files)} (seeds {[r.get('seed') for r in results]})"]
    for d, reps in pool(results).items():
        lines.append(f"{d}{' (selection)' if d == SELECTION else ' (held out)'}")
        for n, v in reps.items():
            s = v["summary"]
            missed = [k for k, ok in v["goals"].items() if not ok]
            lines.append(f"  {n:<11} n {s['n']} accept well/poor/fp {s['accept_well']}/{s['accept_poor']}/{s['accept_fp']} "
                         f"replaced {s['n_replaced']} (fp {s['fp_share_of_replaced']}, on {s['replaced_fp_on']}) "
                         f"IoU3D all {s['all_iou3d_before']}->{s['all_iou3d_after']} replaced {s['replaced_iou3d_before']}->"
                         f"{s['replaced_iou3d_after']} BEV replaced {s['replaced_ioubev_before']}->{s['replaced_ioubev_after']} "
                         f"dims replaced {s['replaced_dims_before']}->{s['replaced_dims_after']} all {s['all_dims_before']}->"
                         f"{s['all_dims_after']} ins/rec {s['inserted_over_recorded_median']} chamfer {s['chamfer_median']} "
                         f">1cm outside {s['outside_1cm_share']} | goals missed: {missed or 'none'}")
    return "\n".join(lines)


def plot(result: dict, path: Path) -> Path:
    """IoU_3D before -> after of every replaced pseudo object with a GT car, per direction and
    repair (the diagonal: unchanged), false positives counted in the title."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    dirs = list(result["directions"])
    fig = Figure(figsize=(4.2 * len(CONFIGS), 4.0 * len(dirs)))
    FigureCanvasAgg(fig)
    for i, d in enumerate(dirs):
        for j, name in enumerate(CONFIGS):
            ax = fig.add_subplot(len(dirs), len(CONFIGS), i * len(CONFIGS) + j + 1)
            rows = [r for r in result["directions"][d][name]["frames"] if r["replaced"]]
            for cat, colour in (("well", "tab:green"), ("poor", "tab:orange")):
                sel = [r for r in rows if r["cat"] == cat]
                ax.scatter([r["iou3d_before"] for r in sel], [r["iou3d_after"] for r in sel], s=12, c=colour,
                           label=f"{cat} ({len(sel)})")
            ax.plot([0, 1], [0, 1], "k--", lw=0.8)
            ax.set(xlim=(0, 1), ylim=(0, 1), xlabel="IoU_3D before", ylabel="IoU_3D after")
            held = " (held out)" if result["directions"][d].get("held_out") else ""
            n_fp = sum(r["cat"] == "fp" for r in rows)
            ax.set_title(f"{d.replace(':', ' -> ')}{held}: {name}\n{len(rows)} replaced, {n_fp} false positives",
                         fontsize=9)
            ax.legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    return path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--directions", nargs="+", default=list(DIRECTIONS), choices=DIRECTIONS)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=RESULTS, help="folder of the JSON results (default: %(default)s)")
    ap.add_argument("--tag", default="", help="suffix of the result file name (e.g. a variant being compared)")
    ap.add_argument("--fp-prob", type=float, default=TEACHER.fp_prob,
                    help="the teacher's false-positive probability per clutter object (default %(default)s, D-25.1; "
                         "the synthetic teacher's own default is 0.08)")
    ap.add_argument("--max-overflow", type=float, default=None, metavar="SHARE",
                    help="also run the default repair with VerifiedGate(max_overflow=SHARE) as 'overflow' (D-25.10)")
    ap.add_argument("--overflow-gap", type=float, default=0.0, metavar="M",
                    help="with --max-overflow: VerifiedGate(overflow_gap=M) (default %(default)s; D-25.11)")
    ap.add_argument("--cap", type=float, default=None, metavar="RATIO",
                    help="also run the default repair with Resample(cap=RATIO) as 'cap' (and with --max-overflow "
                         "as 'overflow_cap'): at most RATIO x the recorded points per object (D-22.29)")
    ap.add_argument("--no-register", action="store_true",
                    help="also run the default repair with VerifiedGate(register=False) as 'noreg' (and with "
                         "--max-overflow as 'overflow_noreg'): the pseudo box's centre kept (D-22.32)")
    ap.add_argument("--size-norm", action="store_true",
                    help="also run every repair with an SN'd memory ('<name>+sn'): source cars normalised to the mean "
                         "size of the teacher's pseudo boxes on the target frames (D-25.12)")
    ap.add_argument("--pool", type=Path, nargs="+", default=None, metavar="JSON",
                    help="print the summaries and goals of finished runs (e.g. seeds 0 1 2) with their per-object "
                         "rows pooled, per direction and repair, instead of running")
    ap.add_argument("--no-progress", action="store_true")
    ap.add_argument("--plot", type=Path, default=None,
                    help="also draw IoU_3D before -> after of the replaced objects to this PNG")
    ap.add_argument("--plot-only", type=Path, default=None, metavar="JSON",
                    help="draw --plot from an existing result JSON instead of running")
    a = ap.parse_args(argv)
    if not 0.0 <= a.fp_prob <= 1.0:
        ap.error(f"--fp-prob: expected a probability in [0, 1], got {a.fp_prob}")
    teacher = TeacherConfig(fp_prob=a.fp_prob)
    configs = dict(CONFIGS)
    if a.max_overflow is not None:
        if not 0.0 <= a.max_overflow <= 1.0:
            ap.error(f"--max-overflow: expected a share in [0, 1], got {a.max_overflow}")
        try:  # a bad value fails here, as one line, not mid-run
            VerifiedGate(max_overflow=a.max_overflow, overflow_gap=a.overflow_gap)
        except ValueError as e:
            ap.error(f"--overflow-gap: {e}")
        configs["overflow"] = lambda: RepairConfig(gate=VerifiedGate(max_overflow=a.max_overflow,
                                                                      overflow_gap=a.overflow_gap))
    if a.cap is not None:
        try:
            Resample(cap=a.cap)
        except (TypeError, ValueError) as e:
            ap.error(f"--cap: {e}")
        configs["cap"] = lambda: RepairConfig(resample=Resample(cap=a.cap))
        if a.max_overflow is not None:
            configs["overflow_cap"] = lambda: RepairConfig(gate=VerifiedGate(max_overflow=a.max_overflow,
                                                                              overflow_gap=a.overflow_gap),
                                                           resample=Resample(cap=a.cap))
    if a.no_register:
        configs["noreg"] = lambda: RepairConfig(gate=VerifiedGate(register=False))
        if a.max_overflow is not None:
            configs["overflow_noreg"] = lambda: RepairConfig(gate=VerifiedGate(max_overflow=a.max_overflow,
                                                                                overflow_gap=a.overflow_gap,
                                                                                register=False))
    if a.pool is not None:
        runs = []
        for f in a.pool:
            try:
                r = json.loads(f.read_text())
            except (OSError, ValueError) as e:
                ap.error(f"--pool {f}: {e}")
            if not isinstance(r, dict) or "directions" not in r:
                ap.error(f"--pool {f}: expected a real_cross_sensor result (with 'directions'), got "
                         f"{sorted(r)[:6] if isinstance(r, dict) else type(r).__name__}")
            runs.append(r)
        print(pooled_report(runs, [str(f) for f in a.pool]))
        return 0
    if a.plot_only is not None:
        if a.plot is None:
            ap.error("--plot-only: needs --plot PNG")
        print(f"wrote {plot(json.loads(a.plot_only.read_text()), a.plot)}")
        return 0
    if not (SHARED / "data" / "kitti_tiny30").is_dir() or not (SHARED / "data" / "aimotive_pandar64").is_dir():
        print(f"real_cross_sensor: the real sets are not under {SHARED / 'data'} (set SIMFUSE_SHARED)", file=sys.stderr)
        return 2
    t0 = time.perf_counter()
    sets = {"kitti": kitti_scenes(SHARED), "aimotive": aimotive_scenes(SHARED)}
    result = {"seed": a.seed, "selection_direction": SELECTION, "teacher": {"fp_prob": teacher.fp_prob},
              "directions": {}}
    for d in a.directions:
        src, tgt = d.split(":")
        res = run_direction(sets[src], sets[tgt], a.seed, not a.no_progress, teacher, configs, size_norm=a.size_norm)
        res["held_out"] = d != SELECTION
        names = [n + sfx for sfx in (("", "+sn") if a.size_norm else ("",)) for n in configs]
        for n in names:
            if n != "paper" and not n.startswith("paper+"):
                res["goals_" + n] = goals(res[n]["summary"])
        if "overflow" in res:
            res["max_overflow"], res["overflow_gap"] = a.max_overflow, a.overflow_gap
        if a.cap is not None:
            res["resample_cap"] = a.cap  # not "cap": that key holds the config of that name
        result["directions"][d] = res
        print(f"{d} ({'held out' if d != SELECTION else 'selection'}; {res['memory_entries']} memory entries, "
              f"{time.perf_counter() - t0:.0f} s)" + (f"; SN size residual {res['size_res']} m" if a.size_norm else ""))
        for name in names:
            s = res[name]["summary"]
            print(f"  {name:<11} accept well/poor/fp {s['accept_well']}/{s['accept_poor']}/{s['accept_fp']}  "
                  f"replaced {s['n_replaced']} (fp {s['fp_share_of_replaced']})  "
                  f"IoU3D all {s['all_iou3d_before']}->{s['all_iou3d_after']} replaced "
                  f"{s['replaced_iou3d_before']}->{s['replaced_iou3d_after']}  BEV replaced "
                  f"{s['replaced_ioubev_before']}->{s['replaced_ioubev_after']}  dims replaced "
                  f"{s['replaced_dims_before']}->{s['replaced_dims_after']}  ins/rec {s['inserted_over_recorded_median']} "
                  f"chamfer {s['chamfer_median']}  outside {s['outside_share']} (>1cm {s['outside_1cm_share']}, "
                  f"max {s['outside_max_m']} m)  replaced fp on {s['replaced_fp_on']}")
        for n in names:
            if "goals_" + n in res:
                print(f"  goals ({n}):", res["goals_" + n])
    a.out.mkdir(parents=True, exist_ok=True)
    path = a.out / f"real_cross_sensor_seed{a.seed}{('_' + a.tag) if a.tag else ''}.json"
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(result, indent=1, sort_keys=True) + "\n")
    tmp.replace(path)
    print(f"wrote {path}")
    if a.plot is not None:
        print(f"wrote {plot(result, a.plot)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
