"""The verified gate's calibration as attached to an :class:`~simfuse.memory.ObjectMemory`
(private; issue 11, D-26.1).

:class:`VerifiedGateMethods` is a base of ``ObjectMemory``: ``memory.calibration`` and
``memory.with_calibration(...)`` are the memory's (the record, :mod:`simfuse.memory._calibration`,
stored in the manifest). Fitting and querying are :mod:`simfuse.gate`'s
(:func:`simfuse.gate.calibrate`, :meth:`simfuse.gate.VerifiedGate.query`); ``memory.calibrate``
and ``memory.query_verified`` forward there with a ``DeprecationWarning`` until 0.3 — the only
imports of ``gate/`` from ``memory/`` (tests/test_architecture.py lists them).
"""

from __future__ import annotations

import warnings
from typing import Any, Iterable, Optional

from ._calibration import GateCalibration

__all__ = ["VerifiedGateMethods"]


class VerifiedGateMethods:
    """The verified-gate methods of :class:`~simfuse.memory.ObjectMemory` (a base class; not used alone)."""

    @property
    def calibration(self) -> Optional[GateCalibration]:
        """The verified gate's :class:`GateCalibration` (from :func:`simfuse.gate.calibrate`, saved
        in the manifest), or None."""
        return getattr(self, "_calibration", None)

    def with_calibration(self, calibration: Optional[GateCalibration]) -> "ObjectMemory":
        """The same memory (arrays shared) with ``calibration`` attached (None removes it).
        Raises ``ValueError`` for a calibration fitted with another descriptor config."""
        if calibration is not None:
            if not isinstance(calibration, GateCalibration):
                raise TypeError(f"calibration: expected a GateCalibration or None, got {type(calibration).__name__}")
            calibration.check_compatible(self, {k: calibration.verify[k] for k in calibration.verify})
        new = object.__new__(type(self))
        new.__dict__.update(self.__dict__)
        new._calibration = calibration
        return new

    def calibrate(self, frames: Iterable[Any], *, config: Any = None, **kwargs: Any) -> "ObjectMemory":
        """Deprecated (removed in 0.3): ``simfuse.gate.calibrate(memory, frames, gate=config, ...)``."""
        from .. import gate  # deprecated forward (module docstring)

        warnings.warn("ObjectMemory.calibrate(frames, config=...) is deprecated and removed in 0.3: use "
                      "simfuse.gate.calibrate(memory, frames, gate=VerifiedGate(...))", DeprecationWarning,
                      stacklevel=2)
        return gate.calibrate(self, frames, gate=config, _depth=1, **kwargs)

    def query_verified(self, points: Any, boxes: Any, *, origin: Any = None, config: Any = None) -> Any:
        """Deprecated (removed in 0.3): ``simfuse.gate.VerifiedGate(...).query(memory, points, boxes, origin=...)``."""
        from .. import gate  # deprecated forward (module docstring)

        warnings.warn("ObjectMemory.query_verified(points, boxes, config=...) is deprecated and removed in 0.3: use "
                      "simfuse.gate.VerifiedGate(...).query(memory, points, boxes, origin=origin)",
                      DeprecationWarning, stacklevel=2)
        cfg = gate.VerifiedGate() if config is None else config
        if not isinstance(cfg, gate.VerifiedGate):
            raise TypeError(f"config: expected a VerifiedGate, got {type(cfg).__name__}")
        return cfg.query(self, points, boxes, origin=origin, _depth=1)
