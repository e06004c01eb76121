"""``simfuse demo``: the whole method on the synthetic world, measured against ground truth.

:func:`run_demo` builds an Object Memory from ``source`` scenes (default ``vehicle``), emulates
an early cross-platform teacher on ``target`` scenes (default ``drone``,
:func:`simfuse.synthetic.emulate_teacher`), repairs its pseudo labels with the library's defaults
(``RepairConfig()``: the verified gate and target-faithful replacement, docs/decisions.md D-11.18;
``MemoryConfig()``; ``CMLRConfig()`` for the weights; :func:`simfuse.repair_frames`) and reports
what changed. The memory is calibrated (:func:`simfuse.gate.calibrate`) on a seeded subset
of at most 12 of the *source* scenes, never a target scene; ``gate="paper"`` runs the paper's repair
(``RepairConfig.paper(simulation=simulation_preset(source, target))``, no calibration) instead:

- ``repair``: :class:`simfuse.metrics.RepairReport` — match rate, BEV/3D IoU and yaw error
  before/after, in-box points per object, box-point consistency (all / simulated / kept rows);
- ``reliability``: the paper's Fig. 5 table before and after repair
  (:func:`simfuse.metrics.reliability_table`: fraction with 3D IoU >= 0.5 by teacher-confidence
  bin x in-box point bin; each box against its best-overlapping GT);
- ``cmlr``: the CMLR weight distribution (:func:`simfuse.cmlr_weights`) of the teacher's labels
  and of the repaired ones (simulated rows weigh 1), histogram counts and summaries;
- ``pseudo_labels``: teacher statistics (boxes, false positives, recall at IoU 0.5);
- ``timing_s`` and ``files``.

Output folder ``out``: ``report.json``, ``objects_before_after.png`` (BEV and side views of a few
repaired objects: raw points, simulated points, pseudo / replacement / GT boxes),
``reliability_before.png`` / ``reliability_after.png`` (Fig. 5 heat maps) and ``cmlr_weights.png``.
Every file is written atomically.

Seeds: target scene ``i`` is ``generate_scene(target, 100000 * seed + i)`` and source scene ``j``
is ``generate_scene(source, 100000 * seed + 50000 + j)``, so the memory never holds the target's
own cars (every platform sees the same world for the same scene seed); the teacher of target
scene ``i`` is seeded with ``[seed, i]``.

Example: ``simfuse demo --out out/demo`` on the command line, or ::

    from simfuse.cli.demo import run_demo, format_summary
    print(format_summary(run_demo(out="out/demo")))

(:func:`run_demo` has a runnable example at a tiny size.)
"""

from __future__ import annotations

import json
import time
from typing import Any, Dict, List

import numpy as np

from ..metrics._repair_eval import RepairEvaluation, format_reliability, format_summary, json_ready
from .._validation import check_int
from .._atomic import as_path, atomic_write_text

__all__ = ["DEFAULT_FRAMES", "DEFAULT_SOURCE_FRAMES", "RepairEvaluation", "run_demo", "format_summary",
           "format_reliability"]

DEFAULT_FRAMES = 30
"""Target scenes of the default demo (about 860 cars, 740 pseudo boxes for drone)."""
DEFAULT_SOURCE_FRAMES = 100
"""Source scenes of the default demo (about 2,400 vehicle cars in the memory; encoding them is the
longest step)."""

_SEED_STRIDE = 100_000
_SOURCE_OFFSET = 50_000
_CALIBRATION_FRAMES = 12  # the calibration size studies/repair_quality/repair_quality.py measured with (D-11.12)
_N_EXAMPLES = 4


# ------------------------------------------------------------------------------------ the demo
def _check_platform(name: Any, what: str) -> str:
    from ..synthetic import PRESETS

    if not isinstance(name, str) or name not in PRESETS:
        raise ValueError(f"{what}: expected one of {sorted(PRESETS)}, got {name!r}")
    return name


def _near(points: np.ndarray, box: np.ndarray, span: float) -> np.ndarray:
    d = points[:, :3].astype(np.float64) - box[:3]
    return (np.abs(d[:, 0]) < span) & (np.abs(d[:, 1]) < span) & (np.abs(d[:, 2]) < box[5] / 2 + 1.5)


def _pick_examples(gains: np.ndarray, k: int) -> List[int]:
    """Positions of up to k examples: the largest gains, the median one and the worst one."""
    if gains.size == 0:
        return []
    order = np.argsort(-gains, kind="stable")
    picks = list(order[: max(1, k - 2)])
    for j in (order[order.size // 2], order[-1]):
        if len(picks) < k and j not in picks:
            picks.append(j)
    return [int(j) for j in picks]


def run_demo(source: str = "vehicle", target: str = "drone", *, frames: int = DEFAULT_FRAMES,
             source_frames: int = DEFAULT_SOURCE_FRAMES, seed: int = 0, out: Any = "out/demo",
             gate: str = "verified", progress: bool = True) -> Dict[str, Any]:
    """Run the synthetic-world demo (module docstring) and write its files into ``out``.

    source, target: platform presets (:data:`simfuse.synthetic.PRESETS`)
    frames: target scenes (>= 1); source_frames: source scenes in the memory (>= 1)
    seed: non-negative int; out: output directory (created); progress: tqdm bars on stderr
    gate: ``"verified"`` (default, ``RepairConfig()`` on a calibrated memory) or ``"paper"``
    Returns the report dict that ``report.json`` holds (JSON-able; ``None`` where undefined).

    >>> import tempfile
    >>> rep = run_demo("vehicle", "quadruped", frames=1, source_frames=1, out=tempfile.mkdtemp(), progress=False)
    >>> rep["config"]["target"], rep["repair"]["n_pseudo"] == rep["pseudo_labels"]["n"]
    ('quadruped', True)
    >>> 0.0 <= rep["repair"]["match_rate"] <= 1.0
    True
    """
    from tqdm.auto import tqdm

    from .. import __version__
    from ._plots import plot_cmlr_weights, plot_object_repairs
    from ..boxes import iou_3d
    from ..cmlr import CMLRConfig
    from ..io import instances_from_scenes
    from ..memory import MemoryConfig, ObjectMemory
    from ..metrics import plot_reliability
    from ..repair.frames import Frame, repair_frames
    from ..repair import RepairConfig, apply_edit
    from ..simulation import simulation_preset
    from ..synthetic import emulate_teacher, generate_scenes

    try:
        import matplotlib  # noqa: F401  (checked first: the pictures come last)
    except ImportError:
        raise ImportError("simfuse demo draws its pictures with matplotlib: pip install 'simfuse[viz]'") from None
    source = _check_platform(source, "source")
    target = _check_platform(target, "target")
    frames = check_int(frames, "frames", minimum=1)
    source_frames = check_int(source_frames, "source_frames", minimum=1)
    seed = check_int(seed, "seed", minimum=0)
    if gate not in ("verified", "paper"):
        raise ValueError(f"gate: expected 'verified' or 'paper', got {gate!r}")
    if max(frames, source_frames) > _SOURCE_OFFSET:
        raise ValueError(f"frames, source_frames: expected at most {_SOURCE_OFFSET}, got {frames}, {source_frames}")
    out = as_path(out, "out")
    out.mkdir(parents=True, exist_ok=True)
    timing: Dict[str, float] = {}
    t_all = t = time.perf_counter()

    def lap(name: str) -> None:
        nonlocal t
        now = time.perf_counter()
        timing[name] = now - t
        t = now

    base = _SEED_STRIDE * seed
    src_scenes = generate_scenes(source, [base + _SOURCE_OFFSET + j for j in range(source_frames)], progress=progress)
    tgt_scenes = generate_scenes(target, [base + i for i in range(frames)], progress=progress)
    lap("scenes")

    memory_config = MemoryConfig()
    instances = list(instances_from_scenes(src_scenes))
    memory = ObjectMemory.build(instances, config=memory_config, progress=progress)
    del instances
    lap("memory")
    calibration = None
    if gate == "verified" and len(memory):
        # source scenes only (the memory's own; a frame's entries never answer its queries)
        rng = np.random.default_rng([seed, 1])
        n_cal = min(_CALIBRATION_FRAMES, len(src_scenes))
        cal_frames = [src_scenes[j] for j in np.sort(rng.choice(len(src_scenes), size=n_cal, replace=False))]
        min_pos = max(3, min(20, round(20 * n_cal / _CALIBRATION_FRAMES)))
        from ..gate import calibrate

        memory = calibrate(memory, cal_frames, seed=seed, min_positives=min_pos, progress=progress)
        calibration = {"frames": n_cal, "min_positives": min_pos,
                       "counts": [list(map(int, c)) for c in memory.calibration.counts]}
        lap("calibration")
    del src_scenes

    if gate == "verified":
        repair_config = RepairConfig()
    else:
        repair_config = RepairConfig.paper(simulation=simulation_preset(source, target))
    sim_config = repair_config.simulation
    teacher = []
    for i, sc in enumerate(tqdm(tgt_scenes, desc="teacher pseudo labels", unit="frame", disable=not progress)):
        teacher.append(emulate_teacher(sc, np.random.default_rng([seed, i])))
    lap("teacher")

    fr = (Frame(sc.frame_id, sc.points, pl.boxes, pl.labels, pl.scores, sc.origin)
          for sc, pl in zip(tgt_scenes, teacher))
    res = repair_frames(fr, memory, config=repair_config, refresh_id="demo", progress=progress, total=frames)
    lap("repair")

    cmlr_config = CMLRConfig()
    ev = RepairEvaluation(cmlr_config=cmlr_config)
    candidates = []  # (gain, frame position, row)
    n_fp = n_fp_sim = 0
    repaired_points = {}
    for i, (sc, pl) in enumerate(tqdm(list(zip(tgt_scenes, teacher)), desc="metrics", unit="frame",
                                      disable=not progress)):
        lab = res.labels[sc.frame_id]
        after = apply_edit(sc.points, res.store[sc.frame_id])
        ev.add(sc.boxes, pl.boxes, pl.scores, lab.boxes, lab.scores, lab.simulated, sc.points, after,
               origin=sc.origin)
        fp = pl.gt_index < 0
        n_fp += int(fp.sum())
        n_fp_sim += int((fp & lab.simulated).sum())
        rows = np.nonzero(lab.simulated & ~fp)[0]
        if rows.size:
            gt = sc.boxes[pl.gt_index[rows]]
            k = np.arange(rows.size)
            before = np.asarray(iou_3d(pl.boxes[rows], gt))[k, k]
            aft = np.asarray(iou_3d(lab.boxes[rows], gt))[k, k]
            candidates += [(float(a - b), i, int(r), float(b), float(a)) for a, b, r in zip(aft, before, rows)]
        repaired_points[i] = after if rows.size else None
    lap("metrics")

    metrics = ev.result()
    files = {"report": out / "report.json", "objects": out / "objects_before_after.png",
             "reliability_before": out / "reliability_before.png",
             "reliability_after": out / "reliability_after.png", "cmlr_weights": out / "cmlr_weights.png"}
    with tqdm(total=4, desc="pictures", unit="png", disable=not progress) as bar:
        tables = ev.tables()
        plot_reliability(tables["before"], files["reliability_before"],
                         title=f"{target} teacher pseudo labels, before repair")
        bar.update(1)
        plot_reliability(tables["after"], files["reliability_after"], title=f"{target} pseudo labels, after repair")
        bar.update(1)
        w = ev.weights()
        s_curve = np.linspace(0.0, 1.0, 201)
        plot_cmlr_weights(np.concatenate([p.scores for p in teacher]) if teacher else np.zeros(0), w["before"],
                          w["after"], s_curve, np.asarray(cmlr_config.weights(s_curve)), files["cmlr_weights"],
                          title=f"CMLR weights (gamma={cmlr_config.gamma:g}, omega_min={cmlr_config.omega_min:g}, "
                                f"beta={cmlr_config.beta:g}), {target} pseudo labels")
        bar.update(1)
        gains = np.array([c[0] for c in candidates])
        objects = []
        for j in _pick_examples(gains, _N_EXAMPLES):
            gain, i, r, b_iou, a_iou = candidates[j]
            sc, pl = tgt_scenes[i], teacher[i]
            edit = res.store[sc.frame_id]
            e = int(np.nonzero(edit.rows == r)[0][0])
            after = repaired_points[i]
            n_kept = after.shape[0] - edit.points.shape[0]
            span = 0.6 * max(pl.boxes[r, 3], pl.boxes[r, 4], 4.0) + 1.0
            kept = after[:n_kept]
            ins = edit.points[edit.offsets[e]:edit.offsets[e + 1]]
            objects.append({
                "raw": sc.points[_near(sc.points, pl.boxes[r], span)], "kept": kept[_near(kept, pl.boxes[r], span)],
                "inserted": ins, "pseudo": pl.boxes[r], "replacement": res.labels[sc.frame_id].boxes[r],
                "gt": sc.boxes[pl.gt_index[r]], "origin": sc.origin,
                "caption": f"{sc.frame_id} row {r}, {np.hypot(*pl.boxes[r, :2]):.0f} m\n"
                           f"score {pl.scores[r]:.2f}, IoU3D {b_iou:.2f} -> {a_iou:.2f}"})
        plot_object_repairs(objects, files["objects"],
                            title=f"{source} -> {target}: repaired objects (red pseudo, blue replacement, green GT)")
        bar.update(1)
    lap("pictures")

    timing["total"] = time.perf_counter() - t_all
    n_pseudo = int(sum(p.boxes.shape[0] for p in teacher))
    report = {
        "simfuse_version": __version__,
        "config": {"source": source, "target": target, "frames": frames, "source_frames": source_frames,
                   "seed": seed, "gate": repair_config.gate.name, "repair_config": repair_config.fingerprint(),
                   "calibration": calibration,
                   "simulation": {"tau_az": sim_config.tau_az, "tau_el": sim_config.tau_el,
                                  "n_min": sim_config.n_min, "phi_max": sim_config.phi_max,
                                  "heading": sim_config.heading, "cone": sim_config.cone,
                                  "box_dims": sim_config.box_dims},
                   "resample": repair_config.resample is not None,
                   "memory": {"k": memory_config.k, "delta_1": memory_config.delta_1,
                              "delta_n": memory_config.delta_n, "index": memory_config.index}},
        "memory": {"entries": len(memory), "skipped": int(memory.n_skipped)},
        "pseudo_labels": {"n": n_pseudo, "false_positives": n_fp, "false_positives_simulated": n_fp_sim,
                          "n_gt": int(sum(s.boxes.shape[0] for s in tgt_scenes))},
        **metrics,
        "timing_s": {k: round(v, 3) for k, v in timing.items()},
        "files": {k: str(p) for k, p in files.items()},
    }
    report = json_ready(report)
    atomic_write_text(files["report"], json.dumps(report, indent=2) + "\n")
    return report
