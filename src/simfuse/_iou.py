"""IoU of rotated 3D boxes (box convention: :mod:`simfuse.boxes`, docs/method.md §1).

BEV IoU is exact up to float64 rounding: the rectangle of box ``a`` is expressed in the local
frame of box ``b`` (where ``b`` is the axis-aligned ``[-dx/2, dx/2] x [-dy/2, dy/2]``) and clipped
against ``b``'s four half-planes (Sutherland-Hodgman; a convex polygon clipped by a half-plane
stays convex and gains at most one vertex, so at most 8 vertices), then the shoelace area is
taken. 3D IoU = BEV intersection area x z-overlap / union of volumes.

The public functions are re-exported by :mod:`simfuse.boxes`; import them from there.
"""

from __future__ import annotations

import math
from typing import Any

import numba
import numpy as np

from ._validation import check_boxes, to_numpy

__all__ = ["iou_bev", "iou_3d", "iou_bev_naive", "iou_3d_naive"]


@numba.njit(cache=True)
def _clip(px, py, n, qx, qy, axis, sign, h):  # pragma: no cover - numba
    """Clip polygon ``(px, py)[:n]`` to the half-plane ``sign * coord[axis] <= h``, into ``q``."""
    m = 0
    if n == 0:
        return 0
    # distance inside the half-plane: d >= 0 is kept
    jx = px[n - 1]
    jy = py[n - 1]
    dj = h - sign * (jx if axis == 0 else jy)
    for i in range(n):
        ix = px[i]
        iy = py[i]
        di = h - sign * (ix if axis == 0 else iy)
        if (di >= 0.0) != (dj >= 0.0):  # the edge j -> i crosses the boundary
            t = dj / (dj - di)
            qx[m] = jx + t * (ix - jx)
            qy[m] = jy + t * (iy - jy)
            m += 1
        if di >= 0.0:
            qx[m] = ix
            qy[m] = iy
            m += 1
        jx = ix
        jy = iy
        dj = di
    return m


@numba.njit(cache=True)
def _bev_intersection(a, ca, sa, b, cb, sb, bufx, bufy):  # pragma: no cover - numba
    """Area of the BEV intersection of boxes ``a`` and ``b`` (rows of (., 7), cos/sin of yaw)."""
    hax = 0.5 * a[3]
    hay = 0.5 * a[4]
    hbx = 0.5 * b[3]
    hby = 0.5 * b[4]
    tx = a[0] - b[0]
    ty = a[1] - b[1]
    r = math.hypot(hax, hay) + math.hypot(hbx, hby)
    if tx * tx + ty * ty > r * r:
        return 0.0  # circumscribed circles are disjoint
    # centre of a and rotation of a, both in b's local frame
    ox = tx * cb + ty * sb
    oy = ty * cb - tx * sb
    c = ca * cb + sa * sb  # cos(yaw_a - yaw_b)
    s = sa * cb - ca * sb  # sin(yaw_a - yaw_b)
    n = 4
    for k in range(4):
        ux = hax if (k == 0 or k == 1) else -hax
        uy = -hay if (k == 0 or k == 3) else hay
        bufx[0, k] = ox + ux * c - uy * s
        bufy[0, k] = oy + ux * s + uy * c
    src = 0
    for axis in range(2):
        h = hbx if axis == 0 else hby
        for sign in (1.0, -1.0):
            n = _clip(bufx[src], bufy[src], n, bufx[1 - src], bufy[1 - src], axis, sign, h)
            src = 1 - src
    area = 0.0
    for i in range(n):
        j = i + 1 if i + 1 < n else 0
        area += bufx[src, i] * bufy[src, j] - bufx[src, j] * bufy[src, i]
    area = 0.5 * area
    lim = min(a[3] * a[4], b[3] * b[4])
    return min(max(area, 0.0), lim)


@numba.njit(cache=True)
def _iou_kernel(a, b, three_d):  # pragma: no cover - numba
    m = a.shape[0]
    k = b.shape[0]
    out = np.zeros((m, k), dtype=np.float64)
    ca = np.cos(a[:, 6])
    sa = np.sin(a[:, 6])
    cb = np.cos(b[:, 6])
    sb = np.sin(b[:, 6])
    bufx = np.empty((2, 16), dtype=np.float64)
    bufy = np.empty((2, 16), dtype=np.float64)
    for i in range(m):
        area_a = a[i, 3] * a[i, 4]
        for j in range(k):
            area_b = b[j, 3] * b[j, 4]
            if three_d:
                lo = max(a[i, 2] - 0.5 * a[i, 5], b[j, 2] - 0.5 * b[j, 5])
                hi = min(a[i, 2] + 0.5 * a[i, 5], b[j, 2] + 0.5 * b[j, 5])
                dz = min(hi - lo, min(a[i, 5], b[j, 5]))
                if dz <= 0.0:
                    continue
                inter = _bev_intersection(a[i], ca[i], sa[i], b[j], cb[j], sb[j], bufx, bufy) * dz
                union = area_a * a[i, 5] + area_b * b[j, 5] - inter
            else:
                inter = _bev_intersection(a[i], ca[i], sa[i], b[j], cb[j], sb[j], bufx, bufy)
                union = area_a + area_b - inter
            out[i, j] = min(inter / union, 1.0)
    return out


@numba.njit(cache=True)
def _iou_bev_kernel(a, b):  # pragma: no cover - numba
    """(M, K) BEV IoU of validated float64 (M, 7) and (K, 7) boxes."""
    return _iou_kernel(a, b, False)


@numba.njit(cache=True)
def _iou_3d_kernel(a, b):  # pragma: no cover - numba
    """(M, K) 3D IoU of validated float64 (M, 7) and (K, 7) boxes."""
    return _iou_kernel(a, b, True)


def _pair_inputs(a: Any, b: Any):
    _, restore = to_numpy(a, "a")
    return restore, check_boxes(a, "a"), check_boxes(b, "b")


def iou_bev(a: Any, b: Any) -> Any:
    """Pairwise bird's-eye-view IoU of rotated boxes (exact polygon intersection).

    a: (M, 7) float — boxes ``[x, y, z, dx, dy, dz, yaw]``, docs/method.md §1 (z, dz ignored).
    b: (K, 7) float — boxes, same convention.
    Returns (M, K) float64 in [0, 1] (torch ``a`` -> torch out on ``a``'s device).

    >>> import numpy as np
    >>> a = np.array([[0, 0, 0, 2, 2, 2, 0]], dtype=np.float64)
    >>> b = np.array([[1, 0, 5, 2, 2, 2, 0], [0, 0, 0, 2, 2, 2, np.pi / 2]])
    >>> np.round(iou_bev(a, b), 6).tolist()  # z is ignored in BEV
    [[0.333333, 1.0]]
    """
    restore, aa, bb = _pair_inputs(a, b)
    return restore(_iou_bev_kernel(aa, bb))


def iou_3d(a: Any, b: Any) -> Any:
    """Pairwise 3D IoU of rotated boxes: BEV intersection x z-overlap / union of volumes.

    a: (M, 7) float — boxes ``[x, y, z, dx, dy, dz, yaw]``, docs/method.md §1.
    b: (K, 7) float — boxes, same convention.
    Returns (M, K) float64 in [0, 1] (torch ``a`` -> torch out on ``a``'s device).

    >>> import numpy as np
    >>> a = np.array([[0, 0, 0, 2, 2, 2, 0]], dtype=np.float64)
    >>> b = np.array([[1, 0, 0, 2, 2, 2, 0], [0, 0, 5, 2, 2, 2, 0]])
    >>> np.round(iou_3d(a, b), 6).tolist()
    [[0.333333, 0.0]]
    """
    restore, aa, bb = _pair_inputs(a, b)
    return restore(_iou_3d_kernel(aa, bb))


# --------------------------------------------------------------------------------------------
# Slow references: a different algorithm (vertex collection + angular sort), pure Python/numpy.


def _rect(box: np.ndarray) -> np.ndarray:
    """(4, 2) counter-clockwise BEV corners of one box."""
    c, s = math.cos(box[6]), math.sin(box[6])
    hx, hy = 0.5 * box[3], 0.5 * box[4]
    local = np.array([[hx, -hy], [hx, hy], [-hx, hy], [-hx, -hy]])
    rot = np.array([[c, -s], [s, c]])
    return local @ rot.T + box[:2]


def _inside_rect(p: np.ndarray, box: np.ndarray, tol: float) -> bool:
    c, s = math.cos(box[6]), math.sin(box[6])
    d = p - box[:2]
    lx = d[0] * c + d[1] * s
    ly = d[1] * c - d[0] * s
    return abs(lx) <= 0.5 * box[3] + tol and abs(ly) <= 0.5 * box[4] + tol


def _bev_intersection_naive(a: np.ndarray, b: np.ndarray) -> float:
    """Intersection area: hull of (corners of one inside the other) and (edge crossings)."""
    origin = b[:2].copy()  # work relative to b's centre for precision
    a = a.copy()
    b = b.copy()
    a[:2] -= origin
    b[:2] -= origin
    ra, rb = _rect(a), _rect(b)
    tol = 1e-12 * max(a[3], a[4], b[3], b[4], 1.0)
    pts = [p for p in ra if _inside_rect(p, b, tol)] + [p for p in rb if _inside_rect(p, a, tol)]
    for i in range(4):
        p, r = ra[i], ra[(i + 1) % 4] - ra[i]
        for j in range(4):
            q, u = rb[j], rb[(j + 1) % 4] - rb[j]
            den = r[0] * u[1] - r[1] * u[0]
            if den == 0.0:
                continue  # parallel edges: their overlap endpoints are corners, collected above
            w = q - p
            t = (w[0] * u[1] - w[1] * u[0]) / den
            v = (w[0] * r[1] - w[1] * r[0]) / den
            if -1e-12 <= t <= 1 + 1e-12 and -1e-12 <= v <= 1 + 1e-12:
                pts.append(p + t * r)
    if len(pts) < 3:
        return 0.0
    pts_arr = np.array(pts)
    centre = pts_arr.mean(axis=0)
    order = np.argsort(np.arctan2(pts_arr[:, 1] - centre[1], pts_arr[:, 0] - centre[0]))
    poly = pts_arr[order]
    x, y = poly[:, 0], poly[:, 1]
    area = 0.5 * abs(float(np.dot(x, np.roll(y, -1)) - np.dot(np.roll(x, -1), y)))
    return min(area, a[3] * a[4], b[3] * b[4])


def _iou_naive(a: Any, b: Any, three_d: bool) -> Any:
    restore, aa, bb = _pair_inputs(a, b)
    out = np.zeros((aa.shape[0], bb.shape[0]), dtype=np.float64)
    for i, ba in enumerate(aa):
        for j, bj in enumerate(bb):
            inter = _bev_intersection_naive(ba, bj)
            if three_d:
                dz = min(ba[2] + ba[5] / 2, bj[2] + bj[5] / 2) - max(ba[2] - ba[5] / 2, bj[2] - bj[5] / 2)
                inter *= min(max(dz, 0.0), ba[5], bj[5])
                union = ba[3] * ba[4] * ba[5] + bj[3] * bj[4] * bj[5] - inter
            else:
                union = ba[3] * ba[4] + bj[3] * bj[4] - inter
            out[i, j] = min(inter / union, 1.0)
    return restore(out)


def iou_bev_naive(a: Any, b: Any) -> Any:
    """Slow pure-Python reference of :func:`iou_bev` (a different intersection algorithm).

    a: (M, 7) float — boxes ``[x, y, z, dx, dy, dz, yaw]``, docs/method.md §1 (z, dz ignored).
    b: (K, 7) float — boxes, same convention.
    Returns (M, K) float64 in [0, 1].

    >>> import numpy as np
    >>> a = np.array([[0, 0, 0, 2, 2, 2, 0]], dtype=np.float64)
    >>> round(float(iou_bev_naive(a, a + [[1, 0, 0, 0, 0, 0, 0]])[0, 0]), 6)
    0.333333
    """
    return _iou_naive(a, b, False)


def iou_3d_naive(a: Any, b: Any) -> Any:
    """Slow pure-Python reference of :func:`iou_3d` (a different intersection algorithm).

    a: (M, 7) float — boxes ``[x, y, z, dx, dy, dz, yaw]``, docs/method.md §1.
    b: (K, 7) float — boxes, same convention.
    Returns (M, K) float64 in [0, 1].

    >>> import numpy as np
    >>> a = np.array([[0, 0, 0, 2, 2, 2, 0]], dtype=np.float64)
    >>> round(float(iou_3d_naive(a, a + [[0, 0, 1, 0, 0, 0, 0]])[0, 0]), 6)
    0.333333
    """
    return _iou_naive(a, b, True)
