"""Target Simulation of one pseudo object, docs/method.md §3 steps 1-8 (private; re-exported by
:mod:`simfuse.simulation`).
"""

from __future__ import annotations

from typing import Any, Optional, Sequence

import numpy as np

from .._angles import wrap_angle, wrap_angle1 as _wrap1
from .._validation import check_box, check_points, check_vector
from ..boxes import _box_corners, _points_in_boxes_mask_checked
from ._config import _D, SimulatedObject, SimulationConfig
from ._viewpoint import (_box_angular_extent, azimuth, elevation, pseudo_heading_turn, replacement_dims,
                         viewpoint_angles)

__all__ = ["simulate_target"]


def _rz(t: float) -> np.ndarray:
    c, s = np.cos(t), np.sin(t)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _rx(t: float) -> np.ndarray:
    c, s = np.cos(t), np.sin(t)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def simulate_target(
    box: Any,
    source_instance: Any,
    origins: Sequence[Any],
    *,
    target_points: Any = None,
    config: SimulationConfig = SimulationConfig(),
) -> SimulatedObject:
    """Target Simulation of one pseudo object (docs/method.md §3 steps 1-8, Eq. 4-5).

    box: (7,) float — the target pseudo box ``b_t`` (docs/method.md §1 convention)
    source_instance: a :class:`~simfuse.memory.SourceInstance` (or anything with ``points (P, 3+C)``
        — the points inside the source box, source sensor frame — and ``box (7,)``)
    origins: ``(source_origin, target_origin)``, each (3,) float — the sensor positions in the
        source and target frames
    target_points: optional (Q, 3+C') float — the target crop ``O_t`` (for its median; the box
        centre is used when absent or empty)
    config: :class:`SimulationConfig`

    Returns a :class:`SimulatedObject`; its ``points`` keep the source's feature columns.

    Example:
        >>> import numpy as np
        >>> from simfuse.memory import SourceInstance
        >>> src = SourceInstance(points=np.array([[10.0, 0.0, -1.0, 0.5], [10.5, 0.5, -0.5, 0.4]], np.float32),
        ...                      box=np.array([10.2, 0.2, -0.8, 4.0, 1.8, 1.5, 0.0]), label=1,
        ...                      origin=np.zeros(3), frame_id="s", box_index=0)
        >>> out = simulate_target(np.array([0.0, 12.0, -0.9, 4.2, 1.9, 1.4, 1.6]), src, (np.zeros(3), np.zeros(3)))
        >>> out.box[:2].tolist(), out.points.shape
        ([0.0, 12.0], (2, 4))
    """
    b_t = check_box(box, "box")
    if not hasattr(source_instance, "points") or not hasattr(source_instance, "box"):
        raise TypeError(f"source_instance: expected a SourceInstance (points, box, ...), got {type(source_instance).__name__}")
    pts_s = check_points(source_instance.points, "source_instance.points")
    if pts_s.shape[0] == 0:
        raise ValueError("source_instance.points: expected at least one point, got an empty (0, 3+C) array")
    b_s = check_box(source_instance.box, "source_instance.box")
    if not isinstance(origins, (tuple, list)) or len(origins) != 2:
        raise ValueError("origins: expected a pair (source_origin, target_origin) of (3,) arrays")
    o_s = check_vector(origins[0], "origins[0]")
    o_t = check_vector(origins[1], "origins[1]")
    tgt = None if target_points is None else check_points(target_points, "target_points")
    if not isinstance(config, SimulationConfig):
        raise TypeError(f"config: expected a SimulationConfig, got {type(config).__name__}")
    return _simulate(b_t, pts_s, b_s, o_s, o_t, tgt, config)


def _simulate(b_t: np.ndarray, pts_s: np.ndarray, b_s: np.ndarray, o_s: np.ndarray, o_t: np.ndarray,
              tgt: Optional[np.ndarray], config: SimulationConfig) -> SimulatedObject:
    """:func:`simulate_target` on validated inputs, for internal callers that hold them: ``b_t``,
    ``b_s`` (7,) float64 boxes (finite, sizes > 0); ``pts_s`` (P, 3+C) float32, P >= 1, finite;
    ``o_s``, ``o_t`` (3,) float64; ``tgt`` None or (Q, 3+C') float32, finite. Reads its inputs only."""
    d_yaw, d_pitch = viewpoint_angles(pts_s, o_s, tgt, b_t, o_t, config.phi_max)
    if config.heading == "pseudo":
        d_yaw = pseudo_heading_turn(b_t[6], b_s[6], d_yaw)[0]
    x, y, z, h = b_t[0], b_t[1], b_t[2], b_t[5]
    c_s, yaw_s = b_s[:3], b_s[6]
    dims = replacement_dims(b_s[3:6], b_t[3:6], config.box_dims)
    scale = dims / b_s[3:6] if (config.box_dims != "source" and config.fit == "scale") else np.ones(3)
    # Step 4: target BEV centre and bottom face, the replacement height (the source's by default).
    c = np.array([x, y, z - h / 2.0 + dims[2] / 2.0])
    # Step 5 (Eq. 5): p' = c + Rz(yaw_s + d_yaw) Rx(d_pitch) S Rz(-yaw_s) (p - c_s), S = diag(scale)
    # in the source box frame (the identity unless the points are fitted to another size).
    rot = _rz(yaw_s + d_yaw) @ _rx(d_pitch) @ np.diag(scale) @ _rz(-yaw_s)
    aligned = pts_s.copy()
    aligned[:, :3] = ((pts_s[:, :3].astype(np.float64) - c_s) @ rot.T + c).astype(np.float32)
    # Step 6: replacement box.
    # With heading="pseudo" the label keeps the teacher's heading exactly, also when the points were
    # turned by the flipped angle (a box is the same solid under yaw + pi).
    yaw_new = _wrap1(b_t[6]) if config.heading == "pseudo" else _wrap1(yaw_s + d_yaw)
    new_box = np.array([x, y, c[2], dims[0], dims[1], dims[2], yaw_new])
    # Step 7: angular filter around the centre ray seen from the target origin.
    rays = aligned[:, :3].astype(np.float64) - o_t
    c_ray = c - o_t
    az = np.abs(wrap_angle(azimuth(rays) - azimuth(c_ray)))
    el = np.abs(elevation(rays) - elevation(c_ray))
    tau_az, tau_el = config.tau_az, config.tau_el
    if config.cone == "box":
        ext_az, ext_el = _box_angular_extent(_box_corners(new_box[None, :])[0], new_box, c, o_t)
        tau_az, tau_el = max(tau_az, ext_az + _D), max(tau_el, ext_el + _D)
    keep = (az <= tau_az) & (el <= tau_el)
    filtered = int(keep.sum()) >= config.n_min
    kept = aligned[keep] if filtered else aligned
    # Step 8: crop to the replacement box, on the float32 points we return, so that every returned
    # point passes the in-box test; a source point lying on a face may round just outside and go.
    inside = _points_in_boxes_mask_checked(kept, new_box[None, :])[0]  # both built from validated input
    return SimulatedObject(
        points=np.ascontiguousarray(kept[inside]),
        box=new_box,
        d_yaw=d_yaw,
        d_pitch=d_pitch,
        filtered=bool(filtered),
        n_aligned=int(pts_s.shape[0]),
        dims_scale=tuple(float(v) for v in scale),
    )
