"""Data of the self-training benchmark: scans in RAM, pillar encoding, augmentation, heat-map targets.

- :class:`Sample` — one training scan: raw points, the boxes to learn (GT or pseudo labels), their
  per-object localisation weights, and optionally a :class:`simfuse.ScanEdit` that is applied at
  load time (:func:`load_points`), exactly as a disk-based loader would (``simfuse.apply_edit``).
- :func:`pillar_features` — (7, H, W) BEV features per 0.4 m pillar: log(1 + count), mean / max /
  min z, mean intensity, occupancy, z extent. A numba kernel with a plain-numpy reference
  (:func:`pillar_features_naive`).
- :func:`augment` — global rotation about z and a random mirror (y -> -y), points and boxes together.
- :func:`heatmap_targets` — CenterPoint-style Gaussian heat map and per-object regression slots.
"""

from __future__ import annotations

import math
from typing import NamedTuple, Optional, Tuple

import numba
import numpy as np

import simfuse

from .config import DetectorConfig

__all__ = ["Sample", "load_points", "ground_level", "pillar_features", "pillar_features_naive", "augment", "heatmap_targets",
           "Targets", "N_FEATURES", "REG_DIM", "encode_slots"]

N_FEATURES = 7
"""Channels of :func:`pillar_features`."""
REG_DIM = 8
"""Regression code per object slot: offset x, offset y, z, log dx, log dy, log dz, sin 2yaw, cos 2yaw
(yaw modulo pi: a box and its 180-degree turn are the same box for every IoU and so for AP)."""


class Sample(NamedTuple):
    """One training scan.

    points: (N, 4) float32 — the raw scan (sensor frame), never modified
    boxes: (M, 7) float64 — boxes to learn (GT, pseudo labels, or repaired pseudo labels)
    weights: (M,) float64 — per-object localisation weights (1 = plain; CMLR weights otherwise)
    edit: optional ScanEdit replayed on ``points`` at load time (Target Simulation)
    frame_id: the scene's id
    ignored: optional (M,) bool — ST3D ignore boxes (score inside the ignore band): the dense head
        learns them neither as objects nor as background; the second stage does not match RoIs to
        them (experiments/selftrain/st3d.py). None = no box ignored.
    """

    points: np.ndarray
    boxes: np.ndarray
    weights: np.ndarray
    edit: Optional[simfuse.ScanEdit]
    frame_id: str
    ignored: Optional[np.ndarray] = None


def load_points(sample: Sample) -> np.ndarray:
    """The scan as the detector sees it: the raw points, with the sample's edit applied (Eq. 6)."""
    if sample.edit is None:
        return sample.points
    return simfuse.apply_edit(sample.points, sample.edit)


def ground_level(points: np.ndarray, cfg: DetectorConfig) -> float:
    """Per-scan ground height estimate: the ``cfg.ground_quantile`` quantile of z of the points
    within ``cfg.ground_radius`` m (BEV) of the sensor — the ground dominates the low points of every
    preset. 0.0 when ``cfg.ground_align`` is off (or the scan has no such points)."""
    if not cfg.ground_align:
        return 0.0
    p = points[np.hypot(points[:, 0], points[:, 1]) < cfg.ground_radius]
    return float(np.quantile(p[:, 2], cfg.ground_quantile)) if p.shape[0] else 0.0


# ---------------------------------------------------------------------------------------------
@numba.njit(cache=True)
def _pillar_kernel(points, grid_range, cell, z_lo, z_hi, size):  # pragma: no cover - numba
    n = np.zeros((size, size), np.float32)
    zs = np.zeros((size, size), np.float32)
    ins = np.zeros((size, size), np.float32)
    zmax = np.full((size, size), -np.inf, np.float32)
    zmin = np.full((size, size), np.inf, np.float32)
    for i in range(points.shape[0]):
        x, y, z = points[i, 0], points[i, 1], points[i, 2]
        if not (z >= z_lo and z < z_hi):
            continue
        ix = int(math.floor((x + grid_range) / cell))
        iy = int(math.floor((y + grid_range) / cell))
        if ix < 0 or iy < 0 or ix >= size or iy >= size:
            continue
        n[iy, ix] += 1.0
        zs[iy, ix] += z
        ins[iy, ix] += points[i, 3]
        if z > zmax[iy, ix]:
            zmax[iy, ix] = z
        if z < zmin[iy, ix]:
            zmin[iy, ix] = z
    out = np.zeros((7, size, size), np.float32)
    for iy in range(size):
        for ix in range(size):
            c = n[iy, ix]
            if c > 0:
                out[0, iy, ix] = math.log1p(c)
                out[1, iy, ix] = zs[iy, ix] / c
                out[2, iy, ix] = zmax[iy, ix]
                out[3, iy, ix] = zmin[iy, ix]
                out[4, iy, ix] = ins[iy, ix] / c
                out[5, iy, ix] = 1.0
                out[6, iy, ix] = zmax[iy, ix] - zmin[iy, ix]
    return out


def pillar_features(points: np.ndarray, cfg: DetectorConfig) -> np.ndarray:
    """BEV pillar features.

    points: (N, 4) float32 — xyz (sensor frame, m), intensity
    returns (7, H, W) float32, row = y cell, column = x cell, cell (0, 0) at (-grid_range, -grid_range);
    channels: log(1+count), mean z, max z, min z, mean intensity, occupied, max z - min z (0 where empty).
    """
    pts = np.ascontiguousarray(points[:, :4], dtype=np.float32)
    return _pillar_kernel(pts, np.float32(cfg.grid_range), np.float32(cfg.cell), np.float32(cfg.z_range[0]),
                          np.float32(cfg.z_range[1]), cfg.grid_size)


def pillar_features_naive(points: np.ndarray, cfg: DetectorConfig) -> np.ndarray:
    """Plain-numpy reference of :func:`pillar_features`."""
    s = cfg.grid_size
    p = np.asarray(points, np.float32)
    ok = (p[:, 2] >= cfg.z_range[0]) & (p[:, 2] < cfg.z_range[1])
    ix = np.floor((p[:, 0] + np.float32(cfg.grid_range)) / np.float32(cfg.cell)).astype(np.int64)
    iy = np.floor((p[:, 1] + np.float32(cfg.grid_range)) / np.float32(cfg.cell)).astype(np.int64)
    ok &= (ix >= 0) & (iy >= 0) & (ix < s) & (iy < s)
    out = np.zeros((7, s, s), np.float32)
    for (y, x) in set(zip(iy[ok].tolist(), ix[ok].tolist())):
        z = p[ok & (iy == y) & (ix == x), 2]
        it = p[ok & (iy == y) & (ix == x), 3]
        out[:, y, x] = [np.log1p(z.size), z.mean(), z.max(), z.min(), it.mean(), 1.0, z.max() - z.min()]
    return out


# ---------------------------------------------------------------------------------------------
def augment(points: np.ndarray, boxes: np.ndarray, rng: np.random.Generator, rotation: float) -> Tuple[np.ndarray, np.ndarray]:
    """Global rotation about z by U(-rotation, rotation) and, with probability 1/2, mirror y -> -y.

    points: (N, 4) float32; boxes: (M, 7) float64. Returns new arrays (inputs untouched).
    """
    a = float(rng.uniform(-rotation, rotation)) if rotation > 0 else 0.0
    flip = bool(rng.random() < 0.5)
    p = np.array(points, np.float32, copy=True)
    b = np.array(boxes, np.float64, copy=True)
    if flip:
        p[:, 1] = -p[:, 1]
        b[:, 1] = -b[:, 1]
        b[:, 6] = -b[:, 6]
    if a:
        c, s = math.cos(a), math.sin(a)
        x, y = p[:, 0].copy(), p[:, 1].copy()
        p[:, 0] = c * x - s * y
        p[:, 1] = s * x + c * y
        bx, by = b[:, 0].copy(), b[:, 1].copy()
        b[:, 0] = c * bx - s * by
        b[:, 1] = s * bx + c * by
        b[:, 6] = b[:, 6] + a
    b[:, 6] = np.arctan2(np.sin(b[:, 6]), np.cos(b[:, 6]))
    return p, b


# ---------------------------------------------------------------------------------------------
class Targets(NamedTuple):
    """Dense-head targets of one scan with M objects.

    heat: (H, W) float32 — Gaussian heat map (1 at each object's centre cell)
    index: (M,) int64 — flat heat-map index of each object's centre cell
    reg: (M, 8) float32 — regression code (``REG_DIM``)
    valid: (M,) bool — centre inside the grid and not an ignored box (regressed by the dense head)
    care: (H, W) float32 — 1 where the heat-map loss counts, 0 inside ignored boxes' windows
    """

    heat: np.ndarray
    index: np.ndarray
    reg: np.ndarray
    valid: np.ndarray
    care: np.ndarray


def _gaussian_radius(h: float, w: float, min_overlap: float = 0.1) -> float:
    """Largest centre displacement (cells) that keeps IoU >= min_overlap for an h x w box — the
    three-case bound of CornerNet, as CenterPoint uses it."""
    a1, b1, c1 = 1.0, h + w, w * h * (1 - min_overlap) / (1 + min_overlap)
    r1 = (b1 + math.sqrt(b1 ** 2 - 4 * a1 * c1)) / 2
    a2, b2, c2 = 4.0, 2 * (h + w), (1 - min_overlap) * w * h
    r2 = (b2 + math.sqrt(b2 ** 2 - 4 * a2 * c2)) / 2
    a3, b3, c3 = 4 * min_overlap, -2 * min_overlap * (h + w), (min_overlap - 1) * w * h
    r3 = (b3 + math.sqrt(b3 ** 2 - 4 * a3 * c3)) / 2
    return min(r1, r2, r3)


def encode_slots(boxes: np.ndarray, cfg: DetectorConfig) -> Tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Centre cells and regression codes of boxes (M, 7): (ix, iy, reg (M, 8), valid (M,))."""
    hc = cfg.head_cell
    fx = (boxes[:, 0] + cfg.grid_range) / hc
    fy = (boxes[:, 1] + cfg.grid_range) / hc
    ix, iy = np.floor(fx).astype(np.int64), np.floor(fy).astype(np.int64)
    valid = (ix >= 0) & (iy >= 0) & (ix < cfg.head_size) & (iy < cfg.head_size)
    reg = np.stack([fx - ix, fy - iy, boxes[:, 2], np.log(np.maximum(boxes[:, 3], 1e-3)),
                    np.log(np.maximum(boxes[:, 4], 1e-3)), np.log(np.maximum(boxes[:, 5], 1e-3)),
                    np.sin(2 * boxes[:, 6]), np.cos(2 * boxes[:, 6])], axis=1).astype(np.float32)
    return ix, iy, reg.reshape(-1, REG_DIM), valid


def heatmap_targets(boxes: np.ndarray, cfg: DetectorConfig, ignored: Optional[np.ndarray] = None) -> Targets:
    """CenterPoint targets: a Gaussian per box (radius from its BEV size in heat-map cells,
    ``sigma = (2r + 1) / 6``), peak 1 at the centre cell; regression code at that cell.

    ignored: optional (M,) bool — ignore boxes (ST3D's ignore band): no Gaussian and no regression
    slot; the ``(2r + 1)^2`` window a Gaussian would have covered gets ``care = 0`` (no heat-map
    loss, as ST3D's anchor assigner gives an ignore box's anchors label -1), except the centre
    cells of real objects, which stay positives."""
    s = cfg.head_size
    heat = np.zeros((s, s), np.float32)
    care = np.ones((s, s), np.float32)
    ix, iy, reg, valid = encode_slots(boxes, cfg)
    ign = np.zeros(boxes.shape[0], bool) if ignored is None else np.asarray(ignored, bool).reshape(-1)
    if ign.shape[0] != boxes.shape[0]:
        raise ValueError(f"ignored: expected ({boxes.shape[0]},) bool, got {ign.shape}")
    for j in np.nonzero(valid)[0]:
        r = max(cfg.min_radius, int(_gaussian_radius(boxes[j, 3] / cfg.head_cell, boxes[j, 4] / cfg.head_cell)))
        x0, y0 = int(ix[j]), int(iy[j])
        xs = np.arange(max(0, x0 - r), min(s, x0 + r + 1))
        ys = np.arange(max(0, y0 - r), min(s, y0 + r + 1))
        if ign[j]:
            care[ys[0]:ys[-1] + 1, xs[0]:xs[-1] + 1] = 0.0
            continue
        sigma = (2 * r + 1) / 6.0
        g = np.exp(-((xs[None, :] - x0) ** 2 + (ys[:, None] - y0) ** 2) / (2 * sigma ** 2)).astype(np.float32)
        sub = heat[ys[0]:ys[-1] + 1, xs[0]:xs[-1] + 1]
        np.maximum(sub, g, out=sub)
    care[heat == 1.0] = 1.0
    valid = valid & ~ign
    index = np.where(valid, iy * s + ix, 0).astype(np.int64)
    return Targets(heat, index, reg, valid, care)
