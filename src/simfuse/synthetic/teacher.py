"""A teacher emulator: GT boxes of a :class:`~simfuse.synthetic.Scene` -> realistic pseudo labels.

It stands in for an early self-training teacher (a detector trained on one platform, run on
another), so that later stages can measure how much a repair improves pseudo labels against the
ground truth the emulator started from. Per GT box i with ``n_i`` points inside and range
``r_i = ||centre_i - origin||``:

1. **Miss.** Detected with probability ``recall_max * n/(n + miss_half_points) *
   exp(-recall_range_decay * r)``; a box with no points with ``empty_detect_prob``.
2. **Difficulty.** ``d = 1 + r / noise_range_scale + noise_sparse_gain * noise_sparse_points /
   (n + noise_sparse_points)``: 1 for a dense object at the sensor, growing with range and
   sparsity; every noise sigma below is multiplied by ``d``.
3. **Noise.** Centre: Gaussian ``center_sigma`` on x and y, plus ``depth_sigma`` along the
   horizontal sensor ray (depth is what a sparse view pins down worst), ``z_sigma`` on z. Sizes:
   log-normal ``size_sigma``; with probability ``size_bias_prob`` all three sizes are scaled by
   ``1 +/- size_bias_scale`` (a source-domain size prior). Yaw: Gaussian ``yaw_sigma``, flipped by
   pi with probability ``min(yaw_flip_prob * d, 0.5)``.
4. **Score.** ``sigmoid(score_slope * (IoU_3d(pseudo, GT) - score_iou_mid) + N(0, score_noise))``:
   a noisy increasing function of the true box quality (so a reliability analysis sees
   score-quality correlation, as the paper's Fig. 5 does).
5. **False positives.** Each clutter box (``Scene.clutter_boxes``) becomes a car-like false
   positive with probability ``fp_prob``: car-like sizes (``fp_size_mean`` +/- ``fp_size_sigma``),
   BEV centre uniform in the clutter box's footprint, bottom on the clutter's bottom face, yaw the
   clutter's +/- ``fp_yaw_sigma``, score ``sigmoid(N(fp_score_logit_mean, fp_score_logit_sigma))``.
   A candidate with 3D IoU > ``fp_max_gt_iou`` to any GT box is dropped (it would not be false).
   Car-sized clutter (``Scene.clutter_kinds`` 3-6 of the ``"hard"`` world: pedestrian groups,
   barriers, hedges, trailers) fools a detector far more often: probability
   ``fp_prob_car_sized``, score logit mean ``fp_car_sized_score_logit_mean``.

The output is sorted by descending score (as a detector's NMS output); ``gt_index`` links each
pseudo box to its GT row (-1: false positive). Defaults were chosen so that on the synthetic
world (``vehicle``/``drone``/``quadruped`` presets, seeds 0-11) well-observed cars (>= 100 points,
< 25 m) have a median 3D IoU of about 0.59, sparse or far ones (< 20 points or > 45 m) about 0.3,
Spearman(score, IoU) is about 0.65, cars with 1-9 points are missed about half the time (those
with >= 50 points about 1 in 10, those with none almost always), and 7-8 % of the detections are
false positives; tests/test_teacher.py pins the bands.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, NamedTuple, Tuple

import numpy as np

from .._angles import wrap_angle
from ..boxes import iou_3d
from .._validation import check_fraction, check_int, check_positive, make_rng
from ._layout import CAR_SIZED_CLUTTER as _CAR_SIZED
from .scene import Scene

__all__ = ["TeacherConfig", "PseudoLabels", "emulate_teacher"]


@dataclass(frozen=True)
class TeacherConfig:
    """Parameters of :func:`emulate_teacher` (model in the module docstring).

    No published teacher statistics exist for these platforms; every default below is a design
    choice made to look like an early cross-platform self-training teacher (ST3D round 0), checked
    by the measurements in tests/test_teacher.py (median IoU bands, miss rates by point count).

    >>> cfg = TeacherConfig(fp_prob=0.0)
    >>> cfg.fp_prob, cfg.recall_max
    (0.0, 0.95)
    """

    recall_max: float = 0.95
    """Detection probability of a dense, near car (teachers miss a few even then)."""
    miss_half_points: float = 5.0
    """Points in the box at which the detection probability is half of ``recall_max``."""
    empty_detect_prob: float = 0.02
    """Detection probability of a car with 0 points (rare hallucination from context)."""
    recall_range_decay: float = 0.003
    """Per metre: extra range penalty on the detection probability (x0.86 at 50 m)."""
    center_sigma: float = 0.15
    """Metres, per horizontal axis, at difficulty 1."""
    depth_sigma: float = 0.2
    """Metres, extra noise along the horizontal sensor ray, at difficulty 1."""
    z_sigma: float = 0.06
    """Metres, vertical centre noise at difficulty 1."""
    size_sigma: float = 0.06
    """Log-normal relative size noise (each of dx, dy, dz) at difficulty 1."""
    size_bias_prob: float = 0.15
    """Probability that a box's sizes are all scaled by ``1 +/- size_bias_scale``."""
    size_bias_scale: float = 0.15
    """Relative size bias of such a box (sign drawn per box)."""
    yaw_sigma: float = 0.06
    """Radians, heading noise at difficulty 1."""
    yaw_flip_prob: float = 0.04
    """Probability of a heading flipped by pi at difficulty 1 (scaled by d, capped at 0.5)."""
    noise_range_scale: float = 40.0
    """Metres: the range term of the difficulty, ``r / noise_range_scale``."""
    noise_sparse_gain: float = 3.0
    """Weight of the sparsity term of the difficulty."""
    noise_sparse_points: float = 30.0
    """Points scale of the sparsity term ``s / (n + s)``."""
    score_iou_mid: float = 0.45
    """3D IoU at which the noiseless score is 0.5."""
    score_slope: float = 8.0
    """Logit slope of the score in IoU."""
    score_noise: float = 1.5
    """Std of the Gaussian logit noise of the score."""
    fp_prob: float = 0.08
    """Probability that a clutter box yields a false positive."""
    fp_size_mean: Tuple[float, float, float] = (4.3, 1.85, 1.6)
    """Mean (dx, dy, dz) of false positives, metres (a typical car)."""
    fp_size_sigma: Tuple[float, float, float] = (0.4, 0.15, 0.12)
    """Std of the false positives' sizes, metres."""
    fp_yaw_sigma: float = 0.3
    """Radians: false-positive heading spread about the clutter box's yaw."""
    fp_score_logit_mean: float = -1.2
    """Mean score logit of a false positive (sigmoid(-1.2) = 0.23)."""
    fp_score_logit_sigma: float = 0.8
    """Std of the false positives' score logits."""
    fp_prob_car_sized: float = 0.5
    """Probability that a car-sized clutter object (clutter kinds 3-6, the ``"hard"`` world) yields
    a false positive: our choice, so that such confident false positives reach the repair gate
    (issue 11: real teachers fire on pedestrian groups, barriers and trailers)."""
    fp_car_sized_score_logit_mean: float = 0.0
    """Mean score logit of a false positive on car-sized clutter (sigmoid(0) = 0.5, half of them
    above a typical 0.5 pseudo-label threshold)."""
    fp_max_gt_iou: float = 0.1
    """False-positive candidates overlapping a GT box more than this (3D IoU) are dropped."""
    fp_label: int = 1
    """Class label of false positives (1 = car)."""

    def __post_init__(self) -> None:
        for name in ("recall_max", "empty_detect_prob", "size_bias_prob", "yaw_flip_prob", "fp_prob", "fp_max_gt_iou",
                     "fp_prob_car_sized"):
            check_fraction(getattr(self, name), name)
        for name in ("miss_half_points", "noise_range_scale", "noise_sparse_points", "score_slope"):
            check_positive(getattr(self, name), name)
        for name in (
            "recall_range_decay", "center_sigma", "depth_sigma", "z_sigma", "size_sigma", "yaw_sigma",
            "noise_sparse_gain", "score_noise", "fp_yaw_sigma", "fp_score_logit_sigma",
        ):
            check_positive(getattr(self, name), name, allow_zero=True)
        if not (0.0 <= check_positive(self.size_bias_scale, "size_bias_scale", allow_zero=True) < 1.0):
            raise ValueError(f"size_bias_scale: expected a value in [0, 1), got {self.size_bias_scale!r}")
        check_fraction(self.score_iou_mid, "score_iou_mid")
        for name in ("fp_score_logit_mean", "fp_car_sized_score_logit_mean"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v):
                raise ValueError(f"{name}: expected a finite number, got {v!r}")
        for name, allow_zero in (("fp_size_mean", False), ("fp_size_sigma", True)):
            v = getattr(self, name)
            if not isinstance(v, (tuple, list)) or len(v) != 3:
                raise ValueError(f"{name}: expected 3 numbers (dx, dy, dz), got {v!r}")
            for j, x in enumerate(v):
                check_positive(x, f"{name}[{j}]", allow_zero=allow_zero)
            object.__setattr__(self, name, tuple(float(x) for x in v))
        check_int(self.fp_label, "fp_label", minimum=1)


class PseudoLabels(NamedTuple):
    """Pseudo labels of one scene, sorted by descending score.

    boxes: (P, 7) float64 — docs/method.md §1 boxes, yaw wrapped to (-pi, pi]
    labels: (P,) int64 — class ids (>= 1)
    scores: (P,) float64 — confidences in [0, 1]
    gt_index: (P,) int64 — row of the GT box in ``scene.boxes`` each came from, -1 for a false
        positive

    >>> import numpy as np
    >>> p = PseudoLabels(np.array([[10.0, 0, -1, 4, 2, 1.5, 0]]), np.array([1]), np.array([0.8]), np.array([0]))
    >>> p.as_st3d_gt_boxes().tolist()
    [[10.0, 0.0, -1.0, 4.0, 2.0, 1.5, 0.0, 1.0, 0.800000011920929]]
    """

    boxes: np.ndarray
    labels: np.ndarray
    scores: np.ndarray
    gt_index: np.ndarray

    def as_st3d_gt_boxes(self) -> np.ndarray:
        """The ST3D pseudo-label ``gt_boxes`` array (integration notes §1.3): float32 (P, 9)
        ``[x, y, z, dx, dy, dz, heading, label, score]``."""
        return np.column_stack([self.boxes, self.labels, self.scores]).astype(np.float32).reshape(-1, 9)


def _sigmoid(x: np.ndarray) -> np.ndarray:
    return 0.5 * (1.0 + np.tanh(0.5 * x))  # overflow-free logistic


def _iou_3d(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``(M, K)`` 3D IoU (:func:`simfuse.boxes.iou_3d`), empty inputs allowed."""
    if a.shape[0] == 0 or b.shape[0] == 0:
        return np.zeros((a.shape[0], b.shape[0]))
    return np.asarray(iou_3d(a, b), dtype=np.float64)


# --- the emulator -------------------------------------------------------------------------------

def _true_positives(scene: Scene, rng: np.random.Generator, cfg: TeacherConfig):
    gt = scene.boxes
    m = gt.shape[0]
    # Every draw has a fixed size (m), so the stream does not depend on earlier outcomes.
    u_detect = rng.random(m)
    e_xy = rng.standard_normal((m, 2))
    e_depth = rng.standard_normal(m)
    e_z = rng.standard_normal(m)
    e_size = rng.standard_normal((m, 3))
    u_bias = rng.random(m)
    bias_sign = np.where(rng.random(m) < 0.5, -1.0, 1.0)
    e_yaw = rng.standard_normal(m)
    u_flip = rng.random(m)
    e_score = rng.standard_normal(m)

    n = scene.num_points.astype(np.float64)
    ray = gt[:, :3] - scene.origin[None, :]
    rng_m = np.linalg.norm(ray, axis=1)
    p_detect = cfg.recall_max * n / (n + cfg.miss_half_points) * np.exp(-cfg.recall_range_decay * rng_m)
    p_detect = np.where(n > 0, p_detect, cfg.empty_detect_prob)
    keep = u_detect < p_detect

    d = 1.0 + rng_m / cfg.noise_range_scale + cfg.noise_sparse_gain * cfg.noise_sparse_points / (
        n + cfg.noise_sparse_points
    )
    hyp = np.hypot(ray[:, 0], ray[:, 1])
    safe = np.where(hyp > 1e-9, hyp, 1.0)
    ray_xy = np.where(hyp[:, None] > 1e-9, ray[:, :2] / safe[:, None], 0.0)

    boxes = gt.copy()
    boxes[:, :2] += (cfg.center_sigma * e_xy + cfg.depth_sigma * e_depth[:, None] * ray_xy) * d[:, None]
    boxes[:, 2] += cfg.z_sigma * d * e_z
    scale = np.exp(cfg.size_sigma * d[:, None] * e_size)
    scale *= np.where(u_bias < cfg.size_bias_prob, 1.0 + bias_sign * cfg.size_bias_scale, 1.0)[:, None]
    boxes[:, 3:6] = np.maximum(gt[:, 3:6] * scale, 0.05)
    flip = u_flip < np.minimum(cfg.yaw_flip_prob * d, 0.5)
    boxes[:, 6] = wrap_angle(gt[:, 6] + cfg.yaw_sigma * d * e_yaw + np.where(flip, np.pi, 0.0))

    idx = np.nonzero(keep)[0]
    boxes = boxes[idx]
    iou = np.diag(_iou_3d(boxes, gt[idx])) if idx.size else np.zeros(0)
    scores = _sigmoid(cfg.score_slope * (iou - cfg.score_iou_mid) + cfg.score_noise * e_score[idx])
    return boxes, scene.labels[idx].copy(), scores, idx.astype(np.int64)


def _false_positives(scene: Scene, rng: np.random.Generator, cfg: TeacherConfig):
    clutter = scene.clutter_boxes
    k = clutter.shape[0]
    u_fp = rng.random(k)
    e_size = rng.standard_normal((k, 3))
    u_pos = rng.random((k, 2)) - 0.5
    e_yaw = rng.standard_normal(k)
    e_score = rng.standard_normal(k)

    size = np.maximum(np.array(cfg.fp_size_mean) + np.array(cfg.fp_size_sigma) * e_size,
                      0.5 * np.array(cfg.fp_size_mean))
    local = u_pos * clutter[:, 3:5]
    c, s = np.cos(clutter[:, 6]), np.sin(clutter[:, 6])
    boxes = np.empty((k, 7))
    boxes[:, 0] = clutter[:, 0] + c * local[:, 0] - s * local[:, 1]
    boxes[:, 1] = clutter[:, 1] + s * local[:, 0] + c * local[:, 1]
    boxes[:, 2] = clutter[:, 2] - clutter[:, 5] / 2.0 + size[:, 2] / 2.0
    boxes[:, 3:6] = size
    boxes[:, 6] = wrap_angle(clutter[:, 6] + cfg.fp_yaw_sigma * e_yaw)
    car_sized = np.isin(scene.clutter_kinds, _CAR_SIZED)
    mean = np.where(car_sized, cfg.fp_car_sized_score_logit_mean, cfg.fp_score_logit_mean)
    scores = _sigmoid(mean + cfg.fp_score_logit_sigma * e_score)

    keep = u_fp < np.where(car_sized, cfg.fp_prob_car_sized, cfg.fp_prob)
    if scene.boxes.shape[0] and keep.any():
        overlap = _iou_3d(boxes[keep], scene.boxes).max(axis=1)
        keep[np.nonzero(keep)[0][overlap > cfg.fp_max_gt_iou]] = False
    p = int(keep.sum())
    return boxes[keep], np.full(p, cfg.fp_label, dtype=np.int64), scores[keep], np.full(p, -1, dtype=np.int64)


def emulate_teacher(scene: Scene, seed: Any, config: TeacherConfig = TeacherConfig()) -> PseudoLabels:
    """Pseudo labels a cross-platform teacher would emit for ``scene`` (model: module docstring).

    scene: the sweep and its GT (never modified)
    seed: int seed or ``numpy.random.Generator``; the same seed gives the same labels
    config: :class:`TeacherConfig`

    Returns :class:`PseudoLabels` sorted by descending score.

    >>> import numpy as np
    >>> boxes = np.array([[10.0, 0, -1.05, 4.4, 1.8, 1.5, 0], [20.0, 5, -1.05, 4.4, 1.8, 1.5, 1.0]])
    >>> scene = Scene(np.zeros((0, 4)), boxes, [1, 1], [300, 300], np.zeros(3), "vehicle", "f0", 1.8, 0.0, 0.0)
    >>> p = emulate_teacher(scene, seed=0)
    >>> p.boxes.shape[1], bool(np.all(np.diff(p.scores) <= 0)), set(p.gt_index.tolist()) <= {-1, 0, 1}
    (7, True, True)
    >>> bool(np.array_equal(emulate_teacher(scene, seed=0).boxes, p.boxes))  # same seed, same labels
    True
    """
    if not isinstance(scene, Scene):
        raise TypeError(f"scene: expected a simfuse.synthetic.Scene, got {type(scene).__name__}")
    if not isinstance(config, TeacherConfig):
        raise TypeError(f"config: expected a TeacherConfig, got {type(config).__name__}")
    if scene.boxes.shape[0] and np.any(scene.boxes[:, 3:6] <= 0):
        raise ValueError("scene.boxes: expected positive sizes dx, dy, dz")
    for name in ("boxes", "clutter_boxes", "origin"):
        if not np.all(np.isfinite(getattr(scene, name))):
            raise ValueError(f"scene.{name}: expected finite values")
    if scene.clutter_boxes.shape[0] and np.any(scene.clutter_boxes[:, 3:6] <= 0):
        raise ValueError("scene.clutter_boxes: expected positive sizes dx, dy, dz")
    if scene.num_points.size and scene.num_points.min() < 0:
        raise ValueError(f"scene.num_points: expected counts >= 0, got minimum {int(scene.num_points.min())}")
    rng = make_rng(seed)
    tp = _true_positives(scene, rng, config)
    fp = _false_positives(scene, rng, config)
    boxes = np.concatenate([tp[0], fp[0]]).reshape(-1, 7)
    labels = np.concatenate([tp[1], fp[1]]).astype(np.int64)
    scores = np.clip(np.concatenate([tp[2], fp[2]]), 0.0, 1.0).astype(np.float64)
    gt_index = np.concatenate([tp[3], fp[3]]).astype(np.int64)
    order = np.argsort(-scores, kind="stable")
    return PseudoLabels(boxes[order], labels[order], scores[order], gt_index[order])

