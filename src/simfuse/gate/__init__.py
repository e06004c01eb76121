"""The gate: which pseudo objects the Object Memory may replace (docs/method.md §2.4 and beyond).

- :class:`PaperGate` — the paper's gate (docs/method.md §2.4): top-1 cosine and the class vote.
- :class:`VerifiedGate` — the verified gate (issue 11, docs/decisions.md D-11.2, the default of
  :class:`~simfuse.repair.RepairConfig` since D-11.18): size-consistent candidates posed at the
  pseudo box, scored by coverage and free space, thresholds per point-support bin, BEV registration.
- :class:`VerifyTuning` — the verified gate's tuning (``VerifiedGate(tuning=...)``, D-26.40).
- :func:`calibrate` — fit the verified gate's thresholds and logistic model on labelled source
  frames and attach them to a memory (:class:`~simfuse.memory.GateCalibration`).
- :class:`VerifiedMatch` — the verified gate's answer for Q boxes.
- :func:`overflow_share` — the share of a box's column that lies above it (the opt-in
  ``VerifiedGate.max_overflow`` test against car-sized boxes on vans and trucks, D-25.10).

Layers (docs/architecture.md): ``gate/`` imports ``memory/`` and ``simulation/``; ``memory/`` keeps
only the calibration *record* a memory carries (D-26.1).
"""

from __future__ import annotations

from ..memory import GateCalibration
from ._gates import FOOTPRINTS, PaperGate, VerifiedGate, VerifyConfig, VerifyTuning, calibrate, default_footprint
from ._logistic import BUILTIN_LOGISTIC
from ._verify import BUILTIN_THRESHOLDS, OVERFLOW_BAND, VerifiedMatch, overflow_share

__all__ = ["PaperGate", "VerifiedGate", "VerifyTuning", "VerifiedMatch", "calibrate", "GateCalibration", "BUILTIN_THRESHOLDS",
           "BUILTIN_LOGISTIC", "FOOTPRINTS", "default_footprint", "VerifyConfig", "overflow_share", "OVERFLOW_BAND"]
