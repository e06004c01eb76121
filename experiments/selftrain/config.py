"""Configuration of the self-training ablation (issue 7): the detector and the run.

Two frozen, validated dataclasses:

- :class:`DetectorConfig` — the BEV grid, the network widths and the second stage.
- :class:`RunConfig` — scene counts, epochs, the plain loop's refresh schedule, the ST3D arms'
  settings (:class:`~experiments.selftrain.st3d.ST3DConfig`), seeds, evaluation.

Three sizes: :func:`default_config` (the measured run, sized to fit ~30 min per transfer on two
cores), :func:`small_config` (``--small``, < 3 min) and :func:`tiny_config` (the test, < 60 s).
Every default's docstring says where it came from; "ours" means a choice of this benchmark, not of
the paper (the paper trains Voxel R-CNN / PV-RCNN on Pi3DET, which two CPU cores cannot).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Tuple

from .st3d import ST3DConfig

__all__ = ["DetectorConfig", "RunConfig", "default_config", "small_config", "tiny_config", "SIZES"]


def _pos(name: str, v: float, allow_zero: bool = False) -> None:
    if not (v > 0 or (allow_zero and v == 0)):
        raise ValueError(f"{name}: expected a {'non-negative' if allow_zero else 'positive'} value, got {v!r}")


@dataclass(frozen=True)
class DetectorConfig:
    """The BEV detector of :mod:`experiments.selftrain.model`."""

    grid_range: float = 28.8
    """Half-width of the square BEV grid (m), centred on the sensor. Ours: the world puts car
    centres within 27 m (``WorldConfig.car_range``); 28.8 m keeps whole cars and is 144 cells of
    0.4 m."""
    cell: float = 0.4
    """Pillar size (m). Ours: ~4.5 cells across a 1.8 m wide car; 0.4 m is a common pillar size
    (PointPillars uses 0.16 m at far higher cost)."""
    ground_align: bool = True
    """Shift every scan (and its boxes) by its estimated ground height before the detector sees it
    (and shift the detections back). Ours: without it the sensor-height difference between the
    platforms (vehicle 1.8 m, drone 2.0-2.9 m, quadruped 0.77 m) moves every target box by 0.2-1 m
    in z and the source-only 3D AP is 0 (measured), which leaves the 3D columns of the ablation
    empty; with it the remaining gap is the viewpoint / sparsity gap that Target Simulation
    addresses. Like ST3D's statistical normalisation, a known-statistics correction."""
    ground_quantile: float = 0.02
    """Quantile of the near points' z taken as the ground (ours)."""
    ground_radius: float = 20.0
    """Only points within this BEV distance enter the ground estimate (m; ours)."""
    z_range: Tuple[float, float] = (-1.0, 4.0)
    """Points outside this z band (m above the estimated ground; sensor frame if ``ground_align`` is
    off) are dropped. Covers a 1.9 m car on the ground and keeps the ground returns."""
    width: int = 16
    """Channels of the first block; later blocks use ``2 * width``. Ours, sized by the time budget:
    one fwd+bwd of a batch of 4 took 0.013 s/scan at width 16 vs 0.033 s at 32 on two idle cores."""
    head_stride: int = 2
    """Stride of the heat-map grid relative to the pillar grid (0.8 m heat-map cells)."""
    min_radius: int = 2
    """Smallest Gaussian radius (heat-map cells) — CenterPoint's default."""
    second_stage: bool = True
    """Refine the top proposals from the points inside them (the "R-CNN" stage)."""
    rois_train: int = 24
    """Proposals per scan sent to the second stage during training (plus ``gt_rois`` jittered
    GT boxes). Ours."""
    gt_rois: int = 8
    """Jittered (pseudo-)GT boxes added as training RoIs, so the second stage sees foreground
    RoIs before the first stage is good. Ours."""
    rois_test: int = 48
    """Proposals per scan at inference (top-K heat-map peaks). Ours; > the 40-car world maximum."""
    roi_points: int = 48
    """Points sampled (with repetition when fewer) from each RoI for the PointNet. Ours."""
    roi_enlarge: float = 0.4
    """RoIs are enlarged by this much on every side before cropping points (m). Ours."""
    fg_iou: float = 0.55
    """RoIs with BEV IoU >= this to a (pseudo-)GT box are foreground: their residual is regressed
    (Voxel R-CNN's ``REG_FG_THRESH``)."""
    nms_iou: float = 0.1
    """BEV NMS after refinement. Ours (cars do not overlap in BEV)."""

    def __post_init__(self) -> None:
        for n in ("grid_range", "cell", "roi_enlarge"):
            _pos(n, float(getattr(self, n)))
        for n in ("width", "head_stride", "rois_train", "rois_test", "roi_points", "min_radius"):
            v = getattr(self, n)
            if not isinstance(v, int) or v < 1:
                raise ValueError(f"{n}: expected an int >= 1, got {v!r}")
        cells = self.grid_range * 2 / self.cell
        if abs(cells - round(cells)) > 1e-6 or round(cells) % (4 * self.head_stride):
            raise ValueError(f"grid_range/cell: expected 2*grid_range/cell a multiple of {4 * self.head_stride}, got {cells}")
        if not (self.z_range[0] < self.z_range[1]):
            raise ValueError(f"z_range: expected low < high, got {self.z_range!r}")
        for n in ("fg_iou", "nms_iou"):
            if not 0 < getattr(self, n) <= 1:
                raise ValueError(f"{n}: expected a value in (0, 1], got {getattr(self, n)!r}")

    @property
    def grid_size(self) -> int:
        """Pillar cells per side."""
        return int(round(self.grid_range * 2 / self.cell))

    @property
    def head_size(self) -> int:
        """Heat-map cells per side."""
        return self.grid_size // self.head_stride

    @property
    def head_cell(self) -> float:
        """Heat-map cell size (m)."""
        return self.cell * self.head_stride


@dataclass(frozen=True)
class RunConfig:
    """One ablation run (one source -> target transfer, all arms, all seeds)."""

    detector: DetectorConfig = field(default_factory=DetectorConfig)
    n_source_train: int = 100
    """Labelled source scans (also the Object Memory's instances). Sized by the time budget."""
    n_source_test: int = 20
    """Held-out source scans: a sanity check that the detector learns its own domain."""
    n_target_train: int = 100
    """Unlabelled target scans used for self-training (and, with GT, for the ceiling)."""
    n_target_test: int = 50
    """Held-out target scans with GT: every reported AP / recall."""
    source_epochs: int = 15
    """Source-only training epochs. Sized by the time budget (12 epochs of 80 scans reach
    AP_BEV@0.5 64 on held-out vehicle scans, measured)."""
    st_epochs: int = 6
    """Epochs of each self-training arm (and the target-supervised ceiling)."""
    refresh_epochs: Tuple[int, ...] = (0, 3)
    """Epochs (0-based) at whose start the pseudo labels are refreshed by the current model —
    two refreshes, as the paper's Vehicle->Drone run (method.md §5)."""
    pseudo_threshold: float = 0.5
    """The ``plain`` arm (issue 7's loop): teacher predictions with score >= this become pseudo
    labels, everything else is background (ST3D's ``SCORE_THRESH`` is 0.6 for its IoU-scored
    PV-RCNN; ours is a heat-map x quality score, see model.py)."""
    st3d: ST3DConfig = field(default_factory=ST3DConfig)
    """The ST3D arms' ignore band, memory ensemble and refresh schedule (experiments/selftrain/st3d.py;
    defaults from ST3D's Waymo -> KITTI configs)."""
    batch_size: int = 4
    lr: float = 2e-3
    """AdamW learning rate of source training (cosine decay to 10 % per run). Ours."""
    st_lr: float = 1e-3
    """Learning rate of the self-training arms and the ceiling (ST3D fine-tunes at a lower rate)."""
    weight_decay: float = 1e-4
    rotation: float = 0.785
    """Global rotation augmentation, uniform in +-rotation rad (+-45 deg), plus a random y-flip."""
    seeds: Tuple[int, ...] = (0, 1, 2)
    """Training seeds (initialisation, data order, augmentation); the scenes are the same."""
    scene_seed: int = 0
    """Scene seeds: source train from ``scene_seed``, source test +10**5, target train +2*10**5,
    target test +3*10**5 — disjoint sets."""
    eval_score_threshold: float = 0.05
    """Detections below this score are dropped before AP (they cannot change R40 AP much and
    cost matching time)."""
    recall_score_threshold: float = 0.3
    """Score threshold of the recall-by-support table (a deployed-detector operating point). Ours."""
    source_val_every: int = 0
    """Evaluate the source model on the held-out *source* scans every this many epochs (and at the
    last) and keep the epoch with the best AP_3D@0.7 — early stopping on source labels, the
    convergence curve in the JSON (issue 22, D-22.10). 0: off, the last epoch (issues 7 / 14)."""
    min_test_gt_per_bin: int = 0
    """Add target-test scenes (10 at a time, up to ``max_target_test``) until every point-support
    bin of the recall table holds at least this many GT cars (issue 22: 100). 0: exactly
    ``n_target_test`` scenes."""
    max_target_test: int = 400
    """Cap of the target-test scenes when ``min_test_gt_per_bin`` is on."""

    def __post_init__(self) -> None:
        if not isinstance(self.detector, DetectorConfig):
            raise TypeError(f"detector: expected a DetectorConfig, got {type(self.detector).__name__}")
        if not isinstance(self.st3d, ST3DConfig):
            raise TypeError(f"st3d: expected an ST3DConfig, got {type(self.st3d).__name__}")
        for n in ("n_source_train", "n_target_train", "n_target_test", "source_epochs", "st_epochs", "batch_size"):
            v = getattr(self, n)
            if not isinstance(v, int) or v < 1:
                raise ValueError(f"{n}: expected an int >= 1, got {v!r}")
        for n in ("source_val_every", "min_test_gt_per_bin"):
            v = getattr(self, n)
            if not isinstance(v, int) or isinstance(v, bool) or v < 0:
                raise ValueError(f"{n}: expected an int >= 0, got {v!r}")
        if not isinstance(self.max_target_test, int) or self.max_target_test < self.n_target_test:
            raise ValueError(f"max_target_test: expected an int >= n_target_test ({self.n_target_test}), "
                             f"got {self.max_target_test!r}")
        if not isinstance(self.n_source_test, int) or self.n_source_test < 0:
            raise ValueError(f"n_source_test: expected an int >= 0, got {self.n_source_test!r}")
        object.__setattr__(self, "refresh_epochs", tuple(int(e) for e in self.refresh_epochs))
        if not self.refresh_epochs or self.refresh_epochs[0] != 0 or any(
                not 0 <= e < self.st_epochs for e in self.refresh_epochs) or sorted(set(self.refresh_epochs)) != list(
                self.refresh_epochs):
            raise ValueError(f"refresh_epochs: expected increasing epochs in [0, {self.st_epochs}) starting at 0, "
                             f"got {self.refresh_epochs!r}")
        object.__setattr__(self, "seeds", tuple(int(s) for s in self.seeds))
        if not self.seeds:
            raise ValueError("seeds: expected at least one seed")
        for n in ("pseudo_threshold", "eval_score_threshold", "recall_score_threshold"):
            if not 0 <= getattr(self, n) <= 1:
                raise ValueError(f"{n}: expected a value in [0, 1], got {getattr(self, n)!r}")
        for n in ("lr", "st_lr"):
            _pos(n, getattr(self, n))
        _pos("weight_decay", self.weight_decay, allow_zero=True)
        _pos("rotation", self.rotation, allow_zero=True)

    def replace(self, **changes) -> "RunConfig":
        return dataclasses.replace(self, **changes)


def default_config() -> RunConfig:
    """The measured run (docs/selftrain_results.md gives its wall time)."""
    return RunConfig()


def small_config() -> RunConfig:
    """``--small``: the whole loop in < 3 minutes on two cores; numbers are not meaningful."""
    return RunConfig(n_source_train=24, n_source_test=6, n_target_train=16, n_target_test=12, source_epochs=4,
                     st_epochs=2, refresh_epochs=(0, 1), seeds=(0, 1, 2), st3d=ST3DConfig(interval=1))


def tiny_config() -> RunConfig:
    """The test's size (< 60 s): one seed, the smallest loop that still exercises every step."""
    return RunConfig(n_source_train=6, n_source_test=1, n_target_train=4, n_target_test=3, source_epochs=1,
                     st_epochs=2, refresh_epochs=(0, 1), seeds=(0, 1), batch_size=2, st3d=ST3DConfig(interval=1))


SIZES = {"default": default_config, "small": small_config, "tiny": tiny_config}
