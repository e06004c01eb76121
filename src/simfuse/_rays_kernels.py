"""numba kernels behind :mod:`simfuse._rays` (private, pure; the numpy/scipy references are the
``*_naive`` functions there, and tests compare the two on seeded random and hand-made cases).

Every kernel reproduces its reference's floating-point arithmetic operation by operation (the
same sums in the same order, squared distances summed x, y, z as scipy's cKDTree does), so the
fast path gives the same answers, not merely close ones (issue 11 "Cost"; docs/decisions.md D-11.10).

Neighbour searches use a uniform grid: points sorted by cell (counting sort over a dense cell
array of at most ``_MAX_CELLS`` cells; the cell grows when the points' extent would need more).
"""

from __future__ import annotations

import math

import numba
import numpy as np

__all__ = []  # private kernels only

_MAX_CELLS = 1 << 15
_BRUTE = 192  # points: below this the k-th-neighbour search compares all pairs
_CHUNK = 128  # rows (points, rays) per task: the loops are serial (numba's parallel=True was 10-20x
# slower on this shared 2-core machine under load; measured, docs/decisions.md D-11.10)


@numba.njit(cache=True, nogil=True)
def _grid_build(x, h0):  # pragma: no cover - numba
    """Bucket the rows of ``x`` (P, 3) by cell of side >= ``h0``. Returns ``(lo, h, nx, ny, nz,
    start, order)``: cell ``(i, j, k)`` (linear ``(i * ny + j) * nz + k``) holds the points
    ``order[start[c]:start[c + 1]]``."""
    p = x.shape[0]
    lo = np.empty(3)
    hi = np.empty(3)
    for a in range(3):
        lo[a] = x[0, a]
        hi[a] = x[0, a]
    for i in range(1, p):
        for a in range(3):
            v = x[i, a]
            if v < lo[a]:
                lo[a] = v
            if v > hi[a]:
                hi[a] = v
    h = h0
    ext = max(hi[0] - lo[0], max(hi[1] - lo[1], hi[2] - lo[2]))
    if h < ext * 1e-5:  # keeps the cell counts below int64 overflow for any input
        h = ext * 1e-5
    while True:
        nx = int((hi[0] - lo[0]) / h) + 1
        ny = int((hi[1] - lo[1]) / h) + 1
        nz = int((hi[2] - lo[2]) / h) + 1
        if nx * ny * nz <= _MAX_CELLS:
            break
        h *= 2.0
    cell = np.empty(p, np.int64)
    count = np.zeros(nx * ny * nz + 1, np.int64)
    for i in range(p):
        ix = min(int((x[i, 0] - lo[0]) / h), nx - 1)
        iy = min(int((x[i, 1] - lo[1]) / h), ny - 1)
        iz = min(int((x[i, 2] - lo[2]) / h), nz - 1)
        c = (ix * ny + iy) * nz + iz
        cell[i] = c
        count[c + 1] += 1
    for c in range(nx * ny * nz):
        count[c + 1] += count[c]
    fill = count[:-1].copy()
    order = np.empty(p, np.int64)
    for i in range(p):
        order[fill[cell[i]]] = i
        fill[cell[i]] += 1
    return lo, h, nx, ny, nz, count, order


@numba.njit(cache=True, nogil=True)
def _cell_of(v, lo, h, n):  # pragma: no cover - numba
    """Cell index of coordinate ``v`` on an axis of ``n`` cells; -2 or n + 1 when even its
    neighbouring cells lie outside the grid (then no grid point can be within one cell of it)."""
    f = math.floor((v - lo) / h)
    if f < -1.0:
        return -2
    if f > n:
        return n + 1
    return int(f)


@numba.njit(cache=True, nogil=True)
def _sq3(ax, ay, az, bx, by, bz):  # pragma: no cover - numba
    """Squared distance summed x, y, z from 0, as scipy's cKDTree sums it for 3-d points."""
    s = 0.0
    d = ax - bx
    s += d * d
    d = ay - by
    s += d * d
    d = az - bz
    s += d * d
    return s


@numba.njit(cache=True, nogil=True)
def _keep_smallest(best, k, d):  # pragma: no cover - numba
    """Insert ``d`` into ``best[:k]`` (ascending) if it is smaller than the largest kept value."""
    if d < best[k - 1]:
        m = k - 1
        while m > 0 and best[m - 1] > d:
            best[m] = best[m - 1]
            m -= 1
        best[m] = d


@numba.njit(cache=True, nogil=True)
def _kth_rows(x, k, cap, lo, h, nx, ny, nz, start, order, slack, i0, i1, out):  # pragma: no cover - numba
    """``_kth_distance_kernel`` for rows ``i0:i1`` (one chunk), grid already built."""
    best = np.empty(k)
    nmax = max(nx, max(ny, nz))
    for i in range(i0, i1):
        for m in range(k):
            best[m] = np.inf
        cx = min(int((x[i, 0] - lo[0]) / h), nx - 1)
        cy = min(int((x[i, 1] - lo[1]) / h), ny - 1)
        cz = min(int((x[i, 2] - lo[2]) / h), nz - 1)
        r = 0
        while True:
            for gx in range(max(cx - r, 0), min(cx + r, nx - 1) + 1):
                for gy in range(max(cy - r, 0), min(cy + r, ny - 1) + 1):
                    for gz in range(max(cz - r, 0), min(cz + r, nz - 1) + 1):
                        if max(abs(gx - cx), max(abs(gy - cy), abs(gz - cz))) != r:
                            continue  # visited in an earlier ring
                        c = (gx * ny + gy) * nz + gz
                        for t in range(start[c], start[c + 1]):
                            j = order[t]
                            _keep_smallest(best, k, _sq3(x[i, 0], x[i, 1], x[i, 2], x[j, 0], x[j, 1], x[j, 2]))
            # every point not yet visited lies outside the searched cube of cells: at least the
            # distance from x[i] to the cube's nearest face that has grid cells beyond it
            reach = np.inf
            for a in range(3):
                ca = cx if a == 0 else (cy if a == 1 else cz)
                na = nx if a == 0 else (ny if a == 1 else nz)
                if ca - r > 0:
                    reach = min(reach, x[i, a] - (lo[a] + (ca - r) * h))
                if ca + r < na - 1:
                    reach = min(reach, (lo[a] + (ca + r + 1) * h) - x[i, a])
            reach -= slack
            if math.sqrt(best[k - 1]) <= reach or r >= nmax:
                out[i] = math.sqrt(best[k - 1])
                break
            if reach >= cap:
                break  # the k-th distance is at least cap: left at inf
            r += 1


@numba.njit(cache=True, nogil=True)
def _kth_distance_kernel(x, k, cap, h0=0.0):  # pragma: no cover - numba
    """(P,) distance from each row of ``x`` (P, 3) float64 to its ``k``-th nearest row (itself
    included, at distance 0): exact wherever it is below ``cap``; ``inf`` where it is at least
    ``cap`` (then it is not computed). ``h0``: grid cell (0: from the points' spacing)."""
    # squared distances are ranked (sqrt is monotone and correctly rounded: the k-th smallest
    # root is the root of the k-th smallest square), one root per point at the end
    p = x.shape[0]
    out = np.full(p, np.inf)
    if p == 0:
        return out
    if p <= _BRUTE:  # all pairs: cheaper than a grid for the sparse objects most entries are
        best = np.empty(k)
        for i in range(p):
            for m in range(k):
                best[m] = np.inf
            for j in range(p):
                _keep_smallest(best, k, _sq3(x[i, 0], x[i, 1], x[i, 2], x[j, 0], x[j, 1], x[j, 2]))
            out[i] = math.sqrt(best[k - 1])
        return out
    if h0 <= 0.0:
        # cell ~ 1.5 x the spacing of P points spread over half the bounding box's surface (the
        # side a sensor sees), within [cap / 16, cap / 2]: about one ring of cells holds the k-th
        # neighbour. Any cell gives the same distances; this one only sets the speed.
        e = np.empty(3)
        for a in range(3):
            e[a] = x[:, a].max() - x[:, a].min()
        area = e[0] * e[1] + e[1] * e[2] + e[0] * e[2]
        h0 = min(max(1.5 * math.sqrt(area / p), cap / 16.0), cap / 2.0)
    lo, h, nx, ny, nz, start, order = _grid_build(x, h0)
    scale = 0.0
    for a in range(3):
        scale = max(scale, max(abs(lo[a]), abs(lo[a] + (nx if a == 0 else (ny if a == 1 else nz)) * h)))
    slack = 1e-9 * (1.0 + scale)  # absolute rounding margin of the cell boundaries
    n_chunks = (p + _CHUNK - 1) // _CHUNK
    for ch in range(n_chunks):
        _kth_rows(x, k, cap, lo, h, nx, ny, nz, start, order, slack, ch * _CHUNK, min(p, (ch + 1) * _CHUNK), out)
    return out


@numba.njit(cache=True, nogil=True)
def _depth_rows(pv, pd, dirs, tol2, b2, kq, lo, h, nx, ny, nz, start, order, r0, r1, t_out, j_out):  # pragma: no cover
    """``_surface_depth_kernel`` for rays ``r0:r1`` (one chunk), grid already built."""
    bd = np.empty(kq)
    bj = np.empty(kq, np.int64)
    for r in range(r0, r1):
        d0, d1, d2 = dirs[r, 0], dirs[r, 1], dirs[r, 2]
        cx = _cell_of(d0, lo[0], h, nx)
        cy = _cell_of(d1, lo[1], h, ny)
        cz = _cell_of(d2, lo[2], h, nz)
        nfound = 0
        for gx in range(max(cx - 1, 0), min(cx + 1, nx - 1) + 1):
            for gy in range(max(cy - 1, 0), min(cy + 1, ny - 1) + 1):
                for gz in range(max(cz - 1, 0), min(cz + 1, nz - 1) + 1):
                    c = (gx * ny + gy) * nz + gz
                    for t in range(start[c], start[c + 1]):
                        j = order[t]
                        q = _sq3(d0, d1, d2, pd[j, 0], pd[j, 1], pd[j, 2])
                        if q >= b2:
                            continue
                        if nfound < kq:
                            m = nfound
                            nfound += 1
                        elif q < bd[kq - 1] or (q == bd[kq - 1] and j < bj[kq - 1]):
                            m = kq - 1
                        else:
                            continue
                        # insertion keeping (squared distance, index) ascending
                        while m > 0 and (bd[m - 1] > q or (bd[m - 1] == q and bj[m - 1] > j)):
                            bd[m] = bd[m - 1]
                            bj[m] = bj[m - 1]
                            m -= 1
                        bd[m] = q
                        bj[m] = j
        best_t = np.inf
        best_j = -1
        for m in range(nfound):
            j = bj[m]
            # the reference's einsum sums the three products as (x + z) + y (measured on numpy 2.4)
            proj = (pv[j, 0] * d0 + pv[j, 2] * d2) + pv[j, 1] * d1
            nn = (pv[j, 0] * pv[j, 0] + pv[j, 2] * pv[j, 2]) + pv[j, 1] * pv[j, 1]
            if nn - proj ** 2 <= tol2 and proj > 0 and proj < best_t:
                best_t = proj
                best_j = j
        t_out[r] = best_t
        j_out[r] = best_j


@numba.njit(cache=True, nogil=True)
def _surface_depth_kernel(pv, pd, dirs, tol, bound, kq):  # pragma: no cover - numba
    """For each ray ``dirs[r]``: among the ``kq`` posed points nearest to it in direction
    (``|pd - dir| < bound``, the cKDTree query of the reference), the nearest along the ray within
    perpendicular distance ``tol``; ``(depth (R,), index (R,))``, ``inf`` / ``-1`` where none.

    pv: (P, 3) float64 — posed points minus the origin; pd: (P, 3) float64 — their unit directions.
    """
    r_n = dirs.shape[0]
    t_out = np.full(r_n, np.inf)
    j_out = np.full(r_n, -1, np.int64)
    if pv.shape[0] == 0 or r_n == 0:
        return t_out, j_out
    lo, h, nx, ny, nz, start, order = _grid_build(pd, bound * (1.0 + 1e-6))
    b2 = bound * bound
    tol2 = tol * tol
    n_chunks = (r_n + _CHUNK - 1) // _CHUNK
    for ch in range(n_chunks):
        _depth_rows(pv, pd, dirs, tol2, b2, kq, lo, h, nx, ny, nz, start, order, ch * _CHUNK,
                    min(r_n, (ch + 1) * _CHUNK), t_out, j_out)
    return t_out, j_out


@numba.njit(cache=True, nogil=True)
def _slab_hit_kernel(dirs, w, ol, c, s, half):  # pragma: no cover - numba
    """(len(w),) bool: ray ``dirs[w[i]]`` meets the box at a depth >= 0 (the reference's
    :func:`simfuse._rays.slab`, with the origin ``ol`` and the directions in the box frame)."""
    out = np.zeros(w.shape[0], np.bool_)
    for i in range(w.shape[0]):
        r = w[i]
        dl0 = c * dirs[r, 0] + s * dirs[r, 1]
        dl1 = -s * dirs[r, 0] + c * dirs[r, 1]
        dl2 = dirs[r, 2]
        t_in = -np.inf
        t_out = np.inf
        for a in range(3):
            dl = dl0 if a == 0 else (dl1 if a == 1 else dl2)
            if dl == 0:
                if abs(ol[a]) <= half[a]:
                    lo_a, hi_a = -np.inf, np.inf
                else:
                    lo_a, hi_a = np.inf, -np.inf
            else:
                t1 = (-half[a] - ol[a]) / dl
                t2 = (half[a] - ol[a]) / dl
                lo_a = t1 if t1 < t2 else t2
                hi_a = t1 if t1 > t2 else t2
            if lo_a > t_in:
                t_in = lo_a
            if hi_a < t_out:
                t_out = hi_a
        out[i] = t_out >= max(t_in, 0.0)
    return out


@numba.njit(cache=True, nogil=True)
def _ray_vectors_kernel(xyz, origin):  # pragma: no cover - numba
    """``(v (N, 3) float64, range (N,) float64)``: ``xyz - origin`` and its length, summed
    x, y, z from 0 as ``np.linalg.norm(v, axis=1)`` sums it."""
    n = xyz.shape[0]
    v = np.empty((n, 3))
    rng = np.empty(n)
    for i in range(n):
        a = np.float64(xyz[i, 0]) - origin[0]
        b = np.float64(xyz[i, 1]) - origin[1]
        c = np.float64(xyz[i, 2]) - origin[2]
        v[i, 0] = a
        v[i, 1] = b
        v[i, 2] = c
        rng[i] = math.sqrt(a * a + b * b + c * c)
    return v, rng


@numba.njit(cache=True, nogil=True)
def _ray_gather_kernel(v, rng, rows):  # pragma: no cover - numba
    """``(dirs (R, 3), ranges (R,))`` of ``rows``: ``v[rows] / rng[rows, None]``, ``rng[rows]``."""
    r = rows.shape[0]
    dirs = np.empty((r, 3))
    out = np.empty(r)
    for i in range(r):
        j = rows[i]
        q = rng[j]
        dirs[i, 0] = v[j, 0] / q
        dirs[i, 1] = v[j, 1] / q
        dirs[i, 2] = v[j, 2] / q
        out[i] = q
    return dirs, out
