"""Angles of Target Simulation (private; re-exported by :mod:`simfuse.simulation`): ray azimuth and
elevation, the viewpoint alignment of docs/method.md §3 steps 1-3, the ``heading="pseudo"`` turn, the
replacement size of step 6 and a box's angular extent (docs/method.md §1 conventions).
"""

from __future__ import annotations

from typing import Any, Optional, Tuple

import numpy as np

from .._angles import wrap_angle, wrap_angle1 as _wrap1
from .._median import median
from ..boxes import box_corners

__all__ = ["azimuth", "elevation", "box_angular_extent", "viewpoint_angles", "pseudo_heading_turn",
           "replacement_dims"]


def azimuth(v: Any) -> Any:
    """``atan2(v_y, v_x)`` of ``(..., 3)`` vectors.

    v: (..., 3) float — vectors. Returns (...) float64 radians.

    >>> import numpy as np
    >>> np.round(azimuth(np.array([[1.0, 1.0, 5.0], [0.0, -2.0, 0.0]])), 6).tolist()
    [0.785398, -1.570796]
    """
    v = np.asarray(v, dtype=np.float64)
    return np.arctan2(v[..., 1], v[..., 0])


def elevation(v: Any) -> Any:
    """``atan2(v_z, hypot(v_x, v_y))`` of ``(..., 3)`` vectors.

    v: (..., 3) float — vectors. Returns (...) float64 radians.

    >>> import numpy as np
    >>> round(float(elevation(np.array([3.0, 4.0, 5.0]))), 6)
    0.785398
    """
    v = np.asarray(v, dtype=np.float64)
    return np.arctan2(v[..., 2], np.hypot(v[..., 0], v[..., 1]))


def box_angular_extent(box: np.ndarray, centre: np.ndarray, origin: np.ndarray) -> Tuple[float, float]:
    """Largest ``|azimuth|`` and ``|elevation|`` offset (radians) of a box's 8 corners from the ray
    to ``centre``, seen from ``origin`` (docs/method.md §1 angle conventions); ``(pi, pi/2)`` when the
    origin lies inside the box's footprint.

    >>> ext = box_angular_extent(np.array([10.0, 0, 0, 2, 2, 2, 0]), np.array([10.0, 0, 0]), np.zeros(3))
    >>> [round(float(np.rad2deg(e)), 2) for e in ext]
    [6.34, 6.3]
    """
    return _box_angular_extent(np.asarray(box_corners(np.asarray(box, np.float64)[None]))[0], box, centre, origin)


def _box_angular_extent(corners: np.ndarray, box: np.ndarray, centre: np.ndarray,
                        origin: np.ndarray) -> Tuple[float, float]:
    """:func:`box_angular_extent` given the (8, 3) corners of ``box``."""
    rel = corners - origin
    c_ray = np.asarray(centre, np.float64) - origin
    loc = np.abs(np.asarray(origin[:2]) - box[:2])
    if np.hypot(*loc) <= 0.5 * np.hypot(box[3], box[4]):
        return float(np.pi), float(np.pi / 2)
    az = np.abs(wrap_angle(azimuth(rel) - azimuth(c_ray)))
    el = np.abs(elevation(rel) - elevation(c_ray))
    return float(az.max()), float(min(el.max(), np.pi / 2))


def viewpoint_angles(source_points: np.ndarray, source_origin: np.ndarray, target_points: Optional[np.ndarray],
                     target_box: np.ndarray, target_origin: np.ndarray, phi_max: float) -> Tuple[float, float]:
    """``(d_yaw, d_pitch)`` of docs/method.md §3 steps 1-3 (all arrays already validated, xyz only).

    ``mu_s`` = coordinate-wise median of the source points, ``mu_t`` = that of the target crop or
    the target box centre when the crop is empty or absent.

    source_points: (P, 3+C) float — source object points (xyz used), source sensor frame.
    source_origin: (3,) float — source sensor position.
    target_points: optional (Q, 3+C') float — the target crop (xyz used), or None.
    target_box: (7,) float — the target pseudo box ``[x, y, z, dx, dy, dz, yaw]``.
    target_origin: (3,) float — target sensor position.

    >>> import numpy as np
    >>> src = np.array([[10.0, 0.0, 0.0]])
    >>> box = np.array([0.0, 12.0, 0.0, 4.0, 2.0, 1.5, 0.0])
    >>> d_yaw, d_pitch = viewpoint_angles(src, np.zeros(3), None, box, np.zeros(3), phi_max=0.0)
    >>> round(d_yaw, 6), d_pitch  # the target ray is 90 degrees anticlockwise of the source ray
    (1.570796, 0.0)
    """
    mu_s = median(source_points[:, :3].astype(np.float64), axis=0)
    if target_points is None or target_points.shape[0] == 0:
        mu_t = target_box[:3].astype(np.float64)
    else:
        mu_t = median(target_points[:, :3].astype(np.float64), axis=0)
    v_s, v_t = mu_s - source_origin, mu_t - target_origin
    d_yaw = _wrap1(azimuth(v_t) - azimuth(v_s))
    d_pitch = float(np.clip(elevation(v_t) - elevation(v_s), -phi_max, phi_max))
    return d_yaw, d_pitch


def pseudo_heading_turn(yaw_t: float, yaw_s: float, d_yaw: float) -> Tuple[float, bool]:
    """``(rotation, flipped)`` of ``heading="pseudo"`` (docs/method.md §3 steps 1-2, D10): the source is
    turned by ``yaw_t - yaw_s`` or by ``yaw_t - yaw_s + pi``, whichever is closer to the ray
    alignment ``d_yaw`` (ties: the unflipped turn); ``flipped`` says it was the latter. Radians,
    wrapped to ``(-pi, pi]``.

    >>> rot, flipped = pseudo_heading_turn(0.0, 0.0, 3.0)
    >>> round(rot, 6), flipped
    (3.141593, True)
    """
    turn = _wrap1(yaw_t - yaw_s)
    flip = _wrap1(turn + np.pi)
    if abs(_wrap1(turn - d_yaw)) <= abs(_wrap1(flip - d_yaw)):
        return turn, False
    return flip, True


def replacement_dims(source: np.ndarray, pseudo: np.ndarray, box_dims: str) -> np.ndarray:
    """(3,) float64 — the replacement box's ``(dx, dy, dz)`` by ``SimulationConfig.box_dims``
    (docs/method.md §3 step 6, D-11.12): ``"source"``, ``"pseudo"`` or ``"mean"`` (per axis
    ``sqrt(source * pseudo)``). source, pseudo: (3,) float, metres. Always a new array.

    >>> replacement_dims(np.array([4.0, 2.0, 1.0]), np.array([1.0, 2.0, 4.0]), "mean").tolist()
    [2.0, 2.0, 2.0]
    """
    if box_dims == "source":
        return np.array(source, np.float64)
    if box_dims == "pseudo":
        return np.array(pseudo, np.float64)
    if box_dims == "mean":
        return np.sqrt(np.asarray(source, np.float64) * np.asarray(pseudo, np.float64))
    raise ValueError(f"box_dims: expected 'source', 'pseudo' or 'mean', got {box_dims!r}")
