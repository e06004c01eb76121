"""Settings of a scan repair: :class:`RepairConfig` (private; re-exported by :mod:`simfuse.repair`).

The defaults are the verified configuration of issue 11 (docs/decisions.md D-11.18),
:meth:`RepairConfig.paper` the paper's repair (method.md §2.4, §3); :meth:`RepairConfig.fingerprint`
names every setting for the edit stores (:mod:`simfuse.repair.edit_store`).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass, field
from typing import Any, Optional, Tuple

import numpy as np

from ..memory import VerifyConfig
from ..simulation import Resample, SimulationConfig
from ..simulation.view_filters import BeamPattern, Visibility
from ._clear import ClearReplacement

__all__ = ["RepairConfig"]


@dataclass(frozen=True)
class RepairConfig:
    """Settings of :func:`repair_scan`. Frozen; validated on construction.

    **Defaults** (docs/decisions.md D-11.18): the field defaults *are* the verified configuration
    of issue 11 — ``gate="verified"``, ``SimulationConfig(heading="pseudo", cone="box",
    box_dims="mean")``, ``VerifyConfig(footprint="mean")``, ``resample=Resample()`` — so
    ``RepairConfig() == RepairConfig.verified()``. It beat the paper's repair on every AP of issue
    14's self-training benchmark (D-11.18) and on box quality (D-11.12, D-11.16). It wants a
    calibrated memory (:meth:`ObjectMemory.calibrate`): without one the query warns once and uses
    built-in thresholds.

    **The paper's behaviour** (method.md §2.4 gate, method.md §3 simulation ``SimulationConfig()``,
    no resampling) is :meth:`paper`. Overriding single fields keeps the *other* defaults:
    ``RepairConfig(gate="paper")`` is the paper's gate on the verified configuration's simulation and
    resampling, not the paper's repair; ``RepairConfig(simulation=simulation_preset(s, t))`` keeps
    the verified gate. Start from :meth:`paper` (``RepairConfig.paper(simulation=...)``) for
    anything the paper's measurements were made with, e.g. :func:`simulation_preset`.

    >>> cfg = RepairConfig(feature_scale=[1 / 255])
    >>> round(cfg.feature_scale[0], 6), cfg.gate, cfg.simulation.cone, cfg.visibility is None
    (0.003922, 'verified', 'box', True)
    >>> RepairConfig.paper().gate, RepairConfig.paper().simulation == SimulationConfig()
    ('paper', True)
    """

    simulation: SimulationConfig = field(
        default_factory=lambda: SimulationConfig(heading="pseudo", cone="box", box_dims="mean"))
    """Target Simulation parameters (method.md §3). Default: the pseudo box's heading, the box-extent
    angular window and a replacement size halfway (in log space) between the source's and the pseudo
    box's — measured best of source / pseudo / mean on every transfer (docs/decisions.md D-11.12).
    :meth:`paper` uses ``SimulationConfig()`` (method.md §3 as written)."""
    feature_scale: Optional[Tuple[float, ...]] = None
    """Optional per-feature-column multipliers applied to inserted points *after* the column
    policy (one value per target feature column), e.g. ``(1/255, 0.0)`` to bring nuScenes
    intensity to KITTI's 0-1 and zero its time lag. ``None`` keeps values as stored."""
    beam_pattern: Optional[BeamPattern] = None
    """Beyond the paper, off by default: keep only inserted points near the target sensor's beam
    elevations (:mod:`simfuse.simulation.view_filters`). Measured in studies/repair_quality/repair_quality.py."""
    visibility: Optional[Visibility] = None
    """Beyond the paper, off by default: drop inserted points the target sensor could not see
    (angular z-buffer, :mod:`simfuse.simulation.view_filters`). Measured in studies/repair_quality/repair_quality.py."""
    gate: str = "verified"
    """Which gate accepts a pseudo object. ``"verified"`` (default; beyond the paper, issue 11,
    docs/decisions.md D-11.18): size-consistent candidates posed at the pseudo box, scored by how much
    of the observed object they explain, per-support-bin thresholds from :meth:`ObjectMemory.calibrate`,
    and a BEV registration of the accepted box (:mod:`simfuse.memory._verify`; D-11.2). ``"paper"``
    (:meth:`paper`): method.md §2.4 (top-1 cosine >= ``delta_1`` and the vote, :meth:`ObjectMemory.query`)."""
    verify: VerifyConfig = field(default_factory=lambda: VerifyConfig(footprint="mean"))
    """Settings of the verified gate (used when ``gate="verified"``). Default: the BEV registration
    fitted in the replacement box (``footprint="mean"``, matching ``simulation.box_dims``; D-11.16);
    an own ``verify=`` should keep ``footprint`` equal to ``simulation.box_dims``."""
    resample: Optional[Resample] = field(default_factory=Resample)
    """Beyond the paper: put inserted points on the target scan's own rays
    (:func:`simfuse.simulation.resample_to_scan`), so an inserted object has the density the target
    sensor would have recorded (docs/decisions.md D-11.4). Default ``Resample()`` (D-11.18); None
    (:meth:`paper`) keeps the source's sampling."""
    clear_replacement: Optional[ClearReplacement] = None
    """Beyond the paper: also remove the raw *non-ground* points inside each replacement box, not
    only those inside the pseudo box (:mod:`simfuse.repair._clear`; docs/decisions.md D-11.8).
    None (default): method.md §3 step 9 (Eq. 6) exactly as the paper writes it."""

    @classmethod
    def verified(cls, **changes: Any) -> "RepairConfig":
        """The issue-11 configuration — since docs/decisions.md D-11.18 the default, so
        ``RepairConfig.verified(**changes) == RepairConfig(**changes)``; kept so code written
        before D-11.18 says what it means. The verified gate, the pseudo box's heading with the
        box-extent cone and the mean replacement size (D-11.12), the registration fitted in that
        box (D-11.16) and resampling onto the target scan's rays (D-11.4); any field can be overridden.

        >>> cfg = RepairConfig.verified(feature_scale=(1 / 255,))
        >>> cfg.gate, cfg.simulation.heading, cfg.simulation.cone, cfg.simulation.box_dims, cfg.resample is not None
        ('verified', 'pseudo', 'box', 'mean', True)
        >>> cfg.verify.footprint, cfg == RepairConfig(feature_scale=(1 / 255,))
        ('mean', True)
        """
        kw = dict(gate="verified", simulation=SimulationConfig(heading="pseudo", cone="box", box_dims="mean"),
                  verify=VerifyConfig(footprint="mean"), resample=Resample())
        kw.update(changes)
        return cls(**kw)

    @classmethod
    def paper(cls, **changes: Any) -> "RepairConfig":
        """The paper's repair, the library's default before docs/decisions.md D-11.18: the method.md
        §2.4 gate (``gate="paper"``: top-1 cosine >= ``delta_1`` and the vote), method.md §3's
        Target Simulation as written (``SimulationConfig()``), no resampling (``resample=None``),
        ``VerifyConfig()`` (unused by this gate); any field can be overridden, e.g.
        ``RepairConfig.paper(simulation=simulation_preset("vehicle", "drone"))`` (the measured
        presets are for this gate and its fixed cone). Needs no calibration; ~2x cheaper per
        refresh than the verified gate (D-11.14). Its fingerprint equals the old default's, so edit
        stores written with the old ``RepairConfig()`` resume with ``RepairConfig.paper()``.

        >>> cfg = RepairConfig.paper(feature_scale=(1 / 255,))
        >>> cfg.gate, cfg.simulation == SimulationConfig(), cfg.resample, cfg.verify == VerifyConfig()
        ('paper', True, None, True)
        """
        kw = dict(gate="paper", simulation=SimulationConfig(), verify=VerifyConfig(), resample=None)
        kw.update(changes)
        return cls(**kw)

    def fingerprint(self) -> str:
        """16 hex digits naming every setting; the edit stores record it (``meta["repair_config"]``)
        so a resume can tell a store made with other settings (``load_edit_store(config=...)``).

        >>> RepairConfig().fingerprint() == RepairConfig.paper().fingerprint()
        False
        """
        def plain(o: Any) -> Any:  # repr() would abbreviate long arrays; JSON floats round-trip exactly
            if dataclasses.is_dataclass(o):
                return {"type": type(o).__name__, **{f.name: plain(getattr(o, f.name)) for f in dataclasses.fields(o)}}
            if isinstance(o, (np.ndarray, np.generic)):
                return plain(o.tolist())
            if isinstance(o, (tuple, list)):
                return [plain(v) for v in o]
            return o

        text = json.dumps(plain(self), sort_keys=True)
        return hashlib.sha256(text.encode()).hexdigest()[:16]

    def __post_init__(self) -> None:
        if self.gate not in ("paper", "verified"):
            raise ValueError(f"config.gate: expected 'paper' or 'verified', got {self.gate!r}")
        if not isinstance(self.verify, VerifyConfig):
            raise TypeError(f"config.verify: expected a VerifyConfig, got {type(self.verify).__name__}")
        if self.clear_replacement is not None and not isinstance(self.clear_replacement, ClearReplacement):
            raise TypeError(f"config.clear_replacement: expected a ClearReplacement or None, got "
                            f"{type(self.clear_replacement).__name__}")
        if self.resample is not None and not isinstance(self.resample, Resample):
            raise TypeError(f"config.resample: expected a Resample or None, got {type(self.resample).__name__}")
        if not isinstance(self.simulation, SimulationConfig):
            raise TypeError(f"config.simulation: expected a SimulationConfig, got {type(self.simulation).__name__}")
        if self.beam_pattern is not None and not isinstance(self.beam_pattern, BeamPattern):
            raise TypeError(f"config.beam_pattern: expected a BeamPattern or None, got {type(self.beam_pattern).__name__}")
        if self.visibility is not None and not isinstance(self.visibility, Visibility):
            raise TypeError(f"config.visibility: expected a Visibility or None, got {type(self.visibility).__name__}")
        if self.feature_scale is not None:
            fs = tuple(float(v) for v in self.feature_scale)
            if not all(np.isfinite(fs)):
                raise ValueError(f"config.feature_scale: expected finite numbers, got {self.feature_scale!r}")
            object.__setattr__(self, "feature_scale", fs)
