"""BEV registration of an accepted box, the verified gate's last step (private; re-exported by
:mod:`simfuse.gate._verify`; docs/decisions.md D-11.2, speed D-11.10)."""

from __future__ import annotations

import functools
import math
from typing import Tuple

import numpy as np

from ..simulation import replacement_dims

__all__ = ["register_bev", "register_bev_naive", "footprint_dims"]

_STEP, _CAP, _LAMBDA, _COARSE, _FINE = 0.1, 0.5, 0.3, 0.2, 0.05


def footprint_dims(source: np.ndarray, pseudo: np.ndarray, footprint: str) -> np.ndarray:
    """The box size :func:`register_bev` fits in: the replacement box's size for ``footprint``
    (a ``SimulationConfig.box_dims`` value), :func:`simfuse.simulation.replacement_dims` — the label's
    size, so that the score's in-footprint term holds the box on the object (D-11.16).

    source: (3,) float — the retrieved source box's (dx, dy, dz); pseudo: (3,) float — the pseudo
    box's; footprint: ``"source"``, ``"mean"`` or ``"pseudo"``. Returns (3,) float64, a new array.
    """
    if footprint not in ("source", "mean", "pseudo"):
        raise ValueError(f"footprint: expected 'source', 'mean' or 'pseudo', got {footprint!r}")
    return replacement_dims(source, pseudo, footprint)


def _grid(posed: np.ndarray, dims: np.ndarray, search: float):
    half = np.array([dims[0] / 2 + search + _CAP, dims[1] / 2 + search + _CAP])
    n = (np.ceil(2 * half / _STEP).astype(np.int64) + 1)
    ix = np.clip(np.round((posed[:, 0] + half[0]) / _STEP).astype(np.int64), 0, n[0] - 1)
    iy = np.clip(np.round((posed[:, 1] + half[1]) / _STEP).astype(np.int64), 0, n[1] - 1)
    return half, n, ix, iy


@functools.lru_cache(maxsize=16)
def _shift_grids(search: float) -> Tuple[np.ndarray, np.ndarray]:
    g = np.arange(-search, search + 1e-9, _COARSE)
    coarse = np.stack(np.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 2)
    f = np.arange(-2, 3) * _FINE
    fine = np.stack(np.meshgrid(f, f, indexing="ij"), -1).reshape(-1, 2)
    return coarse, fine


def _shifts(search: float) -> Tuple[np.ndarray, np.ndarray]:
    """The coarse and fine shift grids for ``search``. Built once per value (a refresh asks for
    the same grids for every accepted box; meshgrid and stack cost more than the kernel's small
    cases) and handed out as copies: a shared read-only array would make numba compile the
    kernel a second time, and a shared writable one could be changed by a caller."""
    coarse, fine = _shift_grids(float(search))
    return coarse.copy(), fine.copy()


def _scores(region: np.ndarray, dist: np.ndarray, half: np.ndarray, n: np.ndarray, dims: np.ndarray,
            shifts: np.ndarray) -> np.ndarray:
    qx = region[None, :, 0] - shifts[:, :1]
    qy = region[None, :, 1] - shifts[:, 1:]
    inside = (np.abs(qx) <= dims[0] / 2) & (np.abs(qy) <= dims[1] / 2)
    jx = np.clip(np.round((qx + half[0]) / _STEP).astype(np.int64), 0, n[0] - 1)
    jy = np.clip(np.round((qy + half[1]) / _STEP).astype(np.int64), 0, n[1] - 1)
    dv = np.minimum(dist[jx, jy], _CAP)
    cnt = inside.sum(axis=1)
    mean = np.where(cnt > 0, (dv * inside).sum(axis=1) / np.maximum(cnt, 1), np.inf)
    return mean - _LAMBDA * cnt / max(region.shape[0], 1)


def register_bev(region: np.ndarray, posed: np.ndarray, dims: np.ndarray, search: float) -> Tuple[float, float]:
    """BEV translation ``(tx, ty)`` (metres, in the box frame) of the posed source that best fits
    the observed non-ground points around the box.

    region: (R, 3) float — observed non-ground points around the pseudo box, in its frame
    posed: (P, 3) float — the posed source points in the same frame (:func:`pose_in_box_frame`)
    dims: (3,) float — the footprint box size (:func:`footprint_dims`: the source's, or the
    replacement box's when it differs)
    search: translations within ``+-search`` on both axes are tried

    The score of a shift t, minimised: the mean BEV distance (on a 0.1 m grid, capped at 0.5 m)
    from the region points inside the shifted footprint to the nearest posed point, minus 0.3 x
    the fraction of region points the shifted footprint holds (so that the box does not slide off
    the object). A coarse grid (0.2 m) then a fine one (0.05 m) around its best; ties to the
    first shift in grid order; (0, 0) when there is nothing to register.
    A numba kernel scores the shifts; :func:`register_bev_naive` (one shift at a time) is the
    reference, and :func:`_register_bev_numpy` (the vectorised numpy code it replaced) gives the
    same shift bit for bit.
    """
    if region.shape[0] == 0 or posed.shape[0] == 0:
        return 0.0, 0.0
    from ._verify_kernels import _register_scores_kernel

    dims = np.asarray(dims, np.float64)
    half, n, ix, iy = _grid(posed, dims, search)
    occ = np.zeros((int(n[0]), int(n[1])), bool)
    occ[ix, iy] = True
    dist = np.full(occ.shape, -1.0)
    rx = np.ascontiguousarray(region[:, 0], np.float64)
    ry = np.ascontiguousarray(region[:, 1], np.float64)
    coarse, fine = _shifts(search)
    sc = _register_scores_kernel(rx, ry, occ, half, int(n[0]), int(n[1]), dims, coarse, _STEP, _CAP, _LAMBDA, dist)
    if not np.isfinite(sc).any():
        return 0.0, 0.0
    cand = coarse[int(np.argmin(sc))] + fine
    sc2 = _register_scores_kernel(rx, ry, occ, half, int(n[0]), int(n[1]), dims, np.ascontiguousarray(cand),
                                  _STEP, _CAP, _LAMBDA, dist)
    k = int(np.argmin(sc2))
    return float(cand[k, 0]), float(cand[k, 1])


def _register_bev_numpy(region: np.ndarray, posed: np.ndarray, dims: np.ndarray, search: float) -> Tuple[float, float]:
    """:func:`register_bev` in numpy (scipy's distance transform; the code before the kernel)."""
    if region.shape[0] == 0 or posed.shape[0] == 0:
        return 0.0, 0.0
    from scipy import ndimage

    dims = np.asarray(dims, np.float64)
    half, n, ix, iy = _grid(posed, dims, search)
    free = np.ones((int(n[0]), int(n[1])), bool)
    free[ix, iy] = False
    dist = ndimage.distance_transform_edt(free) * _STEP
    coarse, fine = _shifts(search)
    sc = _scores(region, dist, half, n, dims, coarse)
    if not np.isfinite(sc).any():
        return 0.0, 0.0
    best = coarse[int(np.argmin(sc))]
    cand = best + fine
    sc2 = _scores(region, dist, half, n, dims, cand)
    k = int(np.argmin(sc2))
    return float(cand[k, 0]), float(cand[k, 1])


def register_bev_naive(region: np.ndarray, posed: np.ndarray, dims: np.ndarray, search: float) -> Tuple[float, float]:
    """Reference for :func:`register_bev`: the same score, one shift at a time, with the grid
    distances computed by brute force over the occupied cells."""
    if region.shape[0] == 0 or posed.shape[0] == 0:
        return 0.0, 0.0
    dims = np.asarray(dims, np.float64)
    half, n, ix, iy = _grid(posed, dims, search)
    occ = np.unique(np.stack([ix, iy], 1), axis=0).astype(np.float64)

    def score(t):
        vals, cnt = [], 0
        for p in region:
            qx, qy = p[0] - t[0], p[1] - t[1]
            if abs(qx) <= dims[0] / 2 and abs(qy) <= dims[1] / 2:
                cnt += 1
                jx = min(max(int(np.round((qx + half[0]) / _STEP)), 0), int(n[0]) - 1)
                jy = min(max(int(np.round((qy + half[1]) / _STEP)), 0), int(n[1]) - 1)
                d = math.sqrt(float(((occ - [jx, jy]) ** 2).sum(1).min())) * _STEP
                vals.append(min(d, _CAP))
        return (sum(vals) / cnt if cnt else math.inf) - _LAMBDA * cnt / region.shape[0]

    coarse, fine = _shifts(search)
    sc = [score(t) for t in coarse]
    if not any(math.isfinite(s) for s in sc):
        return 0.0, 0.0
    best = coarse[int(np.argmin(sc))]
    cand = best + fine
    k = int(np.argmin([score(t) for t in cand]))
    return float(cand[k, 0]), float(cand[k, 1])
