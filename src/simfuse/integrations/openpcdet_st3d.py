"""ST3D glue: the ``SELF_TRAIN.SIMFUSE`` yaml block (the refresh and the resume are in
:mod:`~simfuse.integrations.openpcdet_st3d_run`).

Part of :mod:`simfuse.integrations.openpcdet` (import from there). ``examples/openpcdet/st3d.patch``
calls :func:`st3d_setup` whenever the block is present (docs/decisions.md D-23.3): every key is
checked even with ``ENABLED: False`` (a misspelled ``ENABLE`` is an error naming the valid keys),
``ENABLED`` itself is required, and with ``ENABLED: True`` the memory is opened and its class names
checked against the target's ``CLASS_NAMES``. The yaml key names stay here, the core never sees them.

``SELF_TRAIN.SIMFUSE`` (``ENABLED`` required by :func:`st3d_setup`; every other key but ``MEMORY`` optional)::

    SIMFUSE:
        ENABLED: True
        MEMORY: /path/to/memory         # ObjectMemory.save() directory of the source gt database
        REPAIR: True                    # False: CMLR weights only, no point replacement
        MEMORY_QUERY: {K: 8, DELTA_1: 0.8, DELTA_N: 0.6}   # query-time overrides (ObjectMemory.with_config)
        CMLR: {GAMMA: 1.0, OMEGA_MIN: 0.1, BETA: 0.5}     # simfuse.CMLRConfig (docs/method.md §4)
        REPAIR_CONFIG:                  # simfuse.RepairConfig; every key optional, defaults RepairConfig()
            GATE: verified              # verified (default): RepairConfig() | paper: RepairConfig.paper(), docs/method.md §2.4
            PRESET: [vehicle, drone]    # GATE: paper only: RepairConfig.paper(simulation=simulation_preset(source, target))
            CLEAR_REPLACEMENT: False    # True: Eq. 6 also clears raw non-ground points in the new box
        ON_MISMATCH: warn               # apply_edits (stale edits; a scan with more/fewer points): warn | raise | ignore
        PROGRESS: True                  # tqdm bar during the repair (rank 0)
        PROCESSES: 0                    # forked worker processes per rank for the repair (simfuse.repair_frames)

``GATE`` defaults to ``verified`` since docs/decisions.md D-11.18 (it follows ``RepairConfig()``);
the verified gate wants a calibrated memory (``simfuse.gate.calibrate`` before ``save``), else each
refresh warns and uses built-in thresholds. ``GATE: paper`` (optionally with ``PRESET``) is the
paper's repair as before D-11.18. ``PROCESSES`` (int >= 0, default 0: the repair in the
training process) forks that many workers on every rank at each refresh for the per-frame repair
work; it pays for the verified gate on multi-core Linux machines and changes no result (D-12.8).
"""

from __future__ import annotations

import dataclasses
import difflib
from typing import Any, Mapping, Optional, Sequence

from .._validation import check_int
from ..cmlr import CMLRConfig
from ..repair import ClearReplacement, RepairConfig
from ..simulation import simulation_preset

__all__ = ["ST3DSettings", "settings_from_cfg", "st3d_setup"]

_KEYS = ("ENABLED", "MEMORY", "REPAIR", "MEMORY_QUERY", "CMLR", "REPAIR_CONFIG", "ON_MISMATCH", "PROGRESS", "PROCESSES")
_QUERY_KEYS = {"K": "k", "DELTA_1": "delta_1", "DELTA_N": "delta_n", "EF_SEARCH": "ef_search",
               "NUM_THREADS": "num_threads"}
_CMLR_KEYS = {"GAMMA": "gamma", "OMEGA_MIN": "omega_min", "BETA": "beta"}
_REPAIR_KEYS = {"GATE": "gate", "PRESET": "preset", "CLEAR_REPLACEMENT": "clear"}


@dataclasses.dataclass(frozen=True)
class ST3DSettings:
    """What ``SELF_TRAIN.SIMFUSE`` asks for (:func:`settings_from_cfg`); ``memory`` is opened.

    >>> ST3DSettings(memory=None, repair=False).weights
    CMLRConfig(gamma=1.0, omega_min=0.1, beta=0.5)
    """

    memory: Any
    """The :class:`~simfuse.memory.ObjectMemory` (memory-mapped), query overrides applied; ``None``
    only with ``repair=False``."""
    repair: bool = True
    """Replace unreliable pseudo objects (docs/method.md §2-§3); ``False``: CMLR weights only."""
    weights: CMLRConfig = CMLRConfig()
    """CMLR parameters (docs/method.md §4; defaults: :class:`~simfuse.cmlr.CMLRConfig`)."""
    repair_config: RepairConfig = RepairConfig()
    """Repair parameters (defaults: :class:`~simfuse.repair.RepairConfig`)."""
    on_mismatch: str = "warn"
    """:func:`~simfuse.integrations.openpcdet.apply_edits` ``on_mismatch``."""
    progress: bool = True
    """tqdm bar during the refresh (rank 0)."""
    processes: int = 0
    """Forked worker processes per rank for the per-frame repair work (:func:`simfuse.repair_frames`
    ``processes``); 0: in the training process."""
    memory_path: Optional[str] = None
    """The ``MEMORY`` directory as configured (for the start-of-training log line)."""

    def __post_init__(self) -> None:
        if self.on_mismatch not in ("warn", "raise", "ignore"):
            raise ValueError(f"on_mismatch: expected 'warn', 'raise' or 'ignore', got {self.on_mismatch!r}")
        if self.repair and self.memory is None:
            raise ValueError("memory: required when repair is True")
        if not isinstance(self.weights, CMLRConfig):
            raise TypeError(f"weights: expected a CMLRConfig, got {type(self.weights).__name__}")
        if not isinstance(self.repair_config, RepairConfig):
            raise TypeError(f"repair_config: expected a RepairConfig, got {type(self.repair_config).__name__}")
        check_int(self.processes, "processes", minimum=0)

    def __repr__(self) -> str:
        mem = "None" if self.memory is None else f"ObjectMemory({len(self.memory)} entries)"
        return (f"ST3DSettings(memory={mem}, repair={self.repair}, weights={self.weights}, "
                f"on_mismatch={self.on_mismatch!r})")


def _sub_mapping(cfg: Mapping, key: str, allowed: Mapping[str, str]) -> dict:
    sub = cfg.get(key) or {}
    if not isinstance(sub, Mapping):
        raise TypeError(f"SELF_TRAIN.SIMFUSE.{key}: expected a mapping, got {type(sub).__name__}")
    _check_keys(sub, f"SELF_TRAIN.SIMFUSE.{key}", list(allowed))
    return {allowed[k]: v for k, v in sub.items()}


def _repair_config(cfg: Mapping) -> RepairConfig:
    """``REPAIR_CONFIG`` -> :class:`RepairConfig` (module docstring); errors name the key."""
    sub = _sub_mapping(cfg, "REPAIR_CONFIG", _REPAIR_KEYS)
    gate = sub.get("gate", "verified")  # follows RepairConfig() (docs/decisions.md D-11.18)
    if gate not in ("paper", "verified"):
        raise ValueError(f"SELF_TRAIN.SIMFUSE.REPAIR_CONFIG.GATE: expected 'paper' or 'verified', got {gate!r}")
    clear = sub.get("clear", False)
    if not isinstance(clear, bool):
        raise TypeError(f"SELF_TRAIN.SIMFUSE.REPAIR_CONFIG.CLEAR_REPLACEMENT: expected True or False, got {clear!r}")
    kw: dict = {"clear_replacement": ClearReplacement()} if clear else {}
    preset = sub.get("preset")
    if preset is not None:
        if isinstance(preset, str) or not isinstance(preset, Sequence) or len(preset) != 2 \
                or not all(isinstance(v, str) for v in preset):
            raise ValueError(f"SELF_TRAIN.SIMFUSE.REPAIR_CONFIG.PRESET: expected [SOURCE, TARGET] platform names, "
                             f"got {preset!r}")
        if gate == "verified":
            # the presets were measured for the paper's fixed cone without resampling (D11); the
            # verified configuration brings its own simulation (docs/decisions.md D-14.7)
            raise ValueError("SELF_TRAIN.SIMFUSE.REPAIR_CONFIG.PRESET: only with GATE: paper; GATE: verified (the "
                             "default since docs/decisions.md D-11.18) uses RepairConfig()'s own simulation "
                             "(D-14.7); add GATE: paper for the paper's repair with this preset")
        kw["simulation"] = simulation_preset(str(preset[0]), str(preset[1]))
    return RepairConfig(**kw) if gate == "verified" else RepairConfig.paper(**kw)


def settings_from_cfg(cfg: Mapping[str, Any]) -> ST3DSettings:
    """Read ``cfg.SELF_TRAIN.SIMFUSE`` (an EasyDict / dict; keys in the module docstring) and open
    the memory (``ObjectMemory.load(MEMORY, mmap=True)``). Raises ``ValueError``/``TypeError``
    naming the key for unknown keys or bad values, :class:`~simfuse.memory.MemoryFormatError`
    for a bad memory directory.

    >>> s = settings_from_cfg({"ENABLED": True, "REPAIR": False, "CMLR": {"BETA": 1.0}})
    >>> s.repair, s.memory, s.weights.beta
    (False, None, 1.0)
    >>> settings_from_cfg({"MEMORY_DIR": "x"})
    Traceback (most recent call last):
        ...
    ValueError: SELF_TRAIN.SIMFUSE: unknown keys ['MEMORY_DIR']; expected some of ['CMLR', 'ENABLED', 'MEMORY', 'MEMORY_QUERY', 'ON_MISMATCH', 'PROCESSES', 'PROGRESS', 'REPAIR', 'REPAIR_CONFIG'] (did you mean 'MEMORY' for 'MEMORY_DIR'?)
    """
    if not isinstance(cfg, Mapping):
        raise TypeError(f"SELF_TRAIN.SIMFUSE: expected a mapping, got {type(cfg).__name__}")
    _check_keys(cfg, "SELF_TRAIN.SIMFUSE", _KEYS)
    enabled = cfg.get("ENABLED", True)
    if not isinstance(enabled, bool):
        raise TypeError(f"SELF_TRAIN.SIMFUSE.ENABLED: expected True or False, got {enabled!r}")
    return _read(cfg, open_memory=True)


def _check_keys(cfg: Mapping, where: str, allowed: Sequence[str]) -> None:
    bad = sorted(set(cfg) - set(allowed))
    if bad:
        hints = [f"{m[0]!r} for {b!r}" for b in bad for m in [difflib.get_close_matches(str(b), list(allowed), 1, 0.6)]
                 if m]
        raise ValueError(f"{where}: unknown keys {bad}; expected some of {sorted(allowed)}"
                         + (f" (did you mean {', '.join(hints)}?)" if hints else ""))


def _read(cfg: Mapping, *, open_memory: bool) -> Optional[ST3DSettings]:
    """Every value of the block checked; the memory opened only with ``open_memory``."""
    repair = cfg.get("REPAIR", True)
    if not isinstance(repair, bool):
        raise TypeError(f"SELF_TRAIN.SIMFUSE.REPAIR: expected True or False, got {repair!r}")
    weights = CMLRConfig(**_sub_mapping(cfg, "CMLR", _CMLR_KEYS))
    query = _sub_mapping(cfg, "MEMORY_QUERY", _QUERY_KEYS)
    processes = check_int(cfg.get("PROCESSES", 0), "SELF_TRAIN.SIMFUSE.PROCESSES", minimum=0)
    repair_config = _repair_config(cfg)
    on_mismatch = cfg.get("ON_MISMATCH", "warn")
    if on_mismatch not in ("warn", "raise", "ignore"):
        raise ValueError(f"SELF_TRAIN.SIMFUSE.ON_MISMATCH: on_mismatch expected 'warn', 'raise' or 'ignore', "
                         f"got {on_mismatch!r}")
    progress = cfg.get("PROGRESS", True)
    if not isinstance(progress, bool):
        raise TypeError(f"SELF_TRAIN.SIMFUSE.PROGRESS: expected True or False, got {progress!r}")
    if repair and not cfg.get("MEMORY"):
        raise ValueError("SELF_TRAIN.SIMFUSE.MEMORY: required (an ObjectMemory.save directory) unless REPAIR: False")
    if not open_memory:
        return None
    memory = None
    if repair:
        from ..memory import ObjectMemory

        memory = ObjectMemory.load(str(cfg["MEMORY"]), mmap=True)
        if query:
            memory = memory.with_config(**query)
    return ST3DSettings(memory=memory, repair=repair, weights=weights, repair_config=repair_config,
                        on_mismatch=on_mismatch, progress=progress, processes=processes,
                        memory_path=str(cfg["MEMORY"]) if cfg.get("MEMORY") else None)


def st3d_setup(cfg: Any, *, class_names: Optional[Sequence[str]] = None) -> Optional[ST3DSettings]:
    """What the patch calls at start-up whenever ``SELF_TRAIN.SIMFUSE`` is present (D-23.3).

    cfg: the ``SELF_TRAIN.SIMFUSE`` mapping; class_names: the target dataset's ``CLASS_NAMES``
    (``DATA_CONFIG_TAR.CLASS_NAMES``), the class ids of its pseudo labels.

    Checks every key and value (unknown keys — e.g. ``ENABLE`` for ``ENABLED`` — are a
    ``ValueError`` naming the valid ones); ``ENABLED`` is required. ``ENABLED: False`` returns
    None (plain ST3D) without opening the memory; ``ENABLED: True`` opens it
    (:func:`settings_from_cfg`) and checks its class names against ``class_names``
    (``ObjectMemory.check_classes``: a memory of other classes is a ``ValueError``).

    >>> st3d_setup({"ENABLED": False, "MEMORY": "/not/opened"}) is None
    True
    >>> st3d_setup({"ENABLE": True, "MEMORY": "/m"})
    Traceback (most recent call last):
        ...
    ValueError: SELF_TRAIN.SIMFUSE: unknown keys ['ENABLE']; expected some of ['CMLR', 'ENABLED', 'MEMORY', 'MEMORY_QUERY', 'ON_MISMATCH', 'PROCESSES', 'PROGRESS', 'REPAIR', 'REPAIR_CONFIG'] (did you mean 'ENABLED' for 'ENABLE'?)
    """
    if not isinstance(cfg, Mapping):
        raise TypeError(f"SELF_TRAIN.SIMFUSE: expected a mapping, got {type(cfg).__name__}")
    _check_keys(cfg, "SELF_TRAIN.SIMFUSE", _KEYS)
    if "ENABLED" not in cfg:
        raise ValueError(f"SELF_TRAIN.SIMFUSE.ENABLED: required when the block is present (True: simfuse on, False: "
                         f"plain ST3D); the block has {sorted(cfg)}")
    enabled = cfg["ENABLED"]
    if not isinstance(enabled, bool):
        raise TypeError(f"SELF_TRAIN.SIMFUSE.ENABLED: expected True or False, got {enabled!r}")
    if not enabled:
        _read(cfg, open_memory=False)
        return None
    settings = _read(cfg, open_memory=True)
    if settings.memory is not None and class_names is not None:
        settings.memory.check_classes(tuple(str(c) for c in class_names), where="ST3D SELF_TRAIN.SIMFUSE")
    return settings


