"""Settings and result of Target Simulation (private; re-exported by :mod:`simfuse.simulation`):
:class:`SimulationConfig`, the measured :data:`SIMULATION_PRESETS`, :class:`SimulatedObject`.
"""

from __future__ import annotations

from dataclasses import dataclass
from types import MappingProxyType
from typing import Mapping, NamedTuple, Tuple

import numpy as np

from .._validation import check_int, check_positive

__all__ = ["SimulationConfig", "SIMULATION_PRESETS", "simulation_preset", "SimulatedObject"]


@dataclass(frozen=True)
class SimulationConfig:
    """Parameters of Target Simulation (docs/method.md §3). Radians and points; frozen, validated.

    The paper calls the four filter parameters task-specific and gives no values; the defaults
    change as little as possible (a wide cone, the cross-dataset ``phi_max = 0``, docs/method.md §3), the
    measured per-pair values are :data:`SIMULATION_PRESETS` (D11).

    >>> import numpy as np
    >>> cfg = SimulationConfig(tau_az=float(np.deg2rad(20)), n_min=4)
    >>> round(float(np.rad2deg(cfg.tau_az)), 6), cfg.n_min, cfg.phi_max, cfg.heading
    (20.0, 4, 0.0, 'aligned')
    """

    tau_az: float = float(np.deg2rad(15.0))
    """Azimuth half-width of the kept cone around the centre ray (step 7), radians; wider than a
    5 m car seen from 10 m, so the filter trims only stray points (docs/method.md §3)."""
    tau_el: float = float(np.deg2rad(15.0))
    """Elevation half-width of the kept cone (step 7), radians; as ``tau_az``."""
    n_min: int = 8
    """Fewer survivors than this and the filter is skipped, all aligned points are kept (step 7)."""
    phi_max: float = 0.0
    """Bound of the pitch correction ``d_pitch`` (step 3); 0 disables it, the cross-dataset default
    of docs/method.md §3. Cross-platform presets set it."""
    cone: str = "fixed"
    """How wide the angular filter of step 7 is. ``"fixed"`` (docs/method.md §3, the paper): half-widths
    ``tau_az`` / ``tau_el``. ``"box"`` (beyond the paper, issue 11 item 5): each half-width grows
    to at least the replacement box's own angular half-extent seen from the target origin, plus
    1 deg, so a near object is not cut to its middle (D-11.4)."""
    heading: str = "aligned"
    """Where the replacement heading comes from. ``"aligned"`` (docs/method.md §3 steps 2, 5, 6, the
    paper): the source heading rotated by the ray azimuth difference, ``yaw_s + d_yaw``.
    ``"pseudo"`` (beyond the paper, off by default): the replacement box takes the pseudo box's own
    heading; the source points are rotated by ``yaw_t - yaw_s`` or ``yaw_t - yaw_s + pi``,
    whichever is closer to ``d_yaw`` (so the side the source sensor saw still faces the target
    sensor as well as it can; the box is the same solid either way; :func:`pseudo_heading_turn`).
    Measured: docs/decisions.md D10."""

    box_dims: str = "source"
    """The replacement box's size (step 6). ``"source"`` (docs/method.md §3 step 6, the paper): the
    retrieved source box's ``(dx, dy, dz)``. ``"pseudo"`` (beyond the paper, issue 11): the pseudo
    box's own size; ``"mean"``: the per-axis geometric mean of the two. With either, the source
    points are fitted to the kept size as ``fit`` says (:func:`replacement_dims`; D-11.12). The
    verified gate registers in a footprint of this size (D-26.3)."""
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
#: between inserted points and the target sensor's real view of the car over a grid of
#: ``tau_az, tau_el, n_min, phi_max`` (docs/decisions.md D11). ``heading="pseudo"`` in all of them: the paper's heading rule lost 30 deg of heading on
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
