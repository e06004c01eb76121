"""Rays of a LiDAR scan and where they meet a posed point surface (private foundation; used by
:mod:`simfuse.simulation._resample` (faithful resampling) and :mod:`simfuse.gate._verify`
(free-space verification)). Angles follow docs/method.md §1.

The searches run as numba kernels (:mod:`simfuse._rays_kernels`); each has its numpy/scipy
reference beside it (``*_naive``, the code they replaced), and the two agree exactly (tests;
docs/decisions.md D-11.10)."""

from __future__ import annotations

from typing import NamedTuple, Optional, Tuple

import numpy as np

from ._median import median

__all__ = ["ScanRays", "scan_rays", "scan_rays_indexed", "scan_rays_naive", "slab", "rays_in_box", "rays_in_box_naive",
           "surface_tolerance", "surface_tolerance_naive", "surface_depth", "surface_depth_naive"]


class ScanRays(NamedTuple):
    """The rays of one scan (:func:`scan_rays`), sorted by azimuth. R rays.

    >>> r = ScanRays(np.array([[1.0, 0, 0]]), np.array([5.0]), np.array([0.0]), np.array([True]), np.zeros(3))
    >>> r.ranges.tolist(), r.occluder.tolist()
    ([5.0], [True])
    """

    dirs: np.ndarray
    """(R, 3) float64 — unit directions from the origin."""
    ranges: np.ndarray
    """(R,) float64 — distance of each return."""
    azimuth: np.ndarray
    """(R,) float64 — ``atan2(y, x)`` of each direction, ascending."""
    occluder: np.ndarray
    """(R,) bool — the return stays in the scan after the edit (it can hide inserted points)."""
    origin: np.ndarray
    """(3,) float64 — the sensor position."""


def scan_rays(points: np.ndarray, origin: np.ndarray, occluder: Optional[np.ndarray] = None) -> ScanRays:
    """The rays of a scan. points: (N, 3+C) float; origin: (3,) float; occluder: optional (N,) bool
    (default all True). Returns with zero-range points dropped.

    >>> r = scan_rays(np.float32([[0, 2, 0], [3, 0, 0]]), np.zeros(3))
    >>> r.ranges.tolist(), r.azimuth.round(4).tolist()
    ([3.0, 2.0], [0.0, 1.5708])
    """
    rays, src = scan_rays_indexed(points, origin)
    if occluder is None:
        return rays
    return rays._replace(occluder=np.asarray(occluder, bool)[src])


def scan_rays_indexed(points: np.ndarray, origin: np.ndarray) -> Tuple[ScanRays, np.ndarray]:
    """:func:`scan_rays` with every return an occluder, and ``src`` (R,) int64: the row of
    ``points`` each ray comes from, so that ``rays._replace(occluder=occluder[src])`` equals
    ``scan_rays(points, origin, occluder)`` without a second sort (one scan, two uses)."""
    from ._rays_kernels import _ray_gather_kernel, _ray_vectors_kernel

    o = np.ascontiguousarray(origin, np.float64)
    xyz = np.asarray(points)[:, :3]
    if xyz.dtype not in (np.float32, np.float64):
        xyz = xyz.astype(np.float64)
    v, rng = _ray_vectors_kernel(xyz, o)
    ok = np.nonzero(rng > 1e-9)[0]
    vk = v if ok.size == v.shape[0] else v[ok]  # no copy of the whole scan when every point is a ray
    az = np.arctan2(vk[:, 1], vk[:, 0])
    order = np.argsort(az, kind="stable")
    src = ok[order].astype(np.int64)
    dirs, ranges = _ray_gather_kernel(v, rng, src)
    return ScanRays(dirs, ranges, az[order], np.ones(order.size, bool), o), src


def scan_rays_naive(points: np.ndarray, origin: np.ndarray, occluder: Optional[np.ndarray] = None) -> ScanRays:
    """Reference for :func:`scan_rays`: numpy."""
    o = np.asarray(origin, np.float64)
    v = np.asarray(points, np.float64)[:, :3] - o
    rng = np.linalg.norm(v, axis=1)
    occ = np.ones(v.shape[0], bool) if occluder is None else np.asarray(occluder, bool)
    ok = rng > 1e-9
    v, rng, occ = v[ok], rng[ok], occ[ok]
    az = np.arctan2(v[:, 1], v[:, 0])
    order = np.argsort(az, kind="stable")
    return ScanRays(v[order] / rng[order, None], rng[order], az[order], occ[order], o)


def slab(dirs: np.ndarray, origin: np.ndarray, box: np.ndarray):
    """Entry/exit distances of rays through an oriented box; (hit (R,) bool, t_in (R,))."""
    t_in, t_out = slab_span(dirs, origin, box)
    return (t_out >= np.maximum(t_in, 0.0)), np.maximum(t_in, 0.0)


def slab_span(dirs: np.ndarray, origin: np.ndarray, box: np.ndarray):
    """(t_in (R,), t_out (R,)) float64: where each line ``origin + t * dir`` enters and leaves an
    oriented box (t_in > t_out: it misses; t_in may be negative: the origin is past the entry)."""
    c, s = np.cos(box[6]), np.sin(box[6])
    o = origin - box[:3]
    ol = np.array([c * o[0] + s * o[1], -s * o[0] + c * o[1], o[2]])
    dl = np.stack([c * dirs[:, 0] + s * dirs[:, 1], -s * dirs[:, 0] + c * dirs[:, 1], dirs[:, 2]], axis=1)
    half = np.asarray(box[3:6], np.float64) / 2.0
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (-half - ol) / dl
        t2 = (half - ol) / dl
    lo = np.where(np.isnan(t1), -np.inf, np.minimum(t1, t2))
    hi = np.where(np.isnan(t2), np.inf, np.maximum(t1, t2))
    # a zero direction component: inside the slab for all t, or never
    par = dl == 0
    inside = np.abs(ol) <= half
    lo = np.where(par, np.where(inside, -np.inf, np.inf), lo)
    hi = np.where(par, np.where(inside, np.inf, -np.inf), hi)
    return lo.max(axis=1), hi.min(axis=1)


def window(rays: ScanRays, box: np.ndarray) -> np.ndarray:
    """Indices of the rays whose azimuth lies within the box's azimuth extent (seen from the origin)."""
    hx, hy = box[3] / 2.0, box[4] / 2.0
    reach = np.hypot(hx, hy)
    if abs(box[0] - rays.origin[0]) <= reach and abs(box[1] - rays.origin[1]) <= reach:
        return np.arange(rays.azimuth.size)  # the origin is (nearly) inside the footprint
    c, s = np.cos(box[6]), np.sin(box[6])
    corners = np.array([[hx, hy], [hx, -hy], [-hx, hy], [-hx, -hy]])
    xy = box[:2] + corners @ np.array([[c, s], [-s, c]]) - rays.origin[:2]
    centre = np.arctan2(box[1] - rays.origin[1], box[0] - rays.origin[0])
    rel = np.mod(np.arctan2(xy[:, 1], xy[:, 0]) - centre + np.pi, 2 * np.pi) - np.pi
    lo, hi = centre + rel.min() - 1e-6, centre + rel.max() + 1e-6
    # the window and its two 2 pi images, searched in one call
    ends = rays.azimuth.searchsorted([lo, hi, lo - 2 * np.pi, hi - 2 * np.pi, lo + 2 * np.pi, hi + 2 * np.pi])
    out = [np.arange(ends[j], ends[j + 1]) for j in (0, 2, 4) if ends[j + 1] > ends[j]]
    return np.concatenate(out) if out else np.zeros(0, np.int64)


def surface_tolerance(xyz: np.ndarray, neighbours: int, lo: float, hi: float) -> float:
    """Median distance from a point to its ``neighbours``-th nearest neighbour, clipped to
    ``[lo, hi]`` (``lo`` for fewer than two points). xyz: (P, 3) float.
    :func:`surface_tolerance_naive` is the reference.

    Distances of ``3 hi`` or more are not computed exactly (the kernel stops searching there):
    the clipped median is the same, since a middle value that large, or a two-value average that
    includes one, is above ``hi`` either way.

    >>> grid = np.array([[x, y, 0.0] for x in range(5) for y in range(5)]) * 0.1  # a 0.1 m lattice
    >>> round(surface_tolerance(grid, 1, 0.05, 0.3), 6), round(surface_tolerance(grid, 8, 0.05, 0.3), 6)
    (0.1, 0.2)
    """
    if xyz.shape[0] < 2:
        return float(lo)
    from ._rays_kernels import _kth_distance_kernel

    k = min(int(neighbours) + 1, xyz.shape[0])
    d = _kth_distance_kernel(np.ascontiguousarray(np.asarray(xyz, np.float64)[:, :3]), k, 3.0 * float(hi))
    return float(min(max(median(d), lo), hi))  # np.clip of one value (lo <= hi), without its dispatch


def surface_tolerance_naive(xyz: np.ndarray, neighbours: int, lo: float, hi: float) -> float:
    """Reference for :func:`surface_tolerance`: scipy's cKDTree."""
    if xyz.shape[0] < 2:
        return float(lo)
    from scipy.spatial import cKDTree

    k = min(int(neighbours) + 1, xyz.shape[0])
    d = cKDTree(xyz).query(xyz, k=k)[0][:, -1]
    return float(np.clip(np.median(d), lo, hi))


def _box_frame_origin(origin: np.ndarray, box: np.ndarray):
    c, s = np.cos(box[6]), np.sin(box[6])
    o = origin - box[:3]
    return np.array([c * o[0] + s * o[1], -s * o[0] + c * o[1], o[2]]), c, s


def rays_in_box(rays: ScanRays, box: np.ndarray) -> np.ndarray:
    """Indices of the rays that cross the oriented ``box`` (any depth > 0).
    :func:`rays_in_box_naive` is the reference."""
    from ._rays_kernels import _slab_hit_kernel

    w = window(rays, box)
    if w.size == 0:
        return w
    ol, c, s = _box_frame_origin(rays.origin, box)
    hit = _slab_hit_kernel(rays.dirs, np.ascontiguousarray(w, np.int64), ol, float(c), float(s),
                           np.asarray(box[3:6], np.float64) / 2.0)
    return w[hit]


def rays_in_box_naive(rays: ScanRays, box: np.ndarray) -> np.ndarray:
    """Reference for :func:`rays_in_box`: :func:`slab` in numpy."""
    w = window(rays, box)
    hit, _ = slab(rays.dirs[w], rays.origin, box)
    return w[hit]


def _direction_search(points: np.ndarray, origin: np.ndarray, tol: float, k: int):
    pv = np.asarray(points, np.float64)[:, :3] - origin
    pr = np.sqrt(np.add.reduce(pv * pv, axis=1))  # np.linalg.norm(pv, axis=1)'s own steps, without its checks
    pd = pv / np.maximum(pr, 1e-9)[:, None]
    kq = min(int(k), points.shape[0])
    ang = np.arcsin(min(1.0, tol / max(float(pr.min()), tol)))
    bound = 2.0 * np.sin(min(np.pi / 2, ang) / 2.0) * 1.0001 + 1e-12
    return pv, pd, kq, float(bound)


def surface_depth(points: np.ndarray, dirs: np.ndarray, origin: np.ndarray, tol: float,
                  k: int = 16) -> Tuple[np.ndarray, np.ndarray]:
    """For each ray, the depth of the nearest (along the ray) point within perpendicular distance
    ``tol`` of it, and that point's index; ``inf`` / ``-1`` where none. Candidates per ray are the
    ``k`` points closest to it in direction (a cap for speed). :func:`surface_depth_naive` is the
    reference (equal-distance ties at the ``k``-th candidate may be broken differently).

    points: (P, 3) float; dirs: (R, 3) float unit; origin: (3,) float.
    """
    r = dirs.shape[0]
    if r == 0 or points.shape[0] == 0:
        return np.full(r, np.inf), np.full(r, -1, np.int64)
    from ._rays_kernels import _surface_depth_kernel

    pv, pd, kq, bound = _direction_search(points, origin, tol, k)
    return _surface_depth_kernel(np.ascontiguousarray(pv), np.ascontiguousarray(pd),
                                 np.ascontiguousarray(dirs, np.float64), float(tol), bound, kq)


def surface_depth_naive(points: np.ndarray, dirs: np.ndarray, origin: np.ndarray, tol: float,
                        k: int = 16) -> Tuple[np.ndarray, np.ndarray]:
    """Reference for :func:`surface_depth`: scipy's cKDTree over the directions, numpy after."""
    r = dirs.shape[0]
    if r == 0 or points.shape[0] == 0:
        return np.full(r, np.inf), np.full(r, -1, np.int64)
    from scipy.spatial import cKDTree

    pv, pd, kq, bound = _direction_search(points, origin, tol, k)
    dd, jj = cKDTree(pd).query(dirs, k=kq, distance_upper_bound=bound)
    dd, jj = dd.reshape(r, kq), jj.reshape(r, kq)
    valid = np.isfinite(dd)
    jc = np.where(valid, jj, 0)
    proj = np.einsum("rkc,rc->rk", pv[jc], dirs)
    perp2 = np.einsum("rkc,rkc->rk", pv[jc], pv[jc]) - proj ** 2
    valid &= (perp2 <= tol * tol) & (proj > 0)
    depth = np.where(valid, proj, np.inf)
    best = np.argmin(depth, axis=1)
    t = depth[np.arange(r), best]
    j = np.where(np.isfinite(t), jc[np.arange(r), best], -1)
    return t, j.astype(np.int64)
