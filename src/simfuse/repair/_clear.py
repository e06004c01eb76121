"""Clearing the raw non-ground points inside the replacement box (beyond Eq. 6; issue 11 item 3,
docs/decisions.md D-11.8).

docs/method.md §3 step 9 (Eq. 6) removes only the raw points inside the *pseudo* box. The replacement
box takes the source object's size (step 6) and, with the verified gate, a registered centre, so
it often reaches past the pseudo box: the raw points of a neighbour, of clutter, or of the real
object's own part the pseudo box missed then stay inside the new label box beside the inserted
object. With :class:`ClearReplacement` the repair also removes the raw points inside the
replacement box that stand higher than ``ground_margin`` above the local ground; the ground
stays (the inserted object stands on it, as in the target's real scans).

The ground under a replacement box is the scan's own: a low quantile (``ground_quantile``) of the
heights of the raw points in the box's footprint grown by ``grow`` on every side, from ``grow``
below the box's bottom face up to its top — the same estimator :func:`simfuse.gate.calibrate`
seeds its background boxes with. Fewer than ``min_points`` points there: the box's bottom face
(the teacher's, docs/method.md §3 step 4) is the ground. Each edited object records its region as
``(box, floor)`` (:attr:`ScanEdit.clear_regions`), so a training loop replays exactly the points
the refresh removed, without re-estimating anything.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from .._validation import check_array, check_boxes, check_fraction, check_int, check_points, check_positive
from ..boxes import points_in_boxes_mask

__all__ = ["ClearReplacement", "clear_regions", "clear_mask", "clear_mask_naive"]


@dataclass(frozen=True)
class ClearReplacement:
    """Settings of the extra clearing inside replacement boxes (module docstring). Frozen; validated.

    >>> c = ClearReplacement()
    >>> c.ground_margin, c.ground_quantile, c.grow, c.min_points
    (0.2, 0.05, 1.0, 5)
    """

    ground_margin: float = 0.2
    """Metres: raw points less than this above the local ground are ground and stay. The verified
    gate's ``VerifiedGate.ground_margin`` (the same notion: ground is not the object)."""
    ground_quantile: float = 0.05
    """The ground height is this quantile of the footprint's point heights (the 5 % of
    :func:`simfuse.gate.calibrate`'s background seeding: robust to a few returns below the road)."""
    grow: float = 1.0
    """Metres: the footprint is the replacement box grown by this on every side (so the ground
    beside the object is seen even where the object hides the ground under it), and the column
    starts this far below the box's bottom face (a box that floats stays above its ground). Chosen,
    not tuned: about one emulated-teacher centre error (~0.5 m) plus margin."""
    min_points: int = 5
    """Fewer raw points than this in the footprint: the box's bottom face is the ground (the count
    :func:`simfuse.gate.calibrate`'s background seeding requires)."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "ground_margin",
                           check_positive(self.ground_margin, "clear_replacement.ground_margin", allow_zero=True))
        object.__setattr__(self, "ground_quantile",
                           check_fraction(self.ground_quantile, "clear_replacement.ground_quantile"))
        object.__setattr__(self, "grow", check_positive(self.grow, "clear_replacement.grow", allow_zero=True))
        object.__setattr__(self, "min_points", check_int(self.min_points, "clear_replacement.min_points", minimum=1))


def clear_regions(points: Any, boxes: Any, config: ClearReplacement = ClearReplacement()) -> np.ndarray:
    """The clear region of each replacement box: the box and the floor above which raw points go.

    points: (N, 3+C) float32 — the raw target scan (before any clearing)
    boxes: (E, 7) float — replacement boxes (docs/method.md §1)
    returns (E, 8) float64 — each box's 7 values, then its floor z (ground estimate + margin)

    >>> import numpy as np
    >>> ground = np.c_[np.random.default_rng(0).uniform(-3, 3, (200, 2)), np.full(200, -1.7)].astype(np.float32)
    >>> round(float(clear_regions(ground, np.array([[0.0, 0, -1.0, 4, 2, 1.5, 0]]))[0, 7]), 3)  # ground -1.7, + 0.2
    -1.5
    """
    pts = check_points(points, "points")
    bx = check_boxes(boxes, "boxes")
    if not isinstance(config, ClearReplacement):
        raise TypeError(f"config: expected a ClearReplacement, got {type(config).__name__}")
    out = np.zeros((bx.shape[0], 8))
    out[:, :7] = bx
    if bx.shape[0] == 0:
        return out
    bottom = bx[:, 2] - bx[:, 5] / 2
    column = bx.copy()
    column[:, 3:5] += 2.0 * config.grow
    column[:, 5] += config.grow
    column[:, 2] -= config.grow / 2  # from grow below the bottom face up to the top face
    masks = points_in_boxes_mask(pts, column)
    for e in range(bx.shape[0]):
        z = pts[masks[e], 2].astype(np.float64)
        ground = float(np.quantile(z, config.ground_quantile)) if z.size >= config.min_points else float(bottom[e])
        out[e, 7] = ground + config.ground_margin
    return out


def check_regions(regions: Any, n: int, name: str) -> np.ndarray:
    """Validate (E, 8) clear regions (finite, positive box sizes)."""
    reg = check_array(regions, name, shape=(n, 8))
    if n:
        check_boxes(reg[:, :7], f"{name}[:, :7]")
    return reg


def clear_mask(points: Any, regions: Any) -> np.ndarray:
    """Which raw points a set of clear regions removes: inside a region's box and above its floor.

    points: (N, 3+C) float — xyz in metres, then C feature columns (ignored)
    regions: (E, 8) float — boxes (docs/method.md §1) then floor z, as :func:`clear_regions` returns
    returns (N,) bool — True where some region removes the point

    >>> import numpy as np
    >>> pts = np.float32([[0, 0, -1.6], [0, 0, -1.0], [5, 0, -1.0]])  # ground, in the box, outside it
    >>> clear_mask(pts, [[0, 0, -1.0, 4, 2, 1.5, 0, -1.5]]).tolist()
    [False, True, False]
    """
    pts = check_points(points, "points")
    reg = check_array(regions, "regions", shape=(None, 8))
    check_regions(reg, reg.shape[0], "regions")
    if reg.shape[0] == 0 or pts.shape[0] == 0:
        return np.zeros(pts.shape[0], bool)
    inside = points_in_boxes_mask(pts, reg[:, :7])
    above = pts[None, :, 2].astype(np.float64) > reg[:, 7:8]
    return np.any(inside & above, axis=0)


def clear_mask_naive(points: Any, regions: Any) -> np.ndarray:
    """Reference for :func:`clear_mask`: one point and one region at a time (docs/method.md §1 in-box
    test written out, same float64 operation order, so results are identical).

    points: (N, 3+C) float; regions: (E, 8) float. Returns (N,) bool.

    >>> import numpy as np
    >>> pts = np.float32([[0, 0, -1.6], [0, 0, -1.0], [5, 0, -1.0]])
    >>> clear_mask_naive(pts, [[0, 0, -1.0, 4, 2, 1.5, 0, -1.5]]).tolist()
    [False, True, False]
    """
    pts = check_points(points, "points", dtype=np.float64)
    reg = check_array(regions, "regions", shape=(None, 8))
    out = np.zeros(pts.shape[0], bool)
    for r in reg:
        c, s = np.cos(r[6]), np.sin(r[6])
        for i in range(pts.shape[0]):
            ddx, ddy = pts[i, 0] - r[0], pts[i, 1] - r[1]
            lx, ly, lz = ddx * c + ddy * s, ddy * c - ddx * s, pts[i, 2] - r[2]
            if abs(lx) <= 0.5 * r[3] and abs(ly) <= 0.5 * r[4] and abs(lz) <= 0.5 * r[5] and pts[i, 2] > r[7]:
                out[i] = True
    return out
