"""Which repair the Target Simulation arms run (issue 14 item 2, docs/decisions.md D-14.7).

- ``"paper"``: ``RepairConfig.paper(simulation=simulation_preset(source, target))`` — method.md
  §2.4's gate with the pair's measured simulation preset, exactly what the benchmark ran before
  ``--repair`` existed (its default until docs/decisions.md D-11.18).
- ``"verified"`` (the command's default since D-11.18, following ``RepairConfig()``): issue 11's
  configuration, ``RepairConfig.verified()`` = ``RepairConfig()`` (verified gate, pseudo
  heading, box-extent cone, geometric-mean box size, resampling onto the target scan), built the
  way ``studies/repair_quality/repair_quality.py`` builds its ``verified_faithful`` row (D-11.12, D-11.13),
  with ``VerifyConfig(thresholds="calibration")`` so that an uncalibrated memory is an error, not
  a silent fallback to the built-in thresholds. The memory is calibrated by
  ``ObjectMemory.calibrate`` on a seeded subset of the *source-train* scenes — source labels only,
  never a target scene (the issue's "no target labels").

:func:`prepare_repair` returns the memory to repair with, the config and what the JSON records.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Any, Callable, Dict, List, NamedTuple, Optional, Sequence

import numpy as np

import simfuse
from simfuse.gate import VerifiedGate
from simfuse.simulation import simulation_preset

__all__ = ["REPAIR_MODES", "CALIBRATION_FRAMES", "CALIBRATION_MIN_POSITIVES", "repair_config",
           "calibration_frames", "calibration_min_positives", "RepairSetup", "prepare_repair"]

REPAIR_MODES = ("paper", "verified")
CALIBRATION_FRAMES = 12
"""Source-train scenes the verified mode calibrates on: the 12 calibration frames with which
``studies/repair_quality/repair_quality.py`` measured ``RepairConfig.verified()`` (D-11.12, D-11.13); fewer
when the run has fewer source-train scenes (``--small`` has 24, ``--tiny`` 6)."""
CALIBRATION_MIN_POSITIVES = 20
"""Positive queries a support bin needs to fit its own thresholds at :data:`CALIBRATION_FRAMES`
frames: ``ObjectMemory.calibrate``'s default, the setting repair_quality measured with."""


def repair_config(mode: str, source: str, target: str) -> simfuse.RepairConfig:
    """The ``RepairConfig`` of ``mode`` for the pair (module docstring).

    The verified mode does not take the pair's simulation preset: its ``tau_az`` / ``tau_el`` /
    ``n_min`` were measured for the paper's fixed cone without resampling (D11), its
    ``heading="pseudo"`` and ``phi_max=0`` equal ``verified()``'s own, and the verified
    configuration was measured (D-11.12) with ``SimulationConfig`` defaults under the box cone,
    as here."""
    if mode not in REPAIR_MODES:
        raise ValueError(f"repair: expected one of {REPAIR_MODES}, got {mode!r}")
    if mode == "paper":
        return simfuse.RepairConfig.paper(simulation=simulation_preset(source, target))
    # the footprint follows simulation.box_dims ("mean"), the registration of D-11.16 (D-26.3)
    return simfuse.RepairConfig.verified(gate=VerifiedGate(thresholds="calibration"))


def calibration_frames(scenes: Sequence[Any], n: int, seed: int) -> List[Any]:
    """A seeded subset of ``min(n, len(scenes))`` of ``scenes``, in their order."""
    if n < 1:
        raise ValueError(f"calibration frames: expected n >= 1, got {n!r}")
    k = min(int(n), len(scenes))
    idx = np.sort(np.random.default_rng(seed).choice(len(scenes), size=k, replace=False))
    return [scenes[i] for i in idx]


def calibration_min_positives(n_frames: int) -> int:
    """:data:`CALIBRATION_MIN_POSITIVES` scaled down with fewer calibration frames, at least 3
    (repair_quality's leave-one-frame-out setting on the real frames): ``--tiny``'s 6 scenes give
    ~50 positives over four bins, no bin reaches 20 and ``calibrate`` would refuse (measured:
    11 / 6 / 14 / 16). Thresholds fitted on so few queries mean little; that size only tests the loop."""
    return max(3, min(CALIBRATION_MIN_POSITIVES, round(CALIBRATION_MIN_POSITIVES * n_frames / CALIBRATION_FRAMES)))


class RepairSetup(NamedTuple):
    """What the TS arms repair with."""

    memory: Any
    """The Object Memory (calibrated in the verified mode; the input memory in the paper mode)."""
    config: simfuse.RepairConfig
    info: Dict[str, Any]
    """JSON-able: ``mode``, ``gate``, ``config`` (the whole RepairConfig), and in the verified mode
    ``calibration`` (``GateCalibration.to_dict()``), ``calibration_frames`` (frame ids),
    ``calibration_min_positives`` and ``calibration_seconds``."""


def _jsonable(x: Any) -> Any:
    if dataclasses.is_dataclass(x) and not isinstance(x, type):
        return {f.name: _jsonable(getattr(x, f.name)) for f in dataclasses.fields(x)}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.generic):
        return x.item()
    return x


def prepare_repair(mode: str, source: str, target: str, memory: Any, source_train: Sequence[Any], *,
                   n_frames: int = CALIBRATION_FRAMES, seed: int = 0,
                   log: Optional[Callable[[str], None]] = None) -> RepairSetup:
    """The repair of ``mode`` for the pair; in the verified mode ``memory.calibrate`` on
    :func:`calibration_frames` ``(source_train, n_frames, seed)`` (``seed`` also seeds the
    calibration's own queries). ``source_train``: the source-train scenes the memory was built from."""
    cfg = repair_config(mode, source, target)
    info: Dict[str, Any] = {"mode": mode, "gate": cfg.gate.name, "config": _jsonable(cfg)}
    if mode == "paper" or memory is None:
        return RepairSetup(memory, cfg, info)
    frames = calibration_frames(source_train, n_frames, seed)
    t0 = time.perf_counter()
    min_pos = calibration_min_positives(len(frames))
    calibrated = memory.calibrate(frames, seed=seed, min_positives=min_pos, progress=False)
    dt = time.perf_counter() - t0
    cal = calibrated.calibration
    info.update(calibration=cal.to_dict(), calibration_frames=[str(f.frame_id) for f in frames],
                calibration_min_positives=min_pos, calibration_seconds=dt)
    if log is not None:
        log(f"repair verified: memory calibrated on {len(frames)} source-train scenes in {dt:.1f}s "
            f"(positives / negatives per bin {list(cal.counts)}, inherited {list(cal.inherited)})")
    return RepairSetup(calibrated, cfg, info)
