"""Ray casting against a flat ground plane and a set of primitives (oriented boxes, ellipsoids).

The kernel behind :func:`simfuse.synthetic.generate_scene`; see docs/synthetic_world.md.

A *primitive* is one row of ``prims: (P, 8) float64`` —
``[x, y, z, a, b, c, yaw, kind]``: centre in metres (sensor frame), then for ``kind == 0``
(:data:`BOX`) the full sizes ``dx, dy, dz`` of an upright box rotated by ``yaw`` about +z
(docs/method.md §1), for ``kind == 1`` (:data:`ELLIPSOID`) the semi-axes along the yawed local x, y, z.
The ground is the plane ``z = ground_z`` (facing up). Rays start at the origin ``(0, 0, 0)``.

Every ray is independent, so the parallel kernel is bit-identical to a 1-thread run and to
:func:`cast_rays_naive` (same float64 formulas, same tie rule: the first primitive index that
reaches the smallest distance wins, the ground wins ties against primitives).
"""

from __future__ import annotations

from typing import NamedTuple

import numba
import numpy as np

from .._validation import check_array, check_positive

__all__ = ["BOX", "ELLIPSOID", "GROUND", "MISS", "RayHits", "cast_rays", "cast_rays_naive"]

BOX = 0
"""``kind`` code of an oriented box primitive."""
ELLIPSOID = 1
"""``kind`` code of an ellipsoid primitive."""
GROUND = -1
"""``hit`` code of a ray that hit the ground plane."""
MISS = -2
"""``hit`` code of a ray that hit nothing within ``max_range``."""

_NBINS = 720  # azimuth bins of the culling grid (0.5 deg)
_EPS = 1e-12


class RayHits(NamedTuple):
    """Result of :func:`cast_rays`.

    t: (R,) float64 — distance along each (unit) ray to its nearest hit, ``inf`` for a miss
    hit: (R,) int64 — index of the primitive hit, :data:`GROUND` (-1) or :data:`MISS` (-2)
    cos_incidence: (R,) float64 — ``|cos|`` of the angle between ray and surface normal, 0 for a miss

    >>> import numpy as np
    >>> h = RayHits(np.array([9.0, np.inf]), np.array([0, MISS]), np.array([1.0, 0.0]))
    >>> h.hit.tolist(), h.t.tolist()
    ([0, -2], [9.0, inf])
    """

    t: np.ndarray
    hit: np.ndarray
    cos_incidence: np.ndarray


# --------------------------------------------------------------------------------------------
# Per-primitive intersection (shared by the kernel and, through numba's pure-Python fallback of
# the same formulas, mirrored exactly in the naive reference below)


@numba.njit(cache=True)
def _intersect(p, dx, dy, dz, cy, sy):
    """Distance to primitive row ``p`` along unit ray ``d`` from the origin, and |cos|; (inf, 0)."""
    # local frame: rotate by -yaw about the primitive centre
    ox, oy, oz = -p[0], -p[1], -p[2]
    lox = ox * cy + oy * sy
    loy = -ox * sy + oy * cy
    loz = oz
    ldx = dx * cy + dy * sy
    ldy = -dx * sy + dy * cy
    ldz = dz
    if p[7] == 0.0:
        tnear = -np.inf
        tfar = np.inf
        cosn = 0.0
        for axis in range(3):
            if axis == 0:
                o, d, h = lox, ldx, 0.5 * p[3]
            elif axis == 1:
                o, d, h = loy, ldy, 0.5 * p[4]
            else:
                o, d, h = loz, ldz, 0.5 * p[5]
            if abs(d) < _EPS:
                if abs(o) > h:
                    return np.inf, 0.0
                continue
            t1 = (-h - o) / d
            t2 = (h - o) / d
            if t1 > t2:
                t1, t2 = t2, t1
            if t1 > tnear:
                tnear = t1
                cosn = abs(d)
            if t2 < tfar:
                tfar = t2
            if tnear > tfar:
                return np.inf, 0.0
        if tnear <= 0.0:  # origin inside the box or box behind the ray
            return np.inf, 0.0
        return tnear, cosn
    # ellipsoid
    ax, ay, az = p[3], p[4], p[5]
    sox, soy, soz = lox / ax, loy / ay, loz / az
    sdx, sdy, sdz = ldx / ax, ldy / ay, ldz / az
    qa = sdx * sdx + sdy * sdy + sdz * sdz
    qb = 2.0 * (sox * sdx + soy * sdy + soz * sdz)
    qc = sox * sox + soy * soy + soz * soz - 1.0
    disc = qb * qb - 4.0 * qa * qc
    if disc < 0.0 or qc <= 0.0:
        return np.inf, 0.0
    t = (-qb - np.sqrt(disc)) / (2.0 * qa)
    if t <= 0.0:
        return np.inf, 0.0
    hx = (lox + t * ldx) / (ax * ax)
    hy = (loy + t * ldy) / (ay * ay)
    hz = (loz + t * ldz) / (az * az)
    nn = np.sqrt(hx * hx + hy * hy + hz * hz)
    return t, abs(ldx * hx + ldy * hy + ldz * hz) / nn


@numba.njit(cache=True)
def _ground(dz, ground_z):
    """Distance to the ground plane ``z = ground_z < 0`` along unit ray with z-component dz."""
    if dz < -_EPS:
        return ground_z / dz, -dz
    return np.inf, 0.0


@numba.njit(cache=True)
def _azimuth_bins_kernel(prims):
    """CSR lists of the primitives whose bounding cylinder can meet a ray in each azimuth bin."""
    n = prims.shape[0]
    lo = np.empty(n, np.int64)
    hi = np.empty(n, np.int64)
    width = 2.0 * np.pi / _NBINS
    counts = np.zeros(_NBINS, np.int64)
    for i in range(n):
        if prims[i, 7] == 0.0:
            rad = 0.5 * np.hypot(prims[i, 3], prims[i, 4])
        else:
            rad = max(prims[i, 3], prims[i, 4])
        dist = np.hypot(prims[i, 0], prims[i, 1])
        if dist <= rad * 1.001 + 1e-6:
            lo[i] = 0
            hi[i] = _NBINS - 1
        else:
            half = np.arcsin(min(1.0, rad / dist)) + 1e-6
            centre = np.arctan2(prims[i, 1], prims[i, 0])
            lo[i] = np.int64(np.floor((centre - half + np.pi) / width))
            hi[i] = np.int64(np.floor((centre + half + np.pi) / width))
        for b in range(lo[i], hi[i] + 1):
            counts[b % _NBINS] += 1
    start = np.zeros(_NBINS + 1, np.int64)
    for b in range(_NBINS):
        start[b + 1] = start[b] + counts[b]
    fill = start[:-1].copy()
    items = np.empty(start[-1], np.int64)
    for i in range(n):  # ascending i inside every bin keeps the tie rule of the naive reference
        for b in range(lo[i], hi[i] + 1):
            bb = b % _NBINS
            items[fill[bb]] = i
            fill[bb] += 1
    return start, items


@numba.njit(cache=True)
def _cast_one(r, dirs, prims, cys, sys_, ground_z, max_range, start, items, t_out, hit_out, cos_out):
    width = 2.0 * np.pi / _NBINS
    dx, dy, dz = dirs[r, 0], dirs[r, 1], dirs[r, 2]
    best, cosb = _ground(dz, ground_z)
    hit = -1
    if best == np.inf:
        hit = -2
    b = np.int64(np.floor((np.arctan2(dy, dx) + np.pi) / width)) % _NBINS
    for k in range(start[b], start[b + 1]):
        i = items[k]
        t, c = _intersect(prims[i], dx, dy, dz, cys[i], sys_[i])
        if t < best:
            best = t
            cosb = c
            hit = i
    if best > max_range:
        t_out[r] = np.inf
        hit_out[r] = -2
        cos_out[r] = 0.0
    else:
        t_out[r] = best
        hit_out[r] = hit
        cos_out[r] = cosb


@numba.njit(cache=True, parallel=True)
def _cast_kernel(dirs, prims, ground_z, max_range, start, items):
    n = dirs.shape[0]
    t_out = np.empty(n, np.float64)
    hit_out = np.empty(n, np.int64)
    cos_out = np.empty(n, np.float64)
    cys = np.cos(prims[:, 6])
    sys_ = np.sin(prims[:, 6])
    for r in numba.prange(n):
        _cast_one(r, dirs, prims, cys, sys_, ground_z, max_range, start, items, t_out, hit_out, cos_out)
    return t_out, hit_out, cos_out


@numba.njit(cache=True, nogil=True)
def _cast_kernel_serial(dirs, prims, ground_z, max_range, start, items):
    """One-thread twin of :func:`_cast_kernel` that releases the GIL (for thread pools)."""
    n = dirs.shape[0]
    t_out = np.empty(n, np.float64)
    hit_out = np.empty(n, np.int64)
    cos_out = np.empty(n, np.float64)
    cys = np.cos(prims[:, 6])
    sys_ = np.sin(prims[:, 6])
    for r in range(n):
        _cast_one(r, dirs, prims, cys, sys_, ground_z, max_range, start, items, t_out, hit_out, cos_out)
    return t_out, hit_out, cos_out


def _check_inputs(dirs, prims, ground_z, max_range):
    dirs = check_array(dirs, "dirs", shape=(None, 3))
    prims = check_array(prims, "prims", shape=(None, 8))
    if prims.shape[0]:
        if np.any(prims[:, 3:6] <= 0):
            raise ValueError("prims: expected positive sizes / semi-axes in columns 3-5")
        if not np.all(np.isin(prims[:, 7], (BOX, ELLIPSOID))):
            raise ValueError(f"prims: column 7 (kind) must be {BOX} (box) or {ELLIPSOID} (ellipsoid)")
    norms = np.linalg.norm(dirs, axis=1)
    if dirs.shape[0] and np.max(np.abs(norms - 1.0)) > 1e-6:
        raise ValueError("dirs: expected unit vectors (norms within 1e-6 of 1)")
    g = float(ground_z)
    if not np.isfinite(g) or g >= 0:
        raise ValueError(f"ground_z: expected a finite value < 0 (sensor above the ground), got {ground_z!r}")
    return dirs, prims, g, check_positive(max_range, "max_range")


def cast_rays(dirs, prims, ground_z: float, max_range: float, *, parallel: bool = True) -> RayHits:
    """Nearest hit of every ray from the origin (numba, parallel over rays).

    dirs: (R, 3) float — unit ray directions in the sensor frame
    prims: (P, 8) float — primitives ``[x, y, z, a, b, c, yaw, kind]`` (module docstring)
    ground_z: z of the ground plane (< 0); max_range: hits farther than this are misses (m).
    parallel: False runs a one-thread kernel that releases the GIL, safe to call from several
        Python threads at once (numba's parallel kernels are not); results are identical.

    >>> import numpy as np
    >>> dirs = np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])  # at the box, down, into the void
    >>> prims = np.array([[10.0, 0, 0, 2, 2, 2, 0, BOX]])
    >>> h = cast_rays(dirs, prims, -1.8, 100.0)
    >>> h.t.tolist(), h.hit.tolist(), h.cos_incidence.tolist()
    ([9.0, 1.8, inf], [0, -1, -2], [1.0, 1.0, 0.0])
    """
    return _cast_checked_inputs(*_check_inputs(dirs, prims, ground_z, max_range), parallel)


def _cast_checked_inputs(dirs, prims, ground_z, max_range, parallel=True) -> RayHits:
    """:func:`cast_rays` without the input checks (for callers that built valid inputs)."""
    start, items = _azimuth_bins_kernel(prims)
    kernel = _cast_kernel if parallel else _cast_kernel_serial
    return RayHits(*kernel(dirs, prims, float(ground_z), float(max_range), start, items))


def cast_rays_naive(dirs, prims, ground_z: float, max_range: float) -> RayHits:
    """Obviously correct per-ray reference of :func:`cast_rays`: a Python loop over rays, numpy over
    primitives, no culling. Slow (use a few thousand rays).

    dirs: (R, 3) float — unit ray directions; prims: (P, 8) float — primitives (module docstring).

    >>> import numpy as np
    >>> dirs = np.array([[1.0, 0, 0], [0, 0.6, -0.8]])
    >>> prims = np.array([[10.0, 0, 0, 1.0, 1.0, 1.0, 0, ELLIPSOID]])  # a unit sphere
    >>> h = cast_rays_naive(dirs, prims, -1.8, 100.0)
    >>> h.t.round(6).tolist(), h.hit.tolist()
    ([9.0, 2.25], [0, -1])
    """
    dirs, prims, g, mr = _check_inputs(dirs, prims, ground_z, max_range)
    n = dirs.shape[0]
    t_out = np.full(n, np.inf)
    hit_out = np.full(n, MISS, dtype=np.int64)
    cos_out = np.zeros(n)
    cy, sy = np.cos(prims[:, 6]), np.sin(prims[:, 6])
    is_box = prims[:, 7] == BOX
    with np.errstate(divide="ignore", invalid="ignore"):
        for r in range(n):
            d = dirs[r]
            o = -prims[:, :3]
            lo = np.stack([o[:, 0] * cy + o[:, 1] * sy, -o[:, 0] * sy + o[:, 1] * cy, o[:, 2]], axis=1)
            ld = np.stack([d[0] * cy + d[1] * sy, -d[0] * sy + d[1] * cy, np.full_like(cy, d[2])], axis=1)
            # boxes: slab method
            h = 0.5 * prims[:, 3:6]
            par = np.abs(ld) < _EPS
            t1 = (-h - lo) / ld
            t2 = (h - lo) / ld
            tmin = np.where(par, -np.inf, np.minimum(t1, t2))
            tmax = np.where(par, np.inf, np.maximum(t1, t2))
            outside_par = np.any(par & (np.abs(lo) > h), axis=1)
            tnear = tmin.max(axis=1)
            tfar = tmax.min(axis=1)
            box_ok = is_box & ~outside_par & (tnear <= tfar) & (tnear > 0)
            axis = np.argmax(tmin, axis=1)
            box_cos = np.abs(ld[np.arange(len(axis)), axis])
            # ellipsoids
            ax = prims[:, 3:6]
            so, sd = lo / ax, ld / ax
            qa = np.sum(sd * sd, axis=1)
            qb = 2.0 * np.sum(so * sd, axis=1)
            qc = np.sum(so * so, axis=1) - 1.0
            disc = qb * qb - 4.0 * qa * qc
            te = (-qb - np.sqrt(np.maximum(disc, 0.0))) / (2.0 * qa)
            ell_ok = ~is_box & (disc >= 0) & (qc > 0) & (te > 0)
            hp = (lo + te[:, None] * ld) / (ax * ax)
            ell_cos = np.abs(np.sum(ld * hp, axis=1)) / np.linalg.norm(hp, axis=1)
            t = np.where(box_ok, tnear, np.where(ell_ok, te, np.inf))
            c = np.where(box_ok, box_cos, np.where(ell_ok, ell_cos, 0.0))
            best, cosb, hit = np.inf, 0.0, MISS
            if d[2] < -_EPS:
                best, cosb, hit = g / d[2], -d[2], GROUND
            if t.size:
                i = int(np.argmin(t))
                if t[i] < best:
                    best, cosb, hit = t[i], c[i], i
            if best <= mr:
                t_out[r], hit_out[r], cos_out[r] = best, hit, cosb
    return RayHits(t_out, hit_out, cos_out)
