"""3D boxes: the box convention, corners, points in boxes, enlargement, box frames, IoU.

The box convention (docs/method.md §1), documented here once; every other module refers to it.

- A box is ``(7,) float64`` ``[x, y, z, dx, dy, dz, yaw]`` (OpenPCDet LiDAR convention).
  ``(x, y, z)`` is the box *centre* (z too: the middle of the box, not its bottom), in metres.
  ``dx`` is the length along the heading, ``dy`` the width, ``dz`` the height, all ``> 0``.
  ``yaw`` is the heading in radians, counter-clockwise about +z from +x. A set of boxes is
  ``(M, 7)``; a single box is never silently promoted to ``(1, 7)``.
- Box-local coordinates of a point ``p``: ``local = Rz(-yaw) (p - centre)``, i.e. translated by
  the centre and then rotated by ``-yaw`` about +z, so that the heading is local +x.
- In-box test: ``p`` is inside when ``|local_x| <= dx/2``, ``|local_y| <= dy/2`` and
  ``|local_z| <= dz/2`` (closed intervals: points on faces, edges and corners are inside).
  It is evaluated in float64 (xyz cast from float32 exactly) with the same operation order in the
  fast kernel and in the numpy reference, so both agree bit for bit, boundary points included.
- ``yaw`` and ``yaw + pi`` describe the same solid (only the heading differs); IoU and the
  in-box test do not distinguish them.
- MMDetection3D ``LiDARInstance3DBoxes`` store the *bottom* centre, ``z_bottom = z - dz/2``
  (same x, y, sizes and yaw). Only adapters convert, with :func:`boxes_to_bottom_center` /
  :func:`boxes_from_bottom_center`; the core of simfuse never sees bottom-centre boxes.

Corner order of :func:`box_corners` (local coordinates in units of half sizes, ``(x, y, z)``)::

    0 (+, -, -)   1 (+, +, -)   2 (-, +, -)   3 (-, -, -)     bottom face
    4 (+, -, +)   5 (+, +, +)   6 (-, +, +)   7 (-, -, +)     top face

Corners 0-3 run counter-clockwise seen from above, starting at the front-right bottom corner;
corner ``i + 4`` lies straight above corner ``i``. ``corners[:, :4, :2]`` is the bird's-eye-view
rectangle, counter-clockwise.

IoU of rotated boxes (:func:`iou_bev`, :func:`iou_3d`) lives in :mod:`simfuse._iou` and is
re-exported here.
"""

from __future__ import annotations

import math
from typing import Any

import numba
import numpy as np

from ._angles import wrap_angle
from ._iou import iou_3d, iou_3d_naive, iou_bev, iou_bev_naive
from ._validation import check_array, check_box, check_boxes, check_points, check_positive, to_numpy

__all__ = [
    "box_corners",
    "points_in_boxes",
    "points_in_boxes_mask",
    "points_in_boxes_naive",
    "points_in_boxes_mask_naive",
    "enlarge_boxes",
    "points_to_box_frame",
    "points_from_box_frame",
    "iou_bev",
    "iou_3d",
    "iou_bev_naive",
    "iou_3d_naive",
    "boxes_to_bottom_center",
    "boxes_from_bottom_center",
    "wrap_angle",
]

# Corner signs in units of half sizes, in the documented order.
_CORNER_SIGNS = np.array(
    [
        [1, -1, -1], [1, 1, -1], [-1, 1, -1], [-1, -1, -1],
        [1, -1, 1], [1, 1, 1], [-1, 1, 1], [-1, -1, 1],
    ],
    dtype=np.float64,
)


def box_corners(boxes: Any) -> Any:
    """The 8 corners of each box (order in the module docstring).

    boxes: (M, 7) float — ``[x, y, z, dx, dy, dz, yaw]``, docs/method.md §1.
    Returns (M, 8, 3) float64 — world xyz of each corner (torch in -> torch out).

    >>> import numpy as np
    >>> c = box_corners(np.array([[0.0, 0.0, 1.0, 4.0, 2.0, 2.0, 0.0]]))
    >>> c.shape, c[0, 0].tolist(), c[0, 6].tolist()
    ((1, 8, 3), [2.0, -1.0, 0.0], [-2.0, 1.0, 2.0])
    """
    _, restore = to_numpy(boxes, "boxes")
    return restore(_box_corners(check_boxes(boxes, "boxes")))


def _box_corners(b: np.ndarray) -> np.ndarray:
    """:func:`box_corners` of validated C-contiguous (M, 7) float64 boxes (numpy out)."""
    local = _CORNER_SIGNS[None, :, :] * (0.5 * b[:, None, 3:6])  # (M, 8, 3)
    c = np.cos(b[:, 6])[:, None]
    s = np.sin(b[:, 6])[:, None]
    out = np.empty_like(local)
    out[:, :, 0] = local[:, :, 0] * c - local[:, :, 1] * s + b[:, None, 0]
    out[:, :, 1] = local[:, :, 0] * s + local[:, :, 1] * c + b[:, None, 1]
    out[:, :, 2] = local[:, :, 2] + b[:, None, 2]
    return out


# --------------------------------------------------------------------------------------------
# Points in boxes


def _in_box_inputs(points: Any, boxes: Any):
    """Validate and split into the float64 structure-of-arrays form both implementations use."""
    _, restore = to_numpy(points, "points")
    p = check_points(points, "points", dtype=np.float64)
    b = check_boxes(boxes, "boxes")
    x = np.ascontiguousarray(p[:, 0])
    y = np.ascontiguousarray(p[:, 1])
    z = np.ascontiguousarray(p[:, 2])
    return restore, (x, y, z), _box_columns(b)


def _box_columns(b: np.ndarray):
    """``(cx, cy, cz, cos, sin, hx, hy, hz)`` of C-contiguous (M, 7) float64 boxes."""
    cx = np.ascontiguousarray(b[:, 0])
    cy = np.ascontiguousarray(b[:, 1])
    cz = np.ascontiguousarray(b[:, 2])
    hx = 0.5 * b[:, 3]
    hy = 0.5 * b[:, 4]
    hz = 0.5 * b[:, 5]
    cos = np.cos(b[:, 6])
    sin = np.sin(b[:, 6])
    return cx, cy, cz, cos, sin, hx, hy, hz


def _points_in_boxes_mask_checked(points: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """:func:`points_in_boxes_mask` for internal callers that hold validated arrays (points:
    (N, 3+C) float32 or float64, finite; boxes: (M, 7) float64, finite, sizes > 0): the same
    kernel on the same float64 values, without validating (and copying) the whole scan again."""
    return _points_in_boxes_mask_kernel(*_point_columns(points), *_box_columns(np.ascontiguousarray(boxes, np.float64)))


def _points_in_boxes_checked(points: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """:func:`points_in_boxes` (numpy out) on validated arrays, as :func:`_points_in_boxes_mask_checked`."""
    return _points_in_boxes_kernel(*_point_columns(points), *_box_columns(np.ascontiguousarray(boxes, np.float64)))


def _point_columns(points: np.ndarray):
    return [np.ascontiguousarray(points[:, i], np.float64) for i in range(3)]


# Points are processed in tiles of this many (3 x 2048 float64 = 48 kB, cache-resident while all
# boxes pass over them; timed against untiled in benchmarks/bench_points_in_boxes.py).
_TILE = 2048


@numba.njit(cache=True, inline="always")
def _in_box_tile(x, y, z, bx, by, bz, c, s, ax, ay, az, j, out, mask):  # pragma: no cover - numba
    """One box over one tile of points: ``out[i] = j`` where inside (when ``mask`` is False),
    else ``out[i] = inside``. Branchless; the same float64 operation order as the numpy reference."""
    for i in range(x.shape[0]):
        ddx = x[i] - bx
        ddy = y[i] - by
        lx = ddx * c + ddy * s
        ly = ddy * c - ddx * s
        lz = z[i] - bz
        inside = (abs(lx) <= ax) & (abs(ly) <= ay) & (abs(lz) <= az)
        if mask:
            out[i] = inside
        else:
            out[i] = j if inside else out[i]


@numba.njit(cache=True, nogil=True)
def _points_in_boxes_kernel(x, y, z, cx, cy, cz, cos, sin, hx, hy, hz):  # pragma: no cover - numba
    """Index of the lowest-index box containing each point, -1 for none (box-major over tiles)."""
    n = x.shape[0]
    out = np.full(n, -1, dtype=np.int64)
    for start in range(0, n, _TILE):
        stop = min(start + _TILE, n)
        xs = x[start:stop]
        ys = y[start:stop]
        zs = z[start:stop]
        os_ = out[start:stop]
        for j in range(cx.shape[0] - 1, -1, -1):  # descending: the last write is the lowest index
            _in_box_tile(xs, ys, zs, cx[j], cy[j], cz[j], cos[j], sin[j], hx[j], hy[j], hz[j], j, os_, False)
    return out


@numba.njit(cache=True, nogil=True)
def _points_in_boxes_mask_kernel(x, y, z, cx, cy, cz, cos, sin, hx, hy, hz):  # pragma: no cover
    """(M, N) in-box mask (box-major over tiles, branchless)."""
    n = x.shape[0]
    m = cx.shape[0]
    out = np.empty((m, n), dtype=np.bool_)
    for start in range(0, n, _TILE):
        stop = min(start + _TILE, n)
        xs = x[start:stop]
        ys = y[start:stop]
        zs = z[start:stop]
        for j in range(m):
            _in_box_tile(xs, ys, zs, cx[j], cy[j], cz[j], cos[j], sin[j], hx[j], hy[j], hz[j], j,
                         out[j, start:stop], True)
    return out


def points_in_boxes(points: Any, boxes: Any) -> Any:
    """For each point, the index of the box containing it (docs/method.md §1 in-box test), else -1.

    points: (N, 3+C) float — xyz in metres, then C feature columns (ignored); N may be 0.
    boxes: (M, 7) float — ``[x, y, z, dx, dy, dz, yaw]``, docs/method.md §1; M may be 0.
    Returns (N,) int64 — where boxes overlap, the lowest index of the boxes containing the point.
    numpy in -> numpy out; torch ``points`` -> torch out on the same device.

    >>> import numpy as np
    >>> pts = np.array([[0, 0, 0], [5, 0, 0], [9, 9, 9]], dtype=np.float32)
    >>> boxes = np.array([[0, 0, 0, 2, 2, 2, 0], [5, 0, 0, 2, 2, 2, 0.3]], dtype=np.float64)
    >>> points_in_boxes(pts, boxes).tolist()
    [0, 1, -1]
    """
    restore, xyz, bx = _in_box_inputs(points, boxes)
    return restore(_points_in_boxes_kernel(*xyz, *bx))


def points_in_boxes_mask(points: Any, boxes: Any) -> Any:
    """``mask[j, i]``: point i is inside box j (docs/method.md §1 in-box test, closed intervals).

    points: (N, 3+C) float — xyz in metres, then C feature columns (ignored); N may be 0.
    boxes: (M, 7) float — ``[x, y, z, dx, dy, dz, yaw]``, docs/method.md §1; M may be 0.
    Returns (M, N) bool. numpy in -> numpy out; torch ``points`` -> torch out on the same device.

    >>> import numpy as np
    >>> pts = np.array([[0, 0, 0], [1, 0, 0], [9, 9, 9]], dtype=np.float32)
    >>> points_in_boxes_mask(pts, np.array([[0, 0, 0, 2, 2, 2, 0]])).tolist()  # faces are inside
    [[True, True, False]]
    """
    restore, xyz, bx = _in_box_inputs(points, boxes)
    return restore(_points_in_boxes_mask_kernel(*xyz, *bx))


def points_in_boxes_mask_naive(points: Any, boxes: Any) -> Any:
    """Plain numpy broadcasting reference of :func:`points_in_boxes_mask` (same float64
    arithmetic, bit-identical results). Memory ``O(M N)`` float64 temporaries.

    points: (N, 3+C) float — xyz in metres, then C feature columns (ignored).
    boxes: (M, 7) float — ``[x, y, z, dx, dy, dz, yaw]``, docs/method.md §1.
    Returns (M, N) bool.

    >>> import numpy as np
    >>> pts = np.array([[0, 0, 0], [1.5, 0, 0]], dtype=np.float32)
    >>> points_in_boxes_mask_naive(pts, np.array([[0, 0, 0, 2, 2, 2, 0]])).tolist()
    [[True, False]]
    """
    restore, (x, y, z), (cx, cy, cz, cos, sin, hx, hy, hz) = _in_box_inputs(points, boxes)
    ddx = x[None, :] - cx[:, None]
    ddy = y[None, :] - cy[:, None]
    lx = ddx * cos[:, None] + ddy * sin[:, None]
    ly = ddy * cos[:, None] - ddx * sin[:, None]
    lz = z[None, :] - cz[:, None]
    mask = (np.abs(lx) <= hx[:, None]) & (np.abs(ly) <= hy[:, None]) & (np.abs(lz) <= hz[:, None])
    return restore(mask)


def points_in_boxes_naive(points: Any, boxes: Any) -> Any:
    """Plain numpy broadcasting reference of :func:`points_in_boxes`.

    points: (N, 3+C) float — xyz in metres, then C feature columns (ignored).
    boxes: (M, 7) float — ``[x, y, z, dx, dy, dz, yaw]``, docs/method.md §1.
    Returns (N,) int64 — lowest index of a containing box, else -1.

    >>> import numpy as np
    >>> pts = np.array([[0, 0, 0], [1.5, 0, 0]], dtype=np.float32)
    >>> points_in_boxes_naive(pts, np.array([[0, 0, 0, 2, 2, 2, 0], [0, 0, 0, 4, 4, 4, 0]])).tolist()
    [0, 1]
    """
    _, restore = to_numpy(points, "points")
    mask = np.asarray(points_in_boxes_mask_naive(check_points(points, "points", dtype=np.float64), boxes))
    idx = np.full(mask.shape[1], -1, dtype=np.int64)
    if mask.shape[0]:
        hit = mask.any(axis=0)
        idx[hit] = np.argmax(mask[:, hit], axis=0)
    return restore(idx)


# --------------------------------------------------------------------------------------------
# Enlargement and box frames


def enlarge_boxes(boxes: Any, margin: float) -> Any:
    """Boxes grown by ``margin`` on every side: dx, dy, dz each + 2*margin (docs/method.md §2.1).

    boxes: (M, 7) float — ``[x, y, z, dx, dy, dz, yaw]``, docs/method.md §1.
    margin: metres, finite, ``>= 0``.
    Returns (M, 7) float64 — same centre and yaw (torch in -> torch out).

    >>> import numpy as np
    >>> enlarge_boxes(np.array([[1.0, 2.0, 0.5, 4.0, 2.0, 1.5, 0.3]]), 0.25).tolist()
    [[1.0, 2.0, 0.5, 4.5, 2.5, 2.0, 0.3]]
    """
    _, restore = to_numpy(boxes, "boxes")
    b = check_boxes(boxes, "boxes")
    m = check_positive(margin, "margin", allow_zero=True)
    b[:, 3:6] += 2.0 * m
    return restore(b)


def _frame_inputs(points: Any, box: Any, name: str):
    arr, restore = to_numpy(points, name)
    p = check_points(points, name, dtype=np.float64)
    b = check_box(box, "box")
    out_dtype = arr.dtype if arr.dtype in (np.float32, np.float64) else np.float32
    return restore, p, b, out_dtype


def points_to_box_frame(points: Any, box: Any) -> Any:
    """Box-local coordinates: xyz translated by ``-centre``, then rotated by ``-yaw`` about +z.

    points: (N, 3+C) float — xyz in metres, then C feature columns (copied untouched).
    box: (7,) float — ``[x, y, z, dx, dy, dz, yaw]``, docs/method.md §1.
    Returns (N, 3+C), float32 (float64 for float64 input); computed in float64.
    Inverse: :func:`points_from_box_frame`.

    >>> import numpy as np
    >>> box = np.array([1.0, 0.0, 0.0, 4.0, 2.0, 1.0, np.pi / 2])
    >>> local = points_to_box_frame(np.array([[1, 2, 0.5, 7]], dtype=np.float32), box)
    >>> local.dtype, np.round(local, 6).tolist()
    (dtype('float32'), [[2.0, 0.0, 0.5, 7.0]])
    """
    restore, p, b, out_dtype = _frame_inputs(points, box, "points")
    out = p.copy()
    out[:, :3] = _xyz_to_box_frame(p, b)
    return restore(out.astype(out_dtype, copy=False))


def _xyz_to_box_frame(xyz: np.ndarray, box: np.ndarray) -> np.ndarray:
    """(P, 3) float64 box-local xyz of validated ``xyz`` (P, 3+C) float and ``box`` (7,) float: the
    one implementation of the box frame (:func:`points_to_box_frame`, the gate's posing)."""
    c, s = math.cos(float(box[6])), math.sin(float(box[6]))
    d = np.asarray(xyz, np.float64)[:, :3] - np.asarray(box[:3], np.float64)
    out = np.empty((d.shape[0], 3))  # column by column: what np.stack built, without its overhead
    out[:, 0] = c * d[:, 0] + s * d[:, 1]
    out[:, 1] = -s * d[:, 0] + c * d[:, 1]
    out[:, 2] = d[:, 2]
    return out


def _xyz_from_box_frame(local: np.ndarray, box: np.ndarray) -> np.ndarray:
    """Inverse of :func:`_xyz_to_box_frame`: (P, 3) float64 scan-frame xyz of box-local ``local`` (P, 3+C)."""
    c, s = math.cos(float(box[6])), math.sin(float(box[6]))
    loc = np.asarray(local, np.float64)
    out = np.empty((loc.shape[0], 3))
    out[:, 0] = c * loc[:, 0] - s * loc[:, 1]
    out[:, 1] = s * loc[:, 0] + c * loc[:, 1]
    out[:, 2] = loc[:, 2]
    out += np.asarray(box[:3], np.float64)
    return out


def points_from_box_frame(local: Any, box: Any) -> Any:
    """World coordinates of box-local points: inverse of :func:`points_to_box_frame`.

    local: (N, 3+C) float — box-local xyz in metres, then C feature columns (copied untouched).
    box: (7,) float — ``[x, y, z, dx, dy, dz, yaw]``, docs/method.md §1.
    Returns (N, 3+C), float32 (float64 for float64 input); computed in float64.

    >>> import numpy as np
    >>> box = np.array([1.0, 0.0, 0.0, 4.0, 2.0, 1.0, np.pi / 2])
    >>> np.round(points_from_box_frame(np.array([[2, 0, 0.5, 7]], dtype=np.float32), box), 6).tolist()
    [[1.0, 2.0, 0.5, 7.0]]
    """
    restore, p, b, out_dtype = _frame_inputs(local, box, "local")
    out = p.copy()
    out[:, :3] = _xyz_from_box_frame(p, b)
    return restore(out.astype(out_dtype, copy=False))


# --------------------------------------------------------------------------------------------
# MMDetection3D bottom-centre boxes


def _mmdet_boxes(boxes: Any):
    _, restore = to_numpy(boxes, "boxes")
    arr = check_array(boxes, "boxes", shape=(None, None))
    if arr.shape[1] not in (7, 9):
        raise ValueError(f"boxes: expected shape (M, 7) or (M, 9), got {tuple(arr.shape)}")
    check_boxes(arr, "boxes", allow_extra=True)  # positive sizes
    return restore, arr


def boxes_to_bottom_center(boxes: Any) -> Any:
    """OpenPCDet centre boxes -> MMDetection3D ``LiDARInstance3DBoxes`` bottom-centre boxes.

    boxes: (M, 7) or (M, 9) float — ``[x, y, z, dx, dy, dz, yaw(, vx, vy)]``, z the centre.
    Returns the same shape, float64, with ``z - dz/2``; other columns (velocity too) unchanged.

    >>> import numpy as np
    >>> boxes_to_bottom_center(np.array([[1.0, 2.0, 1.0, 4.0, 2.0, 1.5, 0.0]])).tolist()
    [[1.0, 2.0, 0.25, 4.0, 2.0, 1.5, 0.0]]
    """
    restore, b = _mmdet_boxes(boxes)
    b[:, 2] -= 0.5 * b[:, 5]
    return restore(b)


def boxes_from_bottom_center(boxes: Any) -> Any:
    """MMDetection3D bottom-centre boxes -> OpenPCDet centre boxes (docs/method.md §1).

    boxes: (M, 7) or (M, 9) float — ``[x, y, z_bottom, dx, dy, dz, yaw(, vx, vy)]``.
    Returns the same shape, float64, with ``z_bottom + dz/2``; other columns unchanged.

    >>> import numpy as np
    >>> boxes_from_bottom_center(np.array([[1.0, 2.0, 0.25, 4.0, 2.0, 1.5, 0.0, 0.5, 0.0]])).tolist()
    [[1.0, 2.0, 1.0, 4.0, 2.0, 1.5, 0.0, 0.5, 0.0]]
    """
    restore, b = _mmdet_boxes(boxes)
    b[:, 2] += 0.5 * b[:, 5]
    return restore(b)
