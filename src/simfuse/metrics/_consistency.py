"""Box–point consistency: how much of what the sensor should see of a box is actually observed.

Definition (docs/decisions.md "Repair-quality metrics"). For a box (docs/method.md §1) and a sensor at
``origin``:

1. A face of the box is *sensor-facing* when the origin lies strictly on the outer side of the
   face's plane (box-local ``o_x > dx/2`` for the +x face, ``o_x < -dx/2`` for the -x face, and so
   on for y and z). For a plane the sign of ``(origin - s) . n`` is the same for every surface
   point ``s``, so a face is either wholly facing the sensor or wholly turned away: these are
   exactly the faces a ray from the origin can hit first on an unoccluded box (self-occlusion
   only; occlusion by other objects is not modelled). A sensor inside the box (or level with a
   face, e.g. ``o_z == z + dz/2``) sees no face of it; such a box scores 0.
2. Each sensor-facing face is cut into a regular grid of ``ceil(extent / cell - 1e-9)`` cells along each
   of its two in-plane axes (at least one), so cells are at most ``cell`` metres on a side.
3. A point *covers* a cell of face ``(axis a, side s)`` when its box-local coordinate along ``a``
   is within ``band`` metres of the face plane (``|s * local_a - h_a| <= band``, inside or
   outside the box) and its two in-plane coordinates fall in the cell (the face's closed extent;
   cells are half-open ``[lo, hi)`` except the last, which is closed).
4. The score is the covered area over the total area of the sensor-facing faces, in ``[0, 1]``.

Why this and not points per box: the point count grows with range and beam density and says
nothing about *where* the points are; a mislocated or mis-sized box that still contains many
points of its object (points in its interior, or only one corner) gets a low score, while a box
whose visible faces are each touched by measurements scores high. Real objects are not boxes (a
car's hood and cabin sides are inset from its box), so even a ground-truth box with a dense scan
scores below 1; the score is for comparing boxes/point sets (before vs after repair), not an
absolute quality.

:func:`box_point_consistency` runs a numba kernel (point-centric: each point marks the cells it
covers); :func:`box_point_consistency_naive` is a plain cell-centric reference (for every cell,
is there any point in it?) used by the tests.
"""

from __future__ import annotations

import math
from typing import Any

import numba
import numpy as np

from .._validation import check_boxes, check_points, check_positive, check_vector, to_numpy
from ..boxes import points_to_box_frame

__all__ = ["box_point_consistency", "box_point_consistency_naive"]


@numba.njit(cache=True)
def _consistency_kernel(xyz, boxes, origin, cell, band):  # pragma: no cover - numba
    """(M,) covered fraction of the sensor-facing surface of each box (definition above)."""
    m = boxes.shape[0]
    n = xyz.shape[0]
    out = np.zeros(m, dtype=np.float64)
    half = np.empty(3)
    lo_ = np.empty(3)
    lp = np.empty(3)
    for j in range(m):
        c = math.cos(boxes[j, 6])
        s = math.sin(boxes[j, 6])
        for a in range(3):
            half[a] = 0.5 * boxes[j, 3 + a]
        ox = origin[0] - boxes[j, 0]
        oy = origin[1] - boxes[j, 1]
        lo_[0] = ox * c + oy * s
        lo_[1] = oy * c - ox * s
        lo_[2] = origin[2] - boxes[j, 2]
        # visible faces: (axis, side), cells along u and v
        n_faces = 0
        f_axis = np.empty(3, np.int64)
        f_side = np.empty(3, np.float64)
        f_nu = np.empty(3, np.int64)
        f_nv = np.empty(3, np.int64)
        f_off = np.zeros(4, np.int64)
        for a in range(3):
            side = 0.0
            if lo_[a] > half[a]:
                side = 1.0
            elif lo_[a] < -half[a]:
                side = -1.0
            if side != 0.0:
                u = (a + 1) % 3
                v = (a + 2) % 3
                f_axis[n_faces] = a
                f_side[n_faces] = side
                f_nu[n_faces] = max(1, int(math.ceil(2.0 * half[u] / cell - 1e-9)))
                f_nv[n_faces] = max(1, int(math.ceil(2.0 * half[v] / cell - 1e-9)))
                f_off[n_faces + 1] = f_off[n_faces] + f_nu[n_faces] * f_nv[n_faces]
                n_faces += 1
        if n_faces == 0:
            continue
        covered = np.zeros(f_off[n_faces], dtype=np.bool_)
        reach = math.sqrt(half[0] ** 2 + half[1] ** 2 + half[2] ** 2) + band
        for i in range(n):
            dx = xyz[i, 0] - boxes[j, 0]
            dy = xyz[i, 1] - boxes[j, 1]
            dz = xyz[i, 2] - boxes[j, 2]
            if dx * dx + dy * dy + dz * dz > reach * reach:
                continue
            lp[0] = dx * c + dy * s
            lp[1] = dy * c - dx * s
            lp[2] = dz
            for f in range(n_faces):
                a = f_axis[f]
                u = (a + 1) % 3
                v = (a + 2) % 3
                if abs(f_side[f] * lp[a] - half[a]) > band:
                    continue
                if abs(lp[u]) > half[u] or abs(lp[v]) > half[v]:
                    continue
                iu = int((lp[u] + half[u]) / (2.0 * half[u] / f_nu[f]))
                iv = int((lp[v] + half[v]) / (2.0 * half[v] / f_nv[f]))
                iu = min(max(iu, 0), f_nu[f] - 1)
                iv = min(max(iv, 0), f_nv[f] - 1)
                covered[f_off[f] + iu * f_nv[f] + iv] = True
        total = 0.0
        hit = 0.0
        for f in range(n_faces):
            a = f_axis[f]
            area = 4.0 * half[(a + 1) % 3] * half[(a + 2) % 3]
            k = 0
            for q in range(f_off[f], f_off[f + 1]):
                if covered[q]:
                    k += 1
            total += area
            hit += area * k / (f_nu[f] * f_nv[f])
        out[j] = min(1.0, hit / total)
    return out


def _inputs(points: Any, boxes: Any, origin: Any, cell: Any, band: Any):
    _, restore = to_numpy(boxes, "boxes")
    p = check_points(points, "points", dtype=np.float64)
    b = check_boxes(boxes, "boxes")
    o = check_vector(origin, "origin")
    cell = check_positive(cell, "cell")
    band = check_positive(band, "band", allow_zero=True)
    return restore, np.ascontiguousarray(p[:, :3]), b, o, cell, band


def box_point_consistency(points: Any, boxes: Any, *, origin: Any = (0.0, 0.0, 0.0), cell: float = 0.2,
                          band: float = 0.2) -> Any:
    """Fraction of each box's sensor-facing surface covered by points (module docstring).

    points: (N, 3+C) float — xyz in metres in the sensor frame, then C feature columns (ignored).
    boxes: (M, 7) float — ``[x, y, z, dx, dy, dz, yaw]``, docs/method.md §1.
    origin: (3,) float — the sensor position in the frame of ``points``.
    cell: metres, > 0 — the largest side of a surface cell.
    band: metres, >= 0 — how far from a face plane (either side) a point still lies "on" it:
        a few centimetres of range noise plus the usual slack between a labeled box and the
        object's surface; the default equals ``cell``.
    Returns (M,) float64 in [0, 1] (torch ``boxes`` -> torch out); 0 for a box with no points on
    its visible faces or with the sensor inside it.

    >>> import numpy as np
    >>> box = np.array([[10.0, 0.0, 0.0, 2.0, 2.0, 2.0, 0.0]])
    >>> g = np.arange(-0.9, 1.0, 0.2)  # cell centres of the sensor-facing -x face
    >>> face = np.array([[9.0, y, z] for y in g for z in g], np.float32)
    >>> box_point_consistency(face, box).round(6).tolist()
    [1.0]
    >>> box_point_consistency(face + np.float32([2.0, 0, 0]), box).tolist()  # far face only
    [0.0]
    """
    restore, xyz, b, o, cell, band = _inputs(points, boxes, origin, cell, band)
    return restore(_consistency_kernel(xyz, b, o, cell, band))


def box_point_consistency_naive(points: Any, boxes: Any, *, origin: Any = (0.0, 0.0, 0.0), cell: float = 0.2,
                                band: float = 0.2) -> Any:
    """Slow cell-centric reference of :func:`box_point_consistency` (same definition).

    points: (N, 3+C) float — xyz in metres in the sensor frame, then C feature columns (ignored).
    boxes: (M, 7) float — ``[x, y, z, dx, dy, dz, yaw]``, docs/method.md §1.
    Returns (M,) float64 in [0, 1].

    >>> import numpy as np
    >>> box = np.array([[10.0, 0.0, 0.0, 2.0, 2.0, 2.0, 0.0]])
    >>> g = np.arange(-0.9, 0.0, 0.2)  # cell centres of a quarter of the sensor-facing -x face
    >>> face = np.array([[9.0, y, z] for y in g for z in g], np.float32)
    >>> naive, fast = box_point_consistency_naive(face, box), box_point_consistency(face, box)
    >>> naive.round(6).tolist(), fast.round(6).tolist()
    ([0.25], [0.25])
    """
    restore, xyz, b, o, cell, band = _inputs(points, boxes, origin, cell, band)
    out = np.zeros(b.shape[0], dtype=np.float64)
    for j in range(b.shape[0]):
        half = b[j, 3:6] / 2.0
        local = points_to_box_frame(xyz, b[j])
        o_local = points_to_box_frame(o[None, :], b[j])[0]
        covered_area = 0.0
        visible_area = 0.0
        for a in range(3):
            for side in (1.0, -1.0):
                if not side * o_local[a] > half[a]:
                    continue
                u, v = (a + 1) % 3, (a + 2) % 3
                on_plane = np.abs(side * local[:, a] - half[a]) <= band
                nu = max(1, math.ceil(2 * half[u] / cell - 1e-9))
                nv = max(1, math.ceil(2 * half[v] / cell - 1e-9))
                wu, wv = 2 * half[u] / nu, 2 * half[v] / nv
                visible_area += 4 * half[u] * half[v]
                for iu in range(nu):
                    lo_u, hi_u = -half[u] + iu * wu, (half[u] if iu == nu - 1 else -half[u] + (iu + 1) * wu)
                    in_u = (local[:, u] >= lo_u) & ((local[:, u] <= hi_u) if iu == nu - 1 else (local[:, u] < hi_u))
                    for iv in range(nv):
                        lo_v = -half[v] + iv * wv
                        hi_v = half[v] if iv == nv - 1 else -half[v] + (iv + 1) * wv
                        in_v = (local[:, v] >= lo_v) & ((local[:, v] <= hi_v) if iv == nv - 1 else (local[:, v] < hi_v))
                        if np.any(on_plane & in_u & in_v):
                            covered_area += wu * wv
        out[j] = min(1.0, covered_area / visible_area) if visible_area > 0 else 0.0
    return restore(out)
