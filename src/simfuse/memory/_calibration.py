"""The verified gate's calibration as attached to a memory (private; re-exported by
:mod:`simfuse.memory`): a plain, validated record that :meth:`ObjectMemory.save` stores in the
manifest and :meth:`ObjectMemory.load` reads back. Fitting it is :mod:`simfuse.gate` 's
(:func:`simfuse.gate.calibrate`); the record lives here so that ``memory/`` never imports the
gate (docs/architecture.md; docs/decisions.md D-26.1).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Tuple

import numpy as np

__all__ = ["GateCalibration", "check_thresholds", "LOGISTIC_FEATURES"]

#: Features of the verified gate's logistic rule (:func:`simfuse.gate._logistic.features`); a
#: stored model row is ``(b, w_1 .. w_5, t)``.
LOGISTIC_FEATURES = 5


def check_thresholds(t: Any, n_bins: int, name: str) -> Tuple[Tuple[float, float, float], ...]:
    """Validate ``((coverage, free_space, cosine), ...)``, one triple per support bin."""
    try:
        pairs = tuple((float(a), float(b), float(c)) for a, b, c in t)
    except (TypeError, ValueError):
        raise TypeError(f"{name}: expected {n_bins} (coverage, free_space, cosine) triples, got {t!r}") from None
    if len(pairs) != n_bins:
        raise ValueError(f"{name}: expected {n_bins} (coverage, free_space, cosine) triples (one per support bin), "
                         f"got {len(pairs)}")
    if not all(math.isfinite(v) for p in pairs for v in p):
        raise ValueError(f"{name}: expected finite thresholds, got {pairs!r}")
    return pairs


@dataclass(frozen=True)
class GateCalibration:
    """Thresholds of the verified gate fitted on source data (:func:`simfuse.gate.calibrate`): a plain
    record attached to a memory and stored in its manifest (D-26.1).

    >>> sig = {"candidates": 5, "pool": 32, "size_tol": 0.25, "radius": 0.2, "ground_margin": 0.2,
    ...        "bins": [10, 30, 100]}
    >>> cal = GateCalibration(thresholds=((0.1, 1.0, -1.0), (0.2, 0.5, 0.97), (0.3, 0.5, 0.98), (0.3, 0.4, 0.98)),
    ...                       verify=sig, descriptor={"n_points": 256})
    >>> GateCalibration.from_dict(cal.to_dict()) == cal
    True
    """

    thresholds: Tuple[Tuple[float, float, float], ...]
    """``(coverage, free_space, cosine)`` per support bin of ``verify["bins"]``."""
    verify: dict
    """:meth:`simfuse.gate.VerifiedGate.signature` of the gate it was fitted with (checked at query time)."""
    descriptor: dict
    """``DescriptorConfig.to_dict()`` of the memory it was fitted on (checked at query time)."""
    counts: Tuple[Tuple[int, int], ...] = ()
    """``(positives, negatives)`` per bin."""
    rates: Tuple[Tuple[float, float], ...] = ()
    """``(accepted positives, accepted negatives)`` fraction per bin at the chosen thresholds."""
    inherited: Tuple[bool, ...] = ()
    """Bins whose thresholds came from a neighbouring bin (too few positives)."""
    n_frames: int = 0
    negative_weight: float = 0.5
    seed: int = 0
    logistic: Tuple[Tuple[float, ...], ...] = ()
    """Per support bin ``(b, w_1 .. w_5, t)``: the ``rule="logistic"`` model and its score
    threshold (:mod:`simfuse.gate._logistic`; ``t = inf`` rejects the bin). Empty in a
    calibration stored before the model existed: it still loads, and ``rule="logistic"`` raises."""
    logistic_rates: Tuple[Tuple[float, float], ...] = ()
    """``(accepted positives, accepted negatives)`` fraction per bin under the logistic model."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "thresholds",
                           check_thresholds(self.thresholds, len(self.verify.get("bins", ())) + 1, "thresholds")
                           if "bins" in self.verify else tuple(tuple(map(float, t)) for t in self.thresholds))
        object.__setattr__(self, "counts", tuple(tuple(int(v) for v in c) for c in self.counts))
        object.__setattr__(self, "rates", tuple(tuple(float(v) for v in c) for c in self.rates))
        object.__setattr__(self, "inherited", tuple(bool(v) for v in self.inherited))
        object.__setattr__(self, "logistic_rates", tuple(tuple(float(v) for v in c) for c in self.logistic_rates))
        try:
            lg = tuple(tuple(float(v) for v in row) for row in self.logistic)
        except (TypeError, ValueError):
            raise TypeError(f"logistic: expected one (b, w_1 .. w_{LOGISTIC_FEATURES}, t) row of numbers per support bin, "
                            f"got {self.logistic!r}") from None
        if lg:
            if len(lg) != len(self.thresholds) or any(len(r) != LOGISTIC_FEATURES + 2 for r in lg):
                raise ValueError(f"logistic: expected {len(self.thresholds)} rows (one per support bin) of "
                                 f"{LOGISTIC_FEATURES + 2} numbers, got {[len(r) for r in lg]}")
            if not all(np.isfinite(r[:-1]).all() and not np.isnan(r[-1]) for r in lg):
                raise ValueError(f"logistic: expected finite weights and a non-NaN threshold, got {lg!r}")
        object.__setattr__(self, "logistic", lg)

    def to_dict(self) -> dict:
        """JSON-able form (the memory manifest's ``"calibration"`` entry)."""
        return {"thresholds": [list(t) for t in self.thresholds], "verify": dict(self.verify),
                "descriptor": dict(self.descriptor), "counts": [list(c) for c in self.counts],
                "rates": [list(r) for r in self.rates], "inherited": list(self.inherited),
                "n_frames": self.n_frames, "negative_weight": self.negative_weight, "seed": self.seed,
                # strict JSON has no inf: a reject-all threshold is stored as null
                "logistic": [[v if np.isfinite(v) else None for v in r] for r in self.logistic],
                "logistic_rates": [list(r) for r in self.logistic_rates]}

    @classmethod
    def from_dict(cls, d: dict) -> "GateCalibration":
        """Inverse of :meth:`to_dict`."""
        return cls(thresholds=tuple(tuple(t) for t in d["thresholds"]), verify=dict(d["verify"]),
                   descriptor=dict(d["descriptor"]), counts=tuple(tuple(c) for c in d.get("counts", ())),
                   rates=tuple(tuple(r) for r in d.get("rates", ())), inherited=tuple(d.get("inherited", ())),
                   n_frames=int(d.get("n_frames", 0)), negative_weight=float(d.get("negative_weight", 0.5)),
                   seed=int(d.get("seed", 0)),
                   logistic=tuple(tuple(float("inf") if v is None else v for v in r) for r in d.get("logistic", ())),
                   logistic_rates=tuple(tuple(r) for r in d.get("logistic_rates", ())))

    def check_compatible(self, memory: Any, gate: Any) -> None:
        """Raise ``ValueError`` when this calibration does not fit ``memory`` / ``gate``.

        gate: anything with ``signature() -> dict`` (a :class:`simfuse.gate.VerifiedGate`), or that dict."""
        mine = memory.config.descriptor.to_dict()
        if dict(self.descriptor) != mine:
            diff = sorted(k for k in set(mine) | set(self.descriptor) if mine.get(k) != self.descriptor.get(k))
            raise ValueError(f"calibration: fitted with another descriptor config than the memory's (differs in "
                             f"{diff}); recalibrate this memory")
        sig = gate if isinstance(gate, dict) else gate.signature()
        if {k: self.verify.get(k) for k in sig} != sig:
            diff = sorted(k for k in sig if self.verify.get(k) != sig[k])
            raise ValueError(f"calibration: fitted with VerifiedGate {', '.join(f'{k}={self.verify.get(k)!r}' for k in diff)}"
                             f", the query uses {', '.join(f'{k}={sig[k]!r}' for k in diff)}; recalibrate or "
                             f"query with the calibration's settings")
