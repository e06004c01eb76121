"""The arms of the self-training benchmark and their pseudo-label refresh (issues 7 and 14).

- :class:`Arm` — what one self-training arm does at a refresh: today's plain loop (one score
  threshold, no memory) or ST3D's (ignore band, consistency memory ensemble, ST3D's schedule,
  :mod:`experiments.selftrain.st3d`), with or without Target Simulation (``simfuse.repair_scan``)
  and CMLR (``simfuse.cmlr_weights``).
- :data:`ARMS` — the arms of the ablation, by key.
- :class:`Refresher` — one arm's refresh: teacher = the current model; keeps the per-frame
  memory between refreshes and records pseudo-label precision / recall per refresh.

With TS, the memory holds the teacher's (ensembled) boxes and the repair runs on its positive
boxes at every refresh, on the raw scan; ignored boxes are never repaired (docs/decisions.md
D-14.2). With CMLR every positive pseudo box is weighted by its score (ignored boxes carry a
weight too, but no regression loss reaches them); simulated replacements get weight 1
(method.md §4).
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass
from typing import Any, Callable, Dict, List, Optional, Tuple

import numpy as np

import simfuse
from simfuse.metrics import match_to_gt, reliability_table

from .config import RunConfig
from .data import Sample
from .model import BEVDetector
from .st3d import PseudoLabelSet, band_split, ensemble_or_replace, refresh_schedule
from .train import predict

__all__ = ["Arm", "ARMS", "EXTRA_ARMS", "ALL_ARMS", "Refresher", "refresh_epochs_of", "CATEGORIES", "SUPPORT_BINS", "support_bin"]


@dataclass(frozen=True)
class Arm:
    """One self-training arm (ablation row)."""

    key: str
    label: str
    st3d: bool
    """ST3D's ignore band, memory ensemble and refresh schedule (else: today's loop — score >=
    ``RunConfig.pseudo_threshold`` are labels, everything else background, refresh at
    ``RunConfig.refresh_epochs``, no memory)."""
    ts: bool = False
    cmlr: bool = False
    init: str = "source"
    """The source model the arm starts from (``experiments.selftrain.source.SOURCE_KINDS``):
    ``"source"`` (plain source-only), ``"sn"`` (ST3D w/ SN) or ``"ros"`` (ST3D's own ROS
    pre-training; issue 22)."""
    memory: str = "plain"
    """The TS arms' Object Memory: ``"plain"`` (the source-train cars as they are), ``"sn"`` (SN'd
    with the transfer's known residual, the SN model's own; D-22.22) or ``"teacher"`` (SN'd with the
    residual from this arm's first-refresh positives: mean pseudo size minus mean source size, no
    target label; D-22.24)."""
    cap_density: bool = False
    """TS arms: an inserted object keeps at most as many points as the target sensor recorded inside
    its pseudo box (a seeded random subset; at least one), so a repaired sparse car stays as sparse
    as the real ones (the D-22.26 hypothesis test)."""
    resample_cap: Optional[float] = None
    """TS arms: the library's ``simfuse.simulation.Resample(cap=...)`` on the arm's repair (an even
    subset of at most ``cap`` x the recorded points per object, D-22.29); needs a resampling repair."""
    score_gate: bool = False
    """TS arms: a positive is offered to the repair only when its teacher score reaches the minimum
    calibrated for its point support on the arm's starting model's detections on its *labelled source*
    training and held-out scans (:mod:`experiments.selftrain.scoregate`, issue 22 item 4; D-22.28)."""
    register: bool = True
    """TS arms with the verified repair: the gate's BEV registration (``VerifiedGate.register``);
    False keeps the pseudo box's centre (the D-22.32 test: the registration moved the teacher's
    well-localised boxes off their cars, ``experiments.selftrain.diag_repair``)."""
    clear_replacement: bool = False
    """TS arms: also clear the raw non-ground points inside each replacement box
    (``RepairConfig(clear_replacement=ClearReplacement())``, D-11.8; the D-22.33 test)."""
    calibrated: bool = False
    """ST3D's band mapped onto our score through the source-only model's score -> IoU curve on
    held-out *labelled source* scans, per seed (``st3d.calibrate_band``, docs/decisions.md D-22.20);
    else ST3D's fixed ``RunConfig.st3d`` band. Needs ``st3d``."""

    def __post_init__(self) -> None:
        if self.calibrated and not self.st3d:
            raise ValueError(f"calibrated: the calibrated band is ST3D's (st3d=True), got st3d=False for arm {self.key!r}")
        if self.memory not in ("plain", "sn", "teacher"):
            raise ValueError(f"memory: expected 'plain', 'sn' or 'teacher', got {self.memory!r} for arm {self.key!r}")
        if self.resample_cap is not None and (not self.ts or self.cap_density):
            raise ValueError(f"resample_cap: a TS arm without cap_density, got ts={self.ts}, "
                             f"cap_density={self.cap_density} for arm {self.key!r}")
        if self.clear_replacement and not self.ts:
            raise ValueError(f"clear_replacement: only a TS arm repairs, got ts=False for arm {self.key!r}")
        if not self.register and not self.ts:
            raise ValueError(f"register: only a TS arm repairs, got ts=False for arm {self.key!r}")
        if self.score_gate and not self.ts:
            raise ValueError(f"score_gate: only a TS arm repairs, got ts=False for arm {self.key!r}")
        if self.cap_density and not self.ts:
            raise ValueError(f"cap_density: only a TS arm inserts points, got ts=False for arm {self.key!r}")
        if self.memory != "plain" and not self.ts:
            raise ValueError(f"memory: only a TS arm has a memory, got memory={self.memory!r} with ts=False "
                             f"for arm {self.key!r}")


ARMS: Dict[str, Arm] = {a.key: a for a in (
    Arm("plain", "ST (plain, issue-7 loop)", st3d=False),
    Arm("st3d", "ST3D", st3d=True),
    Arm("st3d_ts", "ST3D + TS", st3d=True, ts=True),
    Arm("st3d_cmlr", "ST3D + CMLR", st3d=True, cmlr=True),
    Arm("st3d_ts_cmlr", "ST3D + TS + CMLR", st3d=True, ts=True, cmlr=True),
)}
"""The self-training arms, in table order."""

EXTRA_ARMS: Dict[str, Arm] = {a.key: a for a in (
    Arm("st3d_sn", "ST3D (w/ SN)", st3d=True, init="sn"),
    Arm("st3d_ros", "ST3D (ROS pre-training)", st3d=True, init="ros"),
    Arm("st3d_cal", "ST3D (band calibrated on source)", st3d=True, calibrated=True),
    # the proof on a size-shifted transfer (issue 22 item 2): TS on top of ST3D as its paper runs it
    # (ROS pre-training), and on top of ST3D (w/ SN) with a memory of the SN'd source cars (D-22.22)
    Arm("st3d_ros_ts", "ST3D (ROS pre-training) + TS", st3d=True, ts=True, init="ros"),
    Arm("st3d_ros_ts_cmlr", "ST3D (ROS pre-training) + TS + CMLR", st3d=True, ts=True, cmlr=True, init="ros"),
    Arm("st3d_sn_ts_cmlr", "ST3D (w/ SN) + TS + CMLR (SN memory)", st3d=True, ts=True, cmlr=True, init="sn",
        memory="sn"),
    Arm("st3d_ts_cmlr_tm", "ST3D + TS + CMLR (memory SN'd to the teacher's sizes)", st3d=True, ts=True, cmlr=True,
        memory="teacher"),
    Arm("st3d_ros_ts_tm", "ST3D (ROS pre-training) + TS (memory SN'd to the teacher's sizes)", st3d=True, ts=True,
        init="ros", memory="teacher"),
    Arm("st3d_ros_ts_cmlr_tm", "ST3D (ROS pre-training) + TS + CMLR (memory SN'd to the teacher's sizes)",
        st3d=True, ts=True, cmlr=True, init="ros", memory="teacher"),
    Arm("st3d_ros_ts_cmlr_tm_cap", "ST3D (ROS pre-training) + TS + CMLR (teacher-sized memory, density capped)",
        st3d=True, ts=True, cmlr=True, init="ros", memory="teacher", cap_density=True),
    Arm("st3d_ros_ts_cmlr_tm_capl", "ST3D (ROS pre-training) + TS + CMLR (teacher-sized memory, Resample(cap=1))",
        st3d=True, ts=True, cmlr=True, init="ros", memory="teacher", resample_cap=1.0),
    # D-22.32: the same arms without the verified gate's BEV registration
    Arm("st3d_ts_cmlr_nr", "ST3D + TS + CMLR (no registration)", st3d=True, ts=True, cmlr=True, register=False),
    Arm("st3d_ros_ts_cmlr_tm_nr", "ST3D (ROS pre-training) + TS + CMLR (teacher-sized memory, no registration)",
        st3d=True, ts=True, cmlr=True, init="ros", memory="teacher", register=False),
    # D-22.33: the same arms clearing the raw non-ground points inside the replacement box (D-11.8)
    Arm("st3d_ts_cmlr_cr", "ST3D + TS + CMLR (replacement box cleared)", st3d=True, ts=True, cmlr=True,
        clear_replacement=True),
    Arm("st3d_ros_ts_cmlr_tm_cr", "ST3D (ROS pre-training) + TS + CMLR (teacher-sized memory, replacement box cleared)",
        st3d=True, ts=True, cmlr=True, init="ros", memory="teacher", clear_replacement=True),
    Arm("st3d_ros_ts_cmlr_tm_sg", "ST3D (ROS pre-training) + TS + CMLR (teacher-sized memory, score term in the gate)",
        st3d=True, ts=True, cmlr=True, init="ros", memory="teacher", score_gate=True),
)}
"""Arms that start from another source model (issue 22): only run when asked for (``--arms``);
they need the transfer's size statistics (SN) or cost a second source training (ROS); ``st3d_cal``
needs held-out source scans (``RunConfig.n_source_test``) to calibrate its band on (D-22.20)."""
ALL_ARMS: Dict[str, Arm] = {**ARMS, **EXTRA_ARMS}


def refresh_epochs_of(arm: Arm, run: RunConfig) -> Tuple[int, ...]:
    """The epochs at whose start ``arm`` refreshes its pseudo labels."""
    return refresh_schedule(run.st3d, run.st_epochs) if arm.st3d else run.refresh_epochs


def _recall(gt: np.ndarray, boxes: np.ndarray, t: float) -> np.ndarray:
    """(G,) bool — GT boxes with a box of ``boxes`` at 3D IoU >= t."""
    if gt.shape[0] == 0 or boxes.shape[0] == 0:
        return np.zeros(gt.shape[0], bool)
    return simfuse.iou_3d(gt, boxes).max(axis=1) >= t


def _frac(x: List[np.ndarray]) -> Optional[float]:
    a = np.concatenate(x) if x else np.zeros(0)
    return float(a.mean()) if a.size else None


def cap_inserted(edit, recorded: np.ndarray, rng: np.random.Generator):
    """``edit`` with each object's inserted points cut to a random subset of at most the number of
    raw points the scan holds inside its pseudo box (at least one point kept).

    edit: a ``simfuse.ScanEdit``; recorded: (E,) int — raw scan points inside each edited object's
    pseudo box (``edit.clear_boxes``); rng: seeded."""
    keep, offsets = [], [0]
    for e in range(edit.n_objects):
        lo, hi = int(edit.offsets[e]), int(edit.offsets[e + 1])
        n = hi - lo
        cap = max(1, int(recorded[e]))
        idx = np.arange(lo, hi) if n <= cap else lo + np.sort(rng.choice(n, cap, replace=False))
        keep.append(idx)
        offsets.append(offsets[-1] + idx.size)
    idx = np.concatenate(keep) if keep else np.zeros(0, np.int64)
    return edit._replace(points=edit.points[idx], offsets=np.asarray(offsets, np.int64))


CATEGORIES = ("car", "poor", "false")
"""A positive pseudo box by its IoU_3D to the best GT car: >= 0.5, [0.1, 0.5), < 0.1 (on clutter)."""


def _category(iou: np.ndarray) -> np.ndarray:
    """(3,) int — counts of :data:`CATEGORIES` among ``iou`` (N,)."""
    u = np.asarray(iou, np.float64)
    return np.array([(u >= 0.5).sum(), ((u >= 0.1) & (u < 0.5)).sum(), (u < 0.1).sum()], np.int64)


SUPPORT_BINS = ((0, 15), (16, 30), (31, math.inf))
"""The point-support bins of the recall table (``recall_by_support``'s defaults) and of the
per-refresh breakdown."""


def support_bin(npts: np.ndarray) -> np.ndarray:
    """(N,) int64 — the :data:`SUPPORT_BINS` index of each point count ``npts`` (N,); -1 outside every bin."""
    n = np.asarray(npts).reshape(-1)
    out = np.full(n.shape, -1, np.int64)
    for k, (lo, hi) in enumerate(SUPPORT_BINS):
        out[(n >= lo) & (n <= hi)] = k
    return out


class _BySupport:
    """Per-refresh breakdown of the pseudo labels by the point support of the GT car they hit
    (issue 22 item 3): per bin the GT cars with a positive at IoU_3D >= 0.5, with only an ignored
    box there, or with neither; the positives matched to the bin's cars (IoU >= 0.5), the share the
    repair replaced, their IoU before -> after, and the inserted over the recorded points."""

    def __init__(self) -> None:
        self.rows: Dict[str, Dict[str, float]] = {self.name(b): {k: 0.0 for k in (
            "n_gt", "gt_positive", "gt_ignored_only", "n_pos", "n_replaced", "iou_before_sum", "iou_after_sum",
            "inserted", "recorded")} for b in SUPPORT_BINS}

    @staticmethod
    def name(b) -> str:
        return f"{b[0]}-{b[1]}" if math.isfinite(b[1]) else f">={b[0]}"

    def add(self, scene, m_before, before, after, simulated, edit, ign_boxes) -> None:
        gt = scene.boxes
        if gt.shape[0] == 0:
            return
        gbin = support_bin(scene.num_points)
        pos_hit = np.zeros(gt.shape[0], bool)
        ok = before >= 0.5
        pos_hit[m_before.gt_index[ok]] = True
        ign_hit = np.zeros(gt.shape[0], bool)
        if ign_boxes.shape[0]:
            mi = match_to_gt(ign_boxes, gt)
            ign_hit[mi.gt_index[mi.iou >= 0.5]] = True
        inserted = np.zeros(before.shape[0])
        if edit is not None and edit.n_objects:
            counts = np.diff(edit.offsets)
            inserted[np.asarray(edit.rows, np.int64)] = counts
        for k, b in enumerate(SUPPORT_BINS):
            r = self.rows[self.name(b)]
            in_bin = gbin == k
            r["n_gt"] += int(in_bin.sum())
            r["gt_positive"] += int((in_bin & pos_hit).sum())
            r["gt_ignored_only"] += int((in_bin & ign_hit & ~pos_hit).sum())
            sel = ok & (gbin[np.maximum(m_before.gt_index, 0)] == k)
            r["n_pos"] += int(sel.sum())
            rep = sel & simulated
            r["n_replaced"] += int(rep.sum())
            r["iou_before_sum"] += float(before[rep].sum())
            r["iou_after_sum"] += float(after[rep].sum())
            r["inserted"] += float(inserted[rep].sum())
            r["recorded"] += float(np.asarray(scene.num_points)[m_before.gt_index[rep]].sum())

    def summary(self) -> Dict[str, Dict[str, Any]]:
        out = {}
        for name, r in self.rows.items():
            n_gt, n_pos, n_rep = r["n_gt"], r["n_pos"], r["n_replaced"]
            out[name] = {"n_gt": int(n_gt),
                         "gt_with_positive": 100.0 * r["gt_positive"] / n_gt if n_gt else None,
                         "gt_ignored_only": 100.0 * r["gt_ignored_only"] / n_gt if n_gt else None,
                         "n_positive": int(n_pos),
                         "replaced": 100.0 * n_rep / n_pos if n_pos else None,
                         "replaced_iou_before": r["iou_before_sum"] / n_rep if n_rep else None,
                         "replaced_iou_after": r["iou_after_sum"] / n_rep if n_rep else None,
                         "inserted_over_recorded": r["inserted"] / r["recorded"] if r["recorded"] else None}
        return out


class Refresher:
    """The pseudo-label refresh of one arm; ``refresher(model, epoch) -> list[Sample]``.

    scenes: the target-train scenes (their GT is read only for the statistics)
    memory: the Object Memory (TS arms), or for ``arm.memory == "teacher"`` a callable
    ``residual -> memory`` called once, at the first refresh, with the mean size of that refresh's
    positives minus the source's (D-22.24); repair_cfg: its RepairConfig
    cmlr: the CMLR parameters (CMLR arms)
    score_gate: ``arm.score_gate`` arms — a ``scoregate.ScoreGate`` (anything with
    ``allow(scores, npts) -> (M,) bool``); required by them, refused by the others
    """

    def __init__(self, arm: Arm, scenes, memory, run: RunConfig, repair_cfg: simfuse.RepairConfig,
                 cmlr: simfuse.CMLRConfig = simfuse.CMLRConfig(), log: Callable[[str], None] = print,
                 score_gate: Any = None) -> None:
        if not isinstance(arm, Arm):
            raise TypeError(f"arm: expected an Arm, got {type(arm).__name__}")
        if arm.score_gate != (score_gate is not None):
            raise ValueError(f"score_gate: arm {arm.key!r} (score_gate={arm.score_gate}) needs "
                             f"{'a calibrated score gate' if arm.score_gate else 'none'}, got {score_gate!r}")
        self.score_gate = score_gate
        if not arm.register:
            if repair_cfg.gate.name != "verified":
                raise ValueError(f"repair_cfg: arm {arm.key!r} turns the verified gate's registration off "
                                 f"(register=False), got the {repair_cfg.gate.name!r} gate (RepairConfig.paper()?)")
            repair_cfg = dataclasses.replace(repair_cfg, gate=dataclasses.replace(repair_cfg.gate, register=False))
        if arm.clear_replacement:
            repair_cfg = dataclasses.replace(repair_cfg, clear_replacement=simfuse.repair.ClearReplacement())
        if arm.resample_cap is not None:
            if repair_cfg.resample is None:
                raise ValueError(f"repair_cfg: arm {arm.key!r} caps the resampling (resample_cap={arm.resample_cap}), "
                                 "got a repair without resampling (RepairConfig.paper()?)")
            repair_cfg = dataclasses.replace(repair_cfg, resample=dataclasses.replace(repair_cfg.resample,
                                                                                      cap=arm.resample_cap))
        self.arm, self.scenes, self.memory, self.run, self.repair_cfg, self.cmlr, self.log = (
            arm, scenes, memory, run, repair_cfg, cmlr, log)
        self.epochs = refresh_epochs_of(arm, run)
        self.history: List[Dict[str, Any]] = []
        self.reliability: Dict[str, Any] = {}
        self.sets: List[Optional[PseudoLabelSet]] = [None] * len(scenes)

    def _labels(self, i: int, boxes: np.ndarray, scores: np.ndarray) -> PseudoLabelSet:
        if not self.arm.st3d:
            return PseudoLabelSet(boxes, scores, np.zeros(boxes.shape[0], bool), np.zeros(boxes.shape[0], np.int64))
        cfg = self.run.st3d
        self.sets[i] = ensemble_or_replace(self.sets[i], band_split(boxes, scores, cfg), cfg)
        return self.sets[i]

    def __call__(self, model: BEVDetector, epoch: int) -> List[Sample]:
        t0 = time.perf_counter()
        thr = self.run.st3d.neg_thresh if self.arm.st3d else self.run.pseudo_threshold
        dets = predict(model, [s.points for s in self.scenes], score_threshold=thr)
        t_pred = time.perf_counter() - t0
        t1 = time.perf_counter()
        samples: List[Sample] = []
        acc: Dict[str, List[np.ndarray]] = {k: [] for k in (
            "iou_before", "iou_after", "iou_sim_before", "iou_sim_after", "scores", "npts", "ign_true",
            "rec5", "rec7", "rec5_any", "replaced_cls", "blocked_cls")}
        n_pos = n_ign = n_sim = 0
        by_support = _BySupport()
        labelled = [self._labels(i, d.boxes, d.scores) for i, d in enumerate(dets)]
        if self.arm.ts and callable(self.memory):  # "teacher": SN'd to the first refresh's positives
            pos_boxes = np.concatenate([ps.boxes[ps.positive] for ps in labelled] + [np.zeros((0, 7))])
            if pos_boxes.shape[0] == 0:
                raise ValueError(f"arm {self.arm.key!r}: no positive pseudo box at the first refresh to take the "
                                 "target's mean size from (memory='teacher')")
            self.memory = self.memory(pos_boxes)
        for i, (s, ps) in enumerate(zip(self.scenes, labelled)):
            pos = ps.positive
            boxes, scores = ps.boxes[pos], ps.scores[pos]
            ign_boxes, ign_scores = ps.boxes[~pos], ps.scores[~pos]
            edit, simulated = None, np.zeros(boxes.shape[0], bool)
            m_before = match_to_gt(boxes, s.boxes)
            before = m_before.iou
            acc["iou_before"].append(before)
            acc["scores"].append(scores)
            npts = simfuse.points_in_boxes_mask(s.points, boxes).sum(1) if boxes.shape[0] else np.zeros(0, int)
            acc["npts"].append(npts)
            if self.arm.ts and boxes.shape[0]:
                offer = (self.score_gate.allow(scores, npts) if self.score_gate is not None
                         else np.ones(boxes.shape[0], bool))
                acc["blocked_cls"].append(_category(before[~offer]))
                rows = np.nonzero(offer)[0]
                if rows.size:
                    rep = simfuse.repair_scan(s.points, boxes[rows], np.ones(rows.size, np.int64), scores[rows],
                                              self.memory, origin=s.origin, config=self.repair_cfg)
                    boxes, scores = boxes.copy(), scores.copy()
                    boxes[rows], scores[rows], simulated[rows] = rep.boxes, rep.scores, rep.simulated
                    # the edit's rows index the offered boxes; the sample's pseudo array holds them all
                    edit = rep.edit if rep.edit is None else rep.edit._replace(rows=rows[np.asarray(rep.edit.rows, np.int64)])
                acc["replaced_cls"].append(_category(before[simulated]))
                if self.arm.cap_density and edit is not None and edit.n_objects:
                    # the positives' own point counts: edit.clear_boxes are those pseudo boxes (edit.rows)
                    edit = cap_inserted(edit, npts[np.asarray(edit.rows, np.int64)],
                                        np.random.default_rng(7919 * epoch + i))
                acc["iou_sim_before"].append(before[simulated])
            after = match_to_gt(boxes, s.boxes).iou if boxes.shape[0] else np.zeros(0)
            by_support.add(s, m_before, before, after, simulated, edit, ign_boxes)
            acc["iou_after"].append(after)
            if self.arm.ts:
                acc["iou_sim_after"].append(after[simulated])
            if ign_boxes.shape[0]:
                acc["ign_true"].append(match_to_gt(ign_boxes, s.boxes).iou >= 0.5)
            acc["rec5"].append(_recall(s.boxes, boxes, 0.5))
            acc["rec7"].append(_recall(s.boxes, boxes, 0.7))
            acc["rec5_any"].append(_recall(s.boxes, np.concatenate([boxes, ign_boxes]), 0.5))
            if self.arm.cmlr:
                w = self.cmlr.weights(scores, simulated=simulated)
                w_ign = self.cmlr.weights(ign_scores)
            else:
                w, w_ign = np.ones(boxes.shape[0]), np.ones(ign_boxes.shape[0])
            all_boxes = np.concatenate([boxes, ign_boxes]).reshape(-1, 7)
            ignored = np.r_[np.zeros(boxes.shape[0], bool), np.ones(ign_boxes.shape[0], bool)]
            samples.append(Sample(s.points, all_boxes, np.r_[w, w_ign], edit, s.frame_id,
                                  ignored if ignored.any() else None))
            n_pos += boxes.shape[0]
            n_ign += ign_boxes.shape[0]
            n_sim += int(simulated.sum())
        t_rep = time.perf_counter() - t1
        ib, ia = np.concatenate(acc["iou_before"]), np.concatenate(acc["iou_after"])
        pct = lambda x: None if x is None else 100.0 * x  # noqa: E731
        rec = {"epoch": epoch, "n_pseudo": n_pos, "n_ignored": n_ign, "n_gt": int(sum(s.boxes.shape[0] for s in self.scenes)),
               "precision@0.5": pct(_frac([ib >= 0.5])), "precision@0.7": pct(_frac([ib >= 0.7])),
               "precision_after@0.5": pct(_frac([ia >= 0.5])), "precision_after@0.7": pct(_frac([ia >= 0.7])),
               "recall@0.5": pct(_frac(acc["rec5"])), "recall@0.7": pct(_frac(acc["rec7"])),
               "recall_with_ignored@0.5": pct(_frac(acc["rec5_any"])),
               "ignored_true@0.5": pct(_frac(acc["ign_true"])),
               "mean_iou_before": float(ib.mean()) if ib.size else None,
               "mean_iou_after": float(ia.mean()) if ia.size else None,
               "n_simulated": n_sim, "match_rate": (n_sim / n_pos) if (self.arm.ts and n_pos) else None,
               "seconds_predict": t_pred, "seconds_repair": t_rep}
        rec["by_support"] = by_support.summary()
        if self.arm.ts:  # what the repair replaced (and the score term held back), by the positive's IoU_3D before
            for k in ("replaced_cls", "blocked_cls"):
                rec[k[:-4]] = dict(zip(CATEGORIES, np.sum(acc[k], axis=0).astype(int).tolist())) if acc[k] else None
        if self.arm.ts and n_sim:
            rec.update(sim_iou_before=float(np.concatenate(acc["iou_sim_before"]).mean()),
                       sim_iou_after=float(np.concatenate(acc["iou_sim_after"]).mean()))
        self.history.append(rec)
        if ib.size:
            t = reliability_table(np.clip(ib, 0, 1), np.clip(np.concatenate(acc["scores"]), 0, 1),
                                  np.concatenate(acc["npts"]).astype(np.int64))
            self.reliability = t.as_dict()
        f = lambda v: "n/a" if v is None else f"{v:.1f}"  # noqa: E731
        self.log(f"    refresh@{epoch} [{self.arm.key}]: {n_pos} pseudo + {n_ign} ignored ({rec['n_gt']} GT), "
                 f"P@0.5 {f(rec['precision@0.5'])} R@0.5 {f(rec['recall@0.5'])} %, "
                 f"mean IoU {rec['mean_iou_before'] or 0:.3f} -> {rec['mean_iou_after'] or 0:.3f}"
                 + (f", matched {n_sim} ({100 * rec['match_rate']:.1f} %)" if rec["match_rate"] is not None else "")
                 + f" [{t_pred:.1f}s + {t_rep:.1f}s]")
        return samples
