"""Target Simulation: pose a retrieved source object as the target sensor would have seen it.

method.md §3 steps 1-8 (paper §III-C). Given a target pseudo box, its crop and a source entry of
the Object Memory, :func:`simulate_target` returns the aligned, view-filtered, cropped source
points and the replacement box. The scan-level replacement (step 9, Eq. 6) lives in
:mod:`simfuse.repair`.

Conventions: angles in radians (method.md §1); azimuth ``atan2(v_y, v_x)``, elevation
``atan2(v_z, hypot(v_x, v_y))``; angle differences wrapped to ``(-pi, pi]``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any, Mapping, NamedTuple, Optional, Sequence, Tuple

import numpy as np

from .._angles import wrap_angle, wrap_angle1 as _wrap1
from .._median import median
from .._validation import check_box, check_int, check_points, check_positive, check_vector
from ..boxes import _box_corners, _points_in_boxes_mask_checked, box_corners
from ._resample import Resample, ScanRays, resample_to_scan, scan_rays

__all__ = [
    "SimulationConfig",
    "SIMULATION_PRESETS",
    "simulation_preset",
    "SimulatedObject",
    "simulate_target",
    "viewpoint_angles",
    "pseudo_heading_turn",
    "replacement_dims",
    "wrap_angle",
    "azimuth",
    "elevation",
    "Resample",
    "ScanRays",
    "scan_rays",
    "resample_to_scan",
    "box_angular_extent",
]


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


@dataclass(frozen=True)
class SimulationConfig:
    """Parameters of Target Simulation (method.md §3). Radians and points; frozen, validated.

    The paper calls all four task-specific and gives no values; method.md asks for presets per
    platform pair measured on the synthetic benchmark. Until that study (issue 4's repair-quality
    benchmark) has run, the defaults below are PROVISIONAL and chosen to change as little as
    possible: a wide cone, the cross-dataset ``phi_max = 0``.

    >>> import numpy as np
    >>> cfg = SimulationConfig(tau_az=float(np.deg2rad(20)), n_min=4)
    >>> round(float(np.rad2deg(cfg.tau_az)), 6), cfg.n_min, cfg.phi_max, cfg.heading
    (20.0, 4, 0.0, 'aligned')
    """

    tau_az: float = float(np.deg2rad(15.0))
    """Azimuth half-width of the kept cone around the centre ray (step 7). PROVISIONAL: 15 deg
    is wider than a 5 m car seen from 10 m (~14 deg half-width), so the filter trims only
    stray points until a measured preset replaces it."""
    tau_el: float = float(np.deg2rad(15.0))
    """Elevation half-width of the kept cone (step 7). PROVISIONAL, as ``tau_az``."""
    n_min: int = 8
    """Fewer survivors than this and the filter is skipped, all aligned points are kept (step 7).
    PROVISIONAL."""
    phi_max: float = 0.0
    """Bound of the pitch correction ``d_pitch`` (step 3); 0 disables it, the cross-dataset default
    of method.md §3. Cross-platform presets set it."""
    cone: str = "fixed"
    """How wide the angular filter of step 7 is. ``"fixed"`` (method.md §3, the paper): half-widths
    ``tau_az`` / ``tau_el``. ``"box"`` (beyond the paper, issue 11 item 5): each half-width grows
    to at least the replacement box's own angular half-extent seen from the target origin, plus
    1 deg, so a near object is not cut to its middle (a fixed 15 deg kept 34 of 303 points of a
    real car 4 m away)."""
    heading: str = "aligned"
    """Where the replacement heading comes from. ``"aligned"`` (method.md §3 steps 2, 5, 6, the
    paper): the source heading rotated by the ray azimuth difference, ``yaw_s + d_yaw``.
    ``"pseudo"`` (beyond the paper, off by default): the replacement box takes the pseudo box's own
    heading; the source points are rotated by ``yaw_t - yaw_s`` or ``yaw_t - yaw_s + pi``,
    whichever is closer to ``d_yaw`` (so the side the source sensor saw still faces the target
    sensor as well as it can; the box is the same solid either way). Measured in
    benchmarks/repair_quality.py (docs/decisions.md D10)."""

    box_dims: str = "source"
    """The replacement box's size (step 6). ``"source"`` (method.md §3 step 6, the paper): the
    retrieved source box's ``(dx, dy, dz)``. ``"pseudo"`` (beyond the paper, issue 11): the pseudo
    box's own size; ``"mean"``: the per-axis geometric mean of the two. With either, the source
    points are fitted to the kept size as ``fit`` says. Measured in
    benchmarks/repair_quality.py (docs/decisions.md D-11.12)."""
    fit: str = "scale"
    """How the source points are fitted to a replacement box whose size is not the source's (only
    used when ``box_dims != "source"``). ``"scale"``: the points are rescaled per axis of the
    source box frame by ``new_dims / source_dims`` before posing (an anisotropic stretch, reported
    in :attr:`SimulatedObject.dims_scale`; with the verified gate's ``size_tol = 0.25`` each factor
    lies within ``exp(+-0.25)``, and ``"mean"`` halves that in log space). ``"crop"``: no
    rescaling; the posed source keeps its own size and step 8 crops it to the kept box (a larger
    source loses its ends, a smaller one leaves the box partly empty)."""

    def __post_init__(self) -> None:
        if self.box_dims not in ("source", "pseudo", "mean"):
            raise ValueError(f"config.box_dims: expected 'source', 'pseudo' or 'mean', got {self.box_dims!r}")
        if self.fit not in ("scale", "crop"):
            raise ValueError(f"config.fit: expected 'scale' or 'crop', got {self.fit!r}")
        for name in ("tau_az", "tau_el"):
            v = check_positive(getattr(self, name), f"config.{name}")
            if v > np.pi:
                raise ValueError(f"config.{name}: expected an angle in (0, pi] radians, got {v!r}")
            object.__setattr__(self, name, v)
        object.__setattr__(self, "n_min", check_int(self.n_min, "config.n_min", minimum=0))
        v = check_positive(self.phi_max, "config.phi_max", allow_zero=True)
        if v > np.pi / 2:
            raise ValueError(f"config.phi_max: expected an angle in [0, pi/2] radians, got {v!r}")
        object.__setattr__(self, "phi_max", v)
        if self.cone not in ("fixed", "box"):
            raise ValueError(f"config.cone: expected 'fixed' or 'box', got {self.cone!r}")
        if self.heading not in ("aligned", "pseudo"):
            raise ValueError(f"config.heading: expected 'aligned' or 'pseudo', got {self.heading!r}")


_D = float(np.pi / 180.0)
#: Measured presets per (source platform, target platform): the lowest median Chamfer distance
#: between inserted points and the target sensor's real view of the car, over a 4 x 4 x 2 x 3 grid
#: of ``tau_az, tau_el, n_min, phi_max`` (``python benchmarks/repair_quality.py``; docs/decisions.md
#: D11). ``heading="pseudo"`` in all of them: the paper's heading rule lost 30 deg of heading on
#: every synthetic pair (D10). Pairs not listed use ``SimulationConfig()``.
SIMULATION_PRESETS: Mapping[Tuple[str, str], SimulationConfig] = MappingProxyType({
    ("vehicle", "drone"): SimulationConfig(tau_az=20 * _D, tau_el=12 * _D, n_min=8, phi_max=0.0, heading="pseudo"),
    ("vehicle", "quadruped"): SimulationConfig(tau_az=15 * _D, tau_el=15 * _D, n_min=8, phi_max=0.0,
                                               heading="pseudo"),
    ("nuscenes_hdl32", "kitti_hdl64"): SimulationConfig(tau_az=10 * _D, tau_el=12 * _D, n_min=32, phi_max=0.0,
                                                        heading="pseudo"),
})


def simulation_preset(source: str, target: str) -> SimulationConfig:
    """The measured :class:`SimulationConfig` for a platform pair (``SimulationConfig()`` for a
    pair that has not been measured).

    Use with the paper's repair, ``RepairConfig.paper(simulation=simulation_preset(s, t))``: the
    presets were measured for the paper's gate and fixed cone without resampling
    (``benchmarks/repair_quality.py``, docs/decisions.md D11). The default ``RepairConfig()``
    (verified gate, box cone, resampling; D-11.18) brings its own simulation and needs no preset.

    >>> simulation_preset("vehicle", "drone").phi_max >= 0.0
    True
    """
    if not isinstance(source, str) or not isinstance(target, str):
        raise TypeError("simulation_preset: source and target must be platform names (str)")
    return SIMULATION_PRESETS.get((source, target), SimulationConfig())


class SimulatedObject(NamedTuple):
    """Result of :func:`simulate_target`.

    >>> import numpy as np
    >>> box = np.array([0, 12, 0, 4, 2, 1.5, 1.6])
    >>> o = SimulatedObject(np.zeros((3, 4), np.float32), box, 0.1, 0.0, True, 5)
    >>> o.points.shape, o.filtered, o.n_aligned
    ((3, 4), True, 5)
    """

    points: np.ndarray
    """(P, 3+C) float32 — aligned, view-filtered source points cropped to ``box`` (features kept)."""
    box: np.ndarray
    """(7,) float64 — replacement box: target BEV centre and bottom face, the size
    ``SimulationConfig.box_dims`` picks (the source's by default), aligned yaw."""
    d_yaw: float
    """The yaw rotation applied to the source, wrapped, radians: the azimuth difference of the
    target and source rays (Eq. 4), or with ``heading="pseudo"`` the rotation onto the pseudo
    box's heading."""
    d_pitch: float
    """Clipped elevation difference applied about the source box's x axis (step 3), radians."""
    filtered: bool
    """True when the angular filter was applied; False when it fell back to all aligned points
    because fewer than ``n_min`` survived (step 7)."""
    n_aligned: int
    """Source points before filtering and cropping."""
    dims_scale: Tuple[float, float, float] = (1.0, 1.0, 1.0)
    """Per-axis factor (source box frame: length, width, height) by which the source points were
    stretched to fit the replacement box (``box_dims != "source"`` with ``fit="scale"``); all 1.0
    when the points keep their size."""


def _rz(t: float) -> np.ndarray:
    c, s = np.cos(t), np.sin(t)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _rx(t: float) -> np.ndarray:
    c, s = np.cos(t), np.sin(t)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def box_angular_extent(box: np.ndarray, centre: np.ndarray, origin: np.ndarray) -> Tuple[float, float]:
    """Largest ``|azimuth|`` and ``|elevation|`` offset (radians) of a box's 8 corners from the ray
    to ``centre``, seen from ``origin`` (method.md §1 angle conventions); ``(pi, pi/2)`` when the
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
    """``(d_yaw, d_pitch)`` of method.md §3 steps 1-3 (all arrays already validated, xyz only).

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
    """``(rotation, flipped)`` of ``heading="pseudo"`` (method.md §3 steps 1-2, D10): the source is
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
    (method.md §3 step 6, D-11.12): ``"source"``, ``"pseudo"`` or ``"mean"`` (per axis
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


def simulate_target(
    box: Any,
    source_instance: Any,
    origins: Sequence[Any],
    *,
    target_points: Any = None,
    config: SimulationConfig = SimulationConfig(),
) -> SimulatedObject:
    """Target Simulation of one pseudo object (method.md §3 steps 1-8, Eq. 4-5).

    box: (7,) float — the target pseudo box ``b_t`` (method.md §1 convention)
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
