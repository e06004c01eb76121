"""ST3D's pseudo-label machinery, re-implemented from its public code (issue 14, item 1).

Read from github.com/CVMI-Lab/ST3D (``pcdet/utils/self_training_utils.py``,
``pcdet/utils/memory_ensemble_utils.py``, ``tools/train_utils/train_st_utils.py`` and the
``tools/cfgs/da-*/*_st3d*.yaml`` configs); no upstream code is copied.

- :class:`ST3DConfig` — the thresholds, the memory ensemble and the refresh schedule.
- :class:`PseudoLabelSet` — one frame's pseudo labels as ST3D keeps them between refreshes: boxes,
  scores, an *ignored* flag (ST3D: a negative class label) and the memory-voting counter.
- :func:`band_split` — a refresh's raw detections -> a :class:`PseudoLabelSet`: scores below
  ``neg_thresh`` are dropped, scores in ``[neg_thresh, pos_thresh)`` are *ignored* (neither object
  nor background), the rest are positives (``save_pseudo_label_batch``).
- :func:`consistency_ensemble` — ST3D's quality-aware memory ensemble of the previous memory and
  the new refresh, with memory voting (``consistency_ensemble``).
- :func:`refresh_schedule` — ST3D's refresh epochs: every ``UPDATE_PSEUDO_LABEL`` epoch (``[0]``)
  plus every ``UPDATE_PSEUDO_LABEL_INTERVAL``-th epoch (``train_st_utils.train_model_st``).
- :func:`calibrate_band` — ours, not ST3D's: ST3D's two thresholds read as IoUs and mapped onto our
  score through the source-only model's isotonic score -> IoU curve on held-out *labelled source*
  scans (the ``st3d_cal`` arm; docs/decisions.md D-22.20), with :func:`isotonic_increasing` and its
  slow reference :func:`isotonic_increasing_reference`.

How the detector treats ignored boxes follows ST3D's trainer and configs: the dense head (ST3D:
the anchor head, whose assigner gives an ignore box's anchors label -1) neither learns them as
objects nor as background and regresses no box to them; the second stage matches RoIs to positive
boxes only (ST3D's ``ProposalTargetLayer`` with ``SAMPLE_ROI_BY_EACH_CLASS: True``, set in both its
Waymo -> KITTI configs, matches a RoI only to boxes of its own class, and an ignored box's class is
negative), so a RoI on an ignored box is background for the quality / IoU target there. See
:mod:`experiments.selftrain.train`.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
import warnings
from typing import Any, Dict, NamedTuple, Optional, Tuple

import numpy as np

import simfuse

__all__ = ["ST3DConfig", "PseudoLabelSet", "band_split", "consistency_ensemble", "ensemble_or_replace",
           "refresh_schedule", "BandCalibration", "calibrate_band", "isotonic_increasing",
           "isotonic_increasing_reference", "MIN_CALIBRATION_DETECTIONS"]


@dataclass(frozen=True)
class ST3DConfig:
    """ST3D's self-training settings. Defaults: ST3D's Waymo -> KITTI car configs
    (``secondiou_st3d_car.yaml`` for the ensemble and the schedule, ``pvrcnn_st3d.yaml`` for
    ``NEG_THRESH`` 0.25, as issue 14 asks); see docs/decisions.md D-14.1 for what is ours."""

    pos_thresh: float = 0.6
    """``SELF_TRAIN.SCORE_THRESH`` (both W->K configs): scores >= this are positive pseudo labels.
    ST3D scores are IoU-predicted; ours are sqrt(heat x IoU-quality) (model.py) — the same
    number taken over unchanged (decisions D-14.1)."""
    neg_thresh: float = 0.25
    """``SELF_TRAIN.NEG_THRESH`` (PV-RCNN W->K; SECOND-IoU uses 0.2): scores below are dropped,
    scores in ``[neg_thresh, pos_thresh)`` ignored."""
    ensemble: bool = True
    """``MEMORY_ENSEMBLE.ENABLED`` with ``NAME: consistency_ensemble`` (SECOND-IoU W->K; PV-RCNN's
    config switches it off)."""
    ensemble_iou: float = 0.1
    """``MEMORY_ENSEMBLE.IOU_THRESH``: 3D IoU at which an old and a new box are the same object."""
    voting: bool = True
    """``MEMORY_VOTING.ENABLED``: count how many refreshes in a row an old box went unmatched."""
    ignore_after: int = 2
    """``MEMORY_VOTING.IGNORE_THRESH``: unmatched this many refreshes in a row -> ignored."""
    remove_after: int = 3
    """``MEMORY_VOTING.RM_THRESH``: unmatched this many refreshes in a row -> removed."""
    first_epochs: Tuple[int, ...] = (0,)
    """``UPDATE_PSEUDO_LABEL``: epochs that always refresh."""
    interval: int = 2
    """``UPDATE_PSEUDO_LABEL_INTERVAL`` (SECOND-IoU W->K: 2 over 30 epochs, i.e. 15 refreshes;
    PV-RCNN: 4): also refresh at every epoch ``e > 0`` with ``e % interval == 0``."""

    def __post_init__(self) -> None:
        for n in ("pos_thresh", "neg_thresh", "ensemble_iou"):
            v = getattr(self, n)
            if not isinstance(v, (int, float)) or not 0.0 <= float(v) <= 1.0:
                raise ValueError(f"{n}: expected a value in [0, 1], got {v!r}")
        if self.neg_thresh > self.pos_thresh:
            raise ValueError(f"neg_thresh: expected <= pos_thresh ({self.pos_thresh}), got {self.neg_thresh}")
        for n in ("ignore_after", "remove_after", "interval"):
            v = getattr(self, n)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ValueError(f"{n}: expected an int >= 1, got {v!r}")
        object.__setattr__(self, "first_epochs", tuple(int(e) for e in self.first_epochs))
        if any(e < 0 for e in self.first_epochs) or 0 not in self.first_epochs:
            raise ValueError(f"first_epochs: expected non-negative epochs including 0, got {self.first_epochs!r}")

    def replace(self, **changes) -> "ST3DConfig":
        return dataclasses.replace(self, **changes)


def refresh_schedule(cfg: ST3DConfig, n_epochs: int) -> Tuple[int, ...]:
    """Epochs in ``[0, n_epochs)`` at whose start ST3D refreshes its pseudo labels.

    >>> refresh_schedule(ST3DConfig(), 6)
    (0, 2, 4)
    """
    return tuple(e for e in range(n_epochs) if e in cfg.first_epochs or (e > 0 and e % cfg.interval == 0))


class PseudoLabelSet(NamedTuple):
    """One frame's pseudo labels between refreshes (ST3D's ``gt_infos`` of one frame).

    boxes: (M, 7) float64 — ``[x, y, z, dx, dy, dz, yaw]``
    scores: (M,) float64 — the teacher score each box was kept with
    ignored: (M,) bool — True = ignore box (ST3D: negative class label)
    counter: (M,) int64 — refreshes in a row the box went unmatched (ST3D's ``memory_counter``)
    """

    boxes: np.ndarray
    scores: np.ndarray
    ignored: np.ndarray
    counter: np.ndarray

    @staticmethod
    def empty() -> "PseudoLabelSet":
        return PseudoLabelSet(np.zeros((0, 7)), np.zeros(0), np.zeros(0, bool), np.zeros(0, np.int64))

    @property
    def positive(self) -> np.ndarray:
        """(M,) bool — boxes that are learned as objects."""
        return ~self.ignored

    def take(self, mask: np.ndarray) -> "PseudoLabelSet":
        return PseudoLabelSet(self.boxes[mask], self.scores[mask], self.ignored[mask], self.counter[mask])


def band_split(boxes: np.ndarray, scores: np.ndarray, cfg: ST3DConfig) -> PseudoLabelSet:
    """Detections of one frame -> pseudo labels with ST3D's score band.

    boxes: (M, 7) float; scores: (M,) float in [0, 1]. Rows with score < ``neg_thresh`` are
    dropped; rows with ``neg_thresh <= score < pos_thresh`` are ignored; the rest are positives.
    The inputs are not modified.

    >>> s = band_split(np.zeros((3, 7)) + [0, 0, 0, 4, 2, 1.5, 0], np.array([0.1, 0.4, 0.9]), ST3DConfig())
    >>> s.scores.tolist(), s.ignored.tolist()
    ([0.4, 0.9], [True, False])
    """
    b = np.array(boxes, np.float64, copy=True).reshape(-1, 7)
    s = np.array(scores, np.float64, copy=True).reshape(-1)
    if b.shape[0] != s.shape[0]:
        raise ValueError(f"scores: expected ({b.shape[0]},) to match boxes, got {s.shape}")
    keep = s >= cfg.neg_thresh
    b, s = b[keep], s[keep]
    return PseudoLabelSet(b, s, s < cfg.pos_thresh, np.zeros(s.shape[0], np.int64))


def consistency_ensemble(old: PseudoLabelSet, new: PseudoLabelSet, cfg: ST3DConfig) -> PseudoLabelSet:
    """ST3D's consistency ensemble of a frame's memory ``old`` and this refresh's ``new`` labels.

    As ST3D's ``consistency_ensemble`` (``WEIGHTED`` off):

    1. ``new`` empty: every old counter + 1, nothing else changes (ST3D applies no voting then);
       ``old`` empty: ``new``.
    2. Each old box takes its best-3D-IoU new box (not one-to-one). IoU >= ``ensemble_iou``:
       matched — the row becomes the new box (with its score and ignored flag) when the new score
       is higher, and its counter resets to 0.
    3. Unmatched old boxes (voting on): counter + 1; counter >= ``ignore_after`` -> ignored;
       counter >= ``remove_after`` -> removed. A row once ignored stays ignored until a
       higher-scored box replaces it (ST3D never clears the negative label).
    4. New boxes whose best IoU to every old box is below ``ensemble_iou`` are appended.

    Inputs are not modified.
    """
    if new.boxes.shape[0] == 0:
        return old._replace(counter=old.counter + 1)
    if old.boxes.shape[0] == 0:
        return new
    boxes, scores = old.boxes.copy(), old.scores.copy()
    ignored, counter = old.ignored.copy(), old.counter.copy()
    iou = simfuse.iou_3d(old.boxes, new.boxes)  # (N_old, N_new)
    best = np.argmax(iou, axis=1)
    best_iou = iou[np.arange(iou.shape[0]), best]
    matched = best_iou >= cfg.ensemble_iou
    rows = np.nonzero(matched)[0]
    cols = best[rows]
    take = new.scores[cols] > scores[rows]
    r, c = rows[take], cols[take]
    boxes[r], scores[r], ignored[r] = new.boxes[c], new.scores[c], new.ignored[c]
    counter[rows] = 0
    if cfg.voting:
        counter[~matched] += 1
        ignored |= counter >= cfg.ignore_after
        keep = counter < cfg.remove_after
        boxes, scores, ignored, counter = boxes[keep], scores[keep], ignored[keep], counter[keep]
    appear = iou.max(axis=0) < cfg.ensemble_iou
    return PseudoLabelSet(np.concatenate([boxes, new.boxes[appear]]), np.concatenate([scores, new.scores[appear]]),
                          np.concatenate([ignored, new.ignored[appear]]),
                          np.concatenate([counter, new.counter[appear]]))


def ensemble_or_replace(old: Optional[PseudoLabelSet], new: PseudoLabelSet, cfg: ST3DConfig) -> PseudoLabelSet:
    """The memory after a refresh: ``new`` at the first refresh (ST3D: ``need_update`` is off at
    epoch 0) or with the ensemble off, else :func:`consistency_ensemble`."""
    if old is None or not cfg.ensemble:
        return new
    return consistency_ensemble(old, new, cfg)


MIN_CALIBRATION_DETECTIONS = 20
"""Fewer source detections than this make :func:`calibrate_band` a ValueError (D-22.20)."""


def isotonic_increasing(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Non-decreasing least-squares fit of ``y`` on ``x`` (pool adjacent violators).

    x: (N,) float — e.g. detection scores; y: (N,) float — e.g. their 3D IoU to the best GT.
    Equal ``x`` are pooled first (one fitted value per distinct ``x``). Returns (N,) float64, the
    fitted value of each input row, in the input order.

    >>> isotonic_increasing(np.array([0.1, 0.2, 0.3]), np.array([0.5, 0.1, 0.9])).tolist()
    [0.3, 0.3, 0.9]
    """
    x = np.asarray(x, np.float64).reshape(-1)
    y = np.asarray(y, np.float64).reshape(-1)
    if x.shape != y.shape:
        raise ValueError(f"y: expected shape {x.shape} to match x, got {y.shape}")
    if x.size == 0:
        return np.zeros(0)
    ux, inv = np.unique(x, return_inverse=True)
    w = np.bincount(inv).astype(np.float64)
    m = np.bincount(inv, weights=y) / w
    # blocks as a stack of (mean, weight, count of distinct x)
    means, weights, counts = [], [], []
    for mi, wi in zip(m, w):
        means.append(mi), weights.append(wi), counts.append(1)
        while len(means) > 1 and means[-2] > means[-1]:
            m2, w2, c2 = means.pop(), weights.pop(), counts.pop()
            means[-1] = (means[-1] * weights[-1] + m2 * w2) / (weights[-1] + w2)
            weights[-1] += w2
            counts[-1] += c2
    fit = np.repeat(np.asarray(means), counts)
    return fit[inv]


def isotonic_increasing_reference(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Slow, obviously correct :func:`isotonic_increasing`: the min-max formula of isotonic
    regression over the G distinct x (sorted), f_i = min_{k >= i} max_{j <= i} mean(y of groups
    j..k), O(G^3); same arguments and result."""
    x = np.asarray(x, np.float64).reshape(-1)
    y = np.asarray(y, np.float64).reshape(-1)
    if x.size == 0:
        return np.zeros(0)
    ux = np.unique(x)
    sums = np.array([y[x == u].sum() for u in ux])
    cnts = np.array([(x == u).sum() for u in ux], np.float64)
    g = ux.size
    f = np.empty(g)
    for i in range(g):
        f[i] = min(max(sums[j:k + 1].sum() / cnts[j:k + 1].sum() for j in range(i + 1)) for k in range(i, g))
    return f[np.searchsorted(ux, x)]


class BandCalibration(NamedTuple):
    """ST3D's band mapped onto our score (:func:`calibrate_band`).

    neg_thresh, pos_thresh: the calibrated thresholds (scores); n: source detections used;
    reached: {"pos", "neg"} -> whether the fit reaches the IoU target (False: ST3D's fixed value
    kept); censored: {"pos", "neg"} -> the fit is at the target already at the lowest detection
    score; targets: {"pos", "neg"} the IoU targets; curve: [(score, fitted IoU)] at the fit's steps."""

    neg_thresh: float
    pos_thresh: float
    n: int
    reached: Dict[str, bool]
    censored: Dict[str, bool]
    targets: Dict[str, float]
    curve: Tuple[Tuple[float, float], ...]

    def config(self, base: ST3DConfig) -> ST3DConfig:
        """``base`` with this band."""
        return base.replace(neg_thresh=self.neg_thresh, pos_thresh=self.pos_thresh)

    def as_dict(self) -> Dict[str, Any]:
        d = self._asdict()
        d["curve"] = [list(c) for c in self.curve]
        return d


def calibrate_band(scores: np.ndarray, ious: np.ndarray, base: ST3DConfig = ST3DConfig(), *,
                   warn=None) -> BandCalibration:
    """ST3D's ``pos_thresh`` / ``neg_thresh`` of ``base``, read as IoUs, mapped onto the score axis
    of ``scores`` (docs/decisions.md D-22.20).

    scores: (N,) float — a source-only model's detection scores on held-out *labelled source* scans;
    ious: (N,) float in [0, 1] — each detection's 3D IoU to its best GT box (0: none).
    f = :func:`isotonic_increasing` (scores, ious); each threshold is the lowest detection score whose
    f reaches the IoU target. A target f never reaches keeps ``base``'s value (``reached`` False; a
    warning through ``warn``, default ``warnings.warn``); ``neg_thresh`` is capped at ``pos_thresh``.
    ValueError for fewer than :data:`MIN_CALIBRATION_DETECTIONS` detections, mismatched shapes,
    scores outside [0, 1] or non-finite values.

    >>> c = calibrate_band(np.linspace(0.05, 0.5, 40), np.linspace(0.0, 0.8, 40))
    >>> round(c.neg_thresh, 3), round(c.pos_thresh, 3)
    (0.2, 0.396)
    """
    s = np.asarray(scores, np.float64).reshape(-1)
    u = np.asarray(ious, np.float64).reshape(-1)
    if s.shape != u.shape:
        raise ValueError(f"ious: expected shape {s.shape} to match scores, got {u.shape}")
    if not (np.isfinite(s).all() and np.isfinite(u).all()):
        raise ValueError("scores, ious: expected finite values, got NaN or inf")
    if s.size and (s.min() < 0 or s.max() > 1):
        raise ValueError(f"scores: expected values in [0, 1], got [{s.min():.3g}, {s.max():.3g}]")
    if u.size and (u.min() < 0 or u.max() > 1):
        raise ValueError(f"ious: expected values in [0, 1], got [{u.min():.3g}, {u.max():.3g}]")
    if s.size < MIN_CALIBRATION_DETECTIONS:
        raise ValueError(f"scores: expected >= {MIN_CALIBRATION_DETECTIONS} source detections to calibrate "
                         f"ST3D's band (degenerate calibration), got {s.size}")
    warn = warn or (lambda msg: warnings.warn(msg, RuntimeWarning, stacklevel=3))
    order = np.argsort(s, kind="stable")
    s, u = s[order], u[order]
    f = isotonic_increasing(s, u)
    targets = {"pos": float(base.pos_thresh), "neg": float(base.neg_thresh)}
    out, reached, censored = {}, {}, {}
    for k, t in targets.items():
        hit = np.nonzero(f >= t)[0]
        reached[k] = bool(hit.size)
        censored[k] = bool(hit.size and hit[0] == 0)
        out[k] = float(s[hit[0]]) if hit.size else t
        if not hit.size:
            warn(f"calibrate_band: the source score -> IoU fit never reaches IoU {t:g} (max {f.max():.3f} over "
                 f"{s.size} detections); {k}_thresh keeps ST3D's fixed {t:g}")
    neg = min(out["neg"], out["pos"])
    steps = np.r_[0, np.nonzero(np.diff(f))[0] + 1]
    curve = tuple((float(s[i]), float(f[i])) for i in steps)
    return BandCalibration(neg, out["pos"], int(s.size), reached, censored, targets, curve)
