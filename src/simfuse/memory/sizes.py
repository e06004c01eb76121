"""Statistical normalisation (SN) of the memory's source objects to the target's car size
(docs/method.md §2.3, D-25.12).

A memory of one dataset's cars carries that dataset's sizes into every replacement box (the box
takes the geometric mean of the source's and the pseudo box's size, docs/method.md §3 step 6) and
into the verified gate's size-consistency test. Across datasets the sizes differ by tens of
centimetres (KITTI cars 3.70 x 1.62 x 1.50 m median, aiMotive 4.74 x 2.01 x 1.55 m; nuScenes and
Waymo longer and wider than KITTI: Wang et al., "Train in Germany, Test in the USA", CVPR 2020).
SN — that paper's fix, and ST3D's ``normalize_object_size`` — moves every source box by a fixed
size residual ``(dl, dw, dh)`` and scales the points inside it with it: per axis of the box frame,
about the box centre, the centre lifted by ``dh / 2`` so the object keeps its ground contact.

- :func:`normalize_sizes` — one scan's points and boxes (for :func:`simfuse.gate.calibrate`'s
  source frames); :func:`normalize_sizes_naive` is its per-point reference;
- :func:`normalize_instances` — :class:`~simfuse.memory.SourceInstance` objects (for
  :meth:`ObjectMemory.build <simfuse.memory.ObjectMemory.build>`, e.g. from a gt database);
- :func:`size_residual` — ``mean(target dims) - mean(source dims)``; the target's dims may be
  its published statistics (SN's assumption) or the teacher's own pseudo boxes (no target label).
"""

from __future__ import annotations

import math
import warnings
from typing import Any, Iterable, Iterator, Tuple

import numpy as np

from .._validation import check_boxes, check_points
from ..boxes import points_from_box_frame, points_in_boxes_mask, points_to_box_frame
from ._config import SourceInstance

__all__ = ["size_residual", "normalize_sizes", "normalize_sizes_naive", "normalize_instances"]


def _check_res(size_res: Any) -> np.ndarray:
    try:
        res = np.asarray(size_res, np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise TypeError(f"size_res: expected 3 metres (dl, dw, dh), got {size_res!r}") from None
    if res.shape != (3,) or not np.isfinite(res).all():
        raise ValueError(f"size_res: expected 3 finite metres (dl, dw, dh), got {size_res!r}")
    return res


def size_residual(source_boxes: Any, target_boxes: Any) -> np.ndarray:
    """(3,) float64 — ``mean(target dims) - mean(source dims)``, metres: the SN residual that
    :func:`normalize_sizes` adds to every source box.

    source_boxes: (M, 7) float — the source's labelled boxes (docs/method.md §1);
    target_boxes: (M', 7) float — the target's boxes: its labels' statistics, or the teacher's
    pseudo boxes when the target has no label. Both need at least one box.

    >>> size_residual([[0, 0, 0, 4.0, 2.0, 1.5, 0]], [[0, 0, 0, 4.5, 2.0, 1.6, 0], [0, 0, 0, 4.3, 1.8, 1.4, 1]]).round(2).tolist()
    [0.4, -0.1, 0.0]
    """
    src = check_boxes(source_boxes, "source_boxes")
    tgt = check_boxes(target_boxes, "target_boxes")
    for name, b in (("source_boxes", src), ("target_boxes", tgt)):
        if b.shape[0] == 0:
            raise ValueError(f"{name}: expected at least one box to take the mean size of, got 0")
    return tgt[:, 3:6].astype(np.float64).mean(0) - src[:, 3:6].astype(np.float64).mean(0)


def _scale_one(points: np.ndarray, box: np.ndarray, res: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """The points of one scan (or one instance) with ``box``'s object scaled to ``dims + res``;
    returns (points, new box). Background points the grown box now covers are dropped (they would
    sit inside the object)."""
    inside = points_in_boxes_mask(points, box[None])[0]
    new_box = box.astype(np.float64).copy()
    new_box[3:6] = box[3:6] + res
    new_box[2] = box[2] + res[2] / 2.0
    local = np.asarray(points_to_box_frame(points[inside], box), np.float64)
    local[:, :3] *= new_box[3:6] / box[3:6]
    out = points.copy()
    out[inside] = np.asarray(points_from_box_frame(local, new_box), np.float64).astype(points.dtype)
    if (res > 0).any():
        covered = points_in_boxes_mask(out, new_box[None])[0] & ~inside
        out = out[~covered]
    return out, new_box


def _skip_warning(n: int, res: np.ndarray) -> None:
    warnings.warn(f"normalize_sizes: {n} box(es) would get a size <= 0 with size_res {res.round(3).tolist()}; "
                  "they are left at their own size", UserWarning, stacklevel=3)


def normalize_sizes(points: Any, boxes: Any, size_res: Any) -> Tuple[np.ndarray, np.ndarray]:
    """SN of one scan: every box's ``(dx, dy, dz)`` plus ``size_res``, the points inside it scaled
    with it per axis of the box frame about its centre, the centre lifted by ``size_res[2] / 2``;
    background points a grown box now covers are dropped. A box whose new size would not be
    positive is left as it is (a ``UserWarning`` counts them).

    points: (N, 3+C) float32 — xyz in metres, then C features (kept per point);
    boxes: (M, 7) float — ``[x, y, z, dx, dy, dz, yaw]`` (docs/method.md §1), boxes processed in
    order; size_res: (3,) float — metres, :func:`size_residual`.
    Returns ``(points (N', 3+C) float32, boxes (M, 7) float64)``, new arrays.

    >>> pts = np.array([[1.0, 0.5, 0.25, 0.7]], np.float32)       # in a 4 x 2 x 1 box at the origin
    >>> p, b = normalize_sizes(pts, [[0, 0, 0.5, 4, 2, 1, 0.0]], (-2.0, -1.0, 0.0))
    >>> p.tolist(), b.tolist()
    ([[0.5, 0.25, 0.25, 0.699999988079071]], [[0.0, 0.0, 0.5, 2.0, 1.0, 1.0, 0.0]])
    """
    p = check_points(points, "points")
    b = check_boxes(boxes, "boxes").astype(np.float64)
    res = _check_res(size_res)
    skipped = 0
    for k in range(b.shape[0]):
        if (b[k, 3:6] + res <= 0).any():
            skipped += 1
            continue
        p, b[k] = _scale_one(p, b[k], res)
    if skipped:
        _skip_warning(skipped, res)
    return p, b


def normalize_sizes_naive(points: Any, boxes: Any, size_res: Any) -> Tuple[np.ndarray, np.ndarray]:
    """Per-point reference of :func:`normalize_sizes` (independent arithmetic: explicit cos / sin,
    one point at a time; same inputs and outputs, no warning)."""
    p = [list(map(float, row)) for row in np.asarray(points, np.float32)]
    b = [list(map(float, row)) for row in np.asarray(boxes, np.float64).reshape(-1, 7)]
    res = [float(v) for v in np.asarray(size_res, np.float64).reshape(3)]
    for k, (x, y, z, dx, dy, dz, yaw) in enumerate(b):
        new = [dx + res[0], dy + res[1], dz + res[2]]
        if min(new) <= 0:
            continue
        c, s = math.cos(yaw), math.sin(yaw)
        zc = z + res[2] / 2.0
        inside_before, kept = [], []
        for row in p:
            u, v, w = row[0] - x, row[1] - y, row[2] - z
            lx, ly, lz = c * u + s * v, -s * u + c * v, w
            inside = abs(lx) <= dx / 2 and abs(ly) <= dy / 2 and abs(lz) <= dz / 2
            if inside:
                lx, ly, lz = lx * new[0] / dx, ly * new[1] / dy, lz * new[2] / dz
                # the scan stays float32 between boxes, as the fast path's
                row = [float(np.float32(x + c * lx - s * ly)), float(np.float32(y + s * lx + c * ly)),
                       float(np.float32(zc + lz))] + row[3:]
            inside_before.append(inside)
            kept.append(row)
        p = []
        for row, was in zip(kept, inside_before):
            if not was and max(res) > 0:
                u, v, w = row[0] - x, row[1] - y, row[2] - zc
                lx, ly = c * u + s * v, -s * u + c * v
                if abs(lx) <= new[0] / 2 and abs(ly) <= new[1] / 2 and abs(w) <= new[2] / 2:
                    continue
            p.append(row)
        b[k] = [x, y, zc] + new + [yaw]
    cols = np.asarray(points).shape[1] if np.asarray(points).ndim == 2 else 3
    return np.asarray(p, np.float32).reshape(-1, cols), np.asarray(b, np.float64).reshape(-1, 7)


def normalize_instances(instances: Iterable[SourceInstance], size_res: Any) -> Iterator[SourceInstance]:
    """SN of memory instances (:func:`normalize_sizes` applied to each instance's own box):
    ``points`` and, when set, ``context`` scaled with the box; frame, index, label and origin kept.
    An instance whose new size would not be positive is yielded unchanged (one ``UserWarning`` at
    the end counts them).

    instances: iterable of :class:`SourceInstance`; size_res: (3,) float — metres.

    >>> inst = SourceInstance(np.float32([[0.5, 0.2, 0.1, 0.4]]), np.array([0, 0, 0, 4.0, 2.0, 1.5, 0]), 1,
    ...                       np.zeros(3), "000001", 0)
    >>> out = next(normalize_instances([inst], (2.0, 0.0, 0.0)))
    >>> out.box.tolist(), out.points[:, :3].tolist()
    ([0.0, 0.0, 0.0, 6.0, 2.0, 1.5, 0.0], [[0.75, 0.20000000298023224, 0.10000000149011612]])
    """
    res = _check_res(size_res)
    skipped = 0
    for inst in instances:
        if not isinstance(inst, SourceInstance):
            raise TypeError(f"instances: expected SourceInstance items, got {type(inst).__name__}")
        box = check_boxes(np.asarray(inst.box, np.float64).reshape(1, -1), "instance.box")[0].astype(np.float64)
        if (box[3:6] + res <= 0).any():
            skipped += 1
            yield inst
            continue
        pts, new_box = _scale_one(check_points(inst.points, "instance.points"), box, res)
        ctx = inst.context
        if ctx is not None:
            ctx, _ = _scale_one(check_points(ctx, "instance.context"), box, res)
        yield inst._replace(points=pts, box=new_box, context=ctx)
    if skipped:
        _skip_warning(skipped, res)
