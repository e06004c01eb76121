"""Optional filters on inserted points, beyond the paper (off by default; issue 4 item 4).

- :class:`BeamPattern` keeps only points whose elevation, seen from the target sensor, lies near
  one of the target sensor's beam elevations — a 64-beam source object inserted into a 32-beam
  target scan then shows 32-beam rings.
- :class:`Visibility` keeps only the points a LiDAR at the target origin could return: per
  angular cell (about the sensor's resolution) the nearest point and those within ``depth_tol``
  behind it (an angular z-buffer; one return per ray). It removes the far side of a source
  object seen from another angle.

Both act on the points of one simulated object, in the target scan's frame; both have a slow
reference (``*_naive``) beside them. Whether they help is measured in
``studies/repair_quality/repair_quality.py`` before any preset turns them on.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Tuple

import numpy as np

from .._validation import check_array, check_points, check_positive, check_vector

__all__ = ["BeamPattern", "Visibility", "beam_pattern_mask", "beam_pattern_mask_naive", "visibility_mask",
           "visibility_mask_naive"]


@dataclass(frozen=True)
class BeamPattern:
    """The target sensor's beam elevations (radians, in the scan's gravity-aligned frame) and the
    tolerance a point's elevation may differ from the nearest beam.

    >>> import numpy as np
    >>> p = BeamPattern(elevations=np.deg2rad([2.0, -1.0, 0.0]))
    >>> np.round(np.rad2deg(p.elevations), 6).tolist(), round(float(np.rad2deg(p.tolerance)), 6)  # sorted
    ([-1.0, 0.0, 2.0], 0.15)
    """

    elevations: Tuple[float, ...]
    """Beam elevation angles in radians (any order)."""
    tolerance: float = float(np.deg2rad(0.15))
    """Half-width of the kept band around each beam. Default: about half the 1/3 deg spacing of
    the HDL-64E's upper block (the densest sensor here)."""

    def __post_init__(self) -> None:
        el = check_array(np.asarray(self.elevations, dtype=np.float64).reshape(-1), "elevations", shape=(None,))
        if el.size == 0 or np.any(np.abs(el) > np.pi / 2):
            raise ValueError(f"elevations: expected at least one angle in [-pi/2, pi/2] radians, got {el.size} values")
        object.__setattr__(self, "elevations", tuple(float(v) for v in np.sort(el)))
        object.__setattr__(self, "tolerance", check_positive(self.tolerance, "tolerance"))


@dataclass(frozen=True)
class Visibility:
    """Angular z-buffer parameters (radians, metres).

    >>> v = Visibility(depth_tol=0.3)
    >>> v.depth_tol, round(float(v.az_resolution), 6)
    (0.3, 0.006109)
    """

    az_resolution: float = float(np.deg2rad(0.35))
    """Azimuth cell size: one OS1-64 step (360 deg / 1024)."""
    el_resolution: float = float(np.deg2rad(0.7))
    """Elevation cell size: one OS1-64 beam spacing (45 deg / 63)."""
    depth_tol: float = 0.15
    """Points up to this far behind the nearest point of their cell are kept (range noise and
    surfaces seen at grazing angles)."""

    def __post_init__(self) -> None:
        for name in ("az_resolution", "el_resolution", "depth_tol"):
            object.__setattr__(self, name, check_positive(getattr(self, name), name))


def _angles(points: np.ndarray, origin: np.ndarray):
    v = points[:, :3].astype(np.float64) - origin
    rng = np.linalg.norm(v, axis=1)
    az = np.arctan2(v[:, 1], v[:, 0])
    el = np.arctan2(v[:, 2], np.hypot(v[:, 0], v[:, 1]))
    return az, el, rng


def beam_pattern_mask(points: Any, origin: Any, pattern: BeamPattern) -> np.ndarray:
    """(N,) bool — points within ``pattern.tolerance`` of a beam elevation seen from ``origin``.

    points: (N, 3+C) float — xyz in metres, then features; origin: (3,) float.

    >>> import numpy as np
    >>> pts = np.float32([[10, 0, 0], [10, 0, 0.1746], [10, 0, 0.0873]])  # elevations 0, 1 and 0.5 deg
    >>> beam_pattern_mask(pts, np.zeros(3), BeamPattern(np.deg2rad([0.0, 0.5]), np.deg2rad(0.2))).tolist()
    [True, False, True]
    """
    pts = check_points(points, "points")
    o = check_vector(origin, "origin")
    if not isinstance(pattern, BeamPattern):
        raise TypeError(f"pattern: expected a BeamPattern, got {type(pattern).__name__}")
    _, el, _ = _angles(pts, o)
    beams = np.asarray(pattern.elevations)
    j = np.clip(np.searchsorted(beams, el), 1, max(1, beams.size - 1))
    lo = beams[np.maximum(j - 1, 0)]
    hi = beams[np.minimum(j, beams.size - 1)]
    d = np.minimum(np.abs(el - lo), np.abs(el - hi))
    return d <= pattern.tolerance


def beam_pattern_mask_naive(points: Any, origin: Any, pattern: BeamPattern) -> np.ndarray:
    """Reference for :func:`beam_pattern_mask`: distance to every beam, minimum.

    points: (N, 3+C) float — xyz in metres, then features; origin: (3,) float. Returns (N,) bool.

    >>> import numpy as np
    >>> pts = np.float32([[10, 0, 0], [10, 0, 0.1746], [10, 0, 0.0873]])
    >>> beam_pattern_mask_naive(pts, np.zeros(3), BeamPattern(np.deg2rad([0.0, 0.5]), np.deg2rad(0.2))).tolist()
    [True, False, True]
    """
    pts = check_points(points, "points")
    o = check_vector(origin, "origin")
    _, el, _ = _angles(pts, o)
    return np.array([min(abs(e - b) for b in pattern.elevations) <= pattern.tolerance for e in el], dtype=bool)


def visibility_mask(points: Any, origin: Any, visibility: Visibility) -> np.ndarray:
    """(N,) bool — points a LiDAR at ``origin`` could return (angular z-buffer, see module doc).

    points: (N, 3+C) float — xyz in metres, then features; origin: (3,) float.

    >>> import numpy as np
    >>> pts = np.float32([[10, 0, 0], [12, 0, 0], [10.1, 0, 0], [0, 10, 0]])  # the 2nd is hidden by the 1st
    >>> visibility_mask(pts, np.zeros(3), Visibility()).tolist()
    [True, False, True, True]
    """
    pts = check_points(points, "points")
    o = check_vector(origin, "origin")
    if not isinstance(visibility, Visibility):
        raise TypeError(f"visibility: expected a Visibility, got {type(visibility).__name__}")
    if pts.shape[0] == 0:
        return np.zeros(0, bool)
    az, el, rng = _angles(pts, o)
    ia = np.floor((az + np.pi) / visibility.az_resolution).astype(np.int64)
    ie = np.floor((el + np.pi / 2) / visibility.el_resolution).astype(np.int64)
    cell = ia * (int(np.ceil(np.pi / visibility.el_resolution)) + 2) + ie
    uniq, inv = np.unique(cell, return_inverse=True)
    nearest = np.full(uniq.size, np.inf)
    np.minimum.at(nearest, inv, rng)
    return rng <= nearest[inv] + visibility.depth_tol


def visibility_mask_naive(points: Any, origin: Any, visibility: Visibility) -> np.ndarray:
    """Reference for :func:`visibility_mask`: compare every pair of points.

    points: (N, 3+C) float — xyz in metres, then features; origin: (3,) float. Returns (N,) bool.

    >>> import numpy as np
    >>> pts = np.float32([[10, 0, 0], [12, 0, 0], [10.1, 0, 0], [0, 10, 0]])
    >>> visibility_mask_naive(pts, np.zeros(3), Visibility()).tolist()
    [True, False, True, True]
    """
    pts = check_points(points, "points")
    o = check_vector(origin, "origin")
    az, el, rng = _angles(pts, o)
    ia = np.floor((az + np.pi) / visibility.az_resolution)
    ie = np.floor((el + np.pi / 2) / visibility.el_resolution)
    keep = np.ones(pts.shape[0], bool)
    for i in range(pts.shape[0]):
        for j in range(pts.shape[0]):
            if ia[i] == ia[j] and ie[i] == ie[j] and rng[j] + visibility.depth_tol < rng[i]:
                keep[i] = False
                break
    return keep
