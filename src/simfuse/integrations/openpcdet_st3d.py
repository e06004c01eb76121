"""ST3D glue: the ``SELF_TRAIN.SIMFUSE`` yaml block, the refresh and the resume of one ST3D run.

Part of :mod:`simfuse.integrations.openpcdet` (import from there). These are the three calls
``examples/openpcdet/st3d.patch`` adds to ``pcdet/utils/self_training_utils.py``; the yaml key
names stay here, the core never sees them.

``SELF_TRAIN.SIMFUSE`` (every key but ``MEMORY`` optional)::

    SIMFUSE:
        ENABLED: True
        MEMORY: /path/to/memory         # ObjectMemory.save() directory of the source gt database
        REPAIR: True                    # False: CMLR weights only, no point replacement
        MEMORY_QUERY: {K: 8, DELTA_1: 0.8, DELTA_N: 0.6}   # query-time overrides (ObjectMemory.with_config)
        CMLR: {GAMMA: 1.0, OMEGA_MIN: 0.1, BETA: 0.5}     # simfuse.CMLRConfig (method.md §4)
        REPAIR_CONFIG:                  # simfuse.RepairConfig; every key optional, defaults RepairConfig()
            GATE: verified              # verified (default): RepairConfig() | paper: RepairConfig.paper(), method.md §2.4
            PRESET: [vehicle, drone]    # GATE: paper only: RepairConfig.paper(simulation=simulation_preset(source, target))
            CLEAR_REPLACEMENT: False    # True: Eq. 6 also clears raw non-ground points in the new box
        ON_MISMATCH: warn               # apply_edits: warn | raise | ignore
        PROGRESS: True                  # tqdm bar during the repair (rank 0)
        PROCESSES: 0                    # forked worker processes per rank for the repair (simfuse.repair_frames)

``GATE`` defaults to ``verified`` since docs/decisions.md D-11.18 (it follows ``RepairConfig()``);
the verified gate wants a calibrated memory (``ObjectMemory.calibrate`` before ``save``), else each
refresh warns and uses built-in thresholds. ``GATE: paper`` (optionally with ``PRESET``) is the
paper's repair as before D-11.18. ``PROCESSES`` (int >= 0, default 0: the repair in the
training process) forks that many workers on every rank at each refresh for the per-frame repair
work; it pays for the verified gate on multi-core Linux machines and changes no result (D-12.8).
"""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path
from typing import Any, Callable, Mapping, Optional, Sequence

from .._validation import check_int
from ..cmlr import CMLRConfig
from ..repair import ClearReplacement, RepairConfig
from ..simulation import simulation_preset
from ..repair.distributed import collective_call, dist_info
from ..repair.edit_store import EditStore, EditStoreError
from .openpcdet_labels import load_edit_store, repair_pseudo_labels

__all__ = ["ST3DSettings", "settings_from_cfg", "refresh_edit_store", "resume_edit_store"]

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
    """Replace unreliable pseudo objects (method.md §2-§3); ``False``: CMLR weights only."""
    weights: CMLRConfig = CMLRConfig()
    """CMLR parameters (method.md §4; defaults: :class:`~simfuse.cmlr.CMLRConfig`)."""
    repair_config: RepairConfig = RepairConfig()
    """Repair parameters (defaults: :class:`~simfuse.repair.RepairConfig`)."""
    on_mismatch: str = "warn"
    """:func:`~simfuse.integrations.openpcdet.apply_edits` ``on_mismatch``."""
    progress: bool = True
    """tqdm bar during the refresh (rank 0)."""
    processes: int = 0
    """Forked worker processes per rank for the per-frame repair work (:func:`simfuse.repair_frames`
    ``processes``); 0: in the training process."""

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
    bad = sorted(set(sub) - set(allowed))
    if bad:
        raise ValueError(f"SELF_TRAIN.SIMFUSE.{key}: unknown keys {bad}; expected some of {sorted(allowed)}")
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
    ValueError: SELF_TRAIN.SIMFUSE: unknown keys ['MEMORY_DIR']; expected some of ['CMLR', 'ENABLED', 'MEMORY', 'MEMORY_QUERY', 'ON_MISMATCH', 'PROCESSES', 'PROGRESS', 'REPAIR', 'REPAIR_CONFIG']
    """
    if not isinstance(cfg, Mapping):
        raise TypeError(f"SELF_TRAIN.SIMFUSE: expected a mapping, got {type(cfg).__name__}")
    bad = sorted(set(cfg) - set(_KEYS))
    if bad:
        raise ValueError(f"SELF_TRAIN.SIMFUSE: unknown keys {bad}; expected some of {sorted(_KEYS)}")
    repair = bool(cfg.get("REPAIR", True))
    weights = CMLRConfig(**_sub_mapping(cfg, "CMLR", _CMLR_KEYS))
    query = _sub_mapping(cfg, "MEMORY_QUERY", _QUERY_KEYS)
    processes = check_int(cfg.get("PROCESSES", 0), "SELF_TRAIN.SIMFUSE.PROCESSES", minimum=0)
    memory = None
    if repair:
        if not cfg.get("MEMORY"):
            raise ValueError("SELF_TRAIN.SIMFUSE.MEMORY: required (an ObjectMemory.save directory) unless REPAIR: False")
        from ..memory import ObjectMemory

        memory = ObjectMemory.load(str(cfg["MEMORY"]), mmap=True)
        if query:
            memory = memory.with_config(**query)
    return ST3DSettings(memory=memory, repair=repair, weights=weights, repair_config=_repair_config(cfg),
                        on_mismatch=str(cfg.get("ON_MISMATCH", "warn")), progress=bool(cfg.get("PROGRESS", True)),
                        processes=processes)


def _origin(shift: Optional[Sequence[float]]):
    return (0.0, 0.0, 0.0) if not shift else tuple(float(v) for v in shift)


def refresh_edit_store(ps_dict: Mapping[str, Mapping[str, Any]], load_points: Callable[[str], Any],
                       settings: ST3DSettings, *, epoch: int, out_dir: Any,
                       origin: Optional[Sequence[float]] = None, group: Any = None) -> Optional[EditStore]:
    """Repair ST3D's refreshed ``PSEUDO_LABELS`` (after ``gather_and_dump_pseudo_label_result``,
    where every rank holds all of them) and return the store every rank applies.

    ps_dict: ST3D's ``PSEUDO_LABELS``; load_points: ``dataset.simfuse_points``; epoch: the
    refresh epoch; out_dir: ``ps_label_dir`` (``simfuse_e{epoch}.npz`` is written there by rank
    0); origin: ``DATA_CONFIG_TAR.SHIFT_COOR`` (the sensor position in the boxes' frame), ``None``
    for none; group: a ``torch.distributed`` group (default group when initialised).

    Under ``torch.distributed`` the frames are shared out over the ranks and every rank ends with
    the whole store (:func:`~simfuse.integrations.openpcdet.repair_pseudo_labels`); when any rank
    fails, every rank raises the same :class:`~simfuse.repair.distributed.DistributedRepairError`.
    Returns ``None`` when ``settings.repair`` is False (weights only).

    Example (a one-entry memory with a tiny descriptor; the frame shows the same object again):

    >>> import tempfile
    >>> import numpy as np
    >>> from simfuse.descriptor import DescriptorConfig
    >>> from simfuse.memory import MemoryConfig, ObjectMemory, SourceInstance
    >>> tiny = DescriptorConfig(n_points=16, embed_dim=12, n_stages=2, k=4)
    >>> box = np.array([10.0, 0, 0, 4, 2, 1.5, 0])
    >>> obj = (np.random.default_rng(0).uniform(-0.5, 0.5, (50, 3)) * box[3:6] + box[:3]).astype(np.float32)
    >>> memory = ObjectMemory.build([SourceInstance(obj, box, 1, np.zeros(3), "src", 0)],
    ...                             MemoryConfig(descriptor=tiny, index="exact"), progress=False)
    >>> ps = {"000001": {"gt_boxes": np.float32([[*box, 1, 0.4]]), "cls_scores": None, "iou_scores": None,
    ...                  "memory_counter": np.zeros(1)}}
    >>> with tempfile.TemporaryDirectory() as d:
    ...     settings = ST3DSettings(memory, repair_config=RepairConfig.paper(), progress=False)
    ...     store = refresh_edit_store(ps, lambda fid: obj, settings, epoch=4, out_dir=d)
    >>> store.refresh_id, store["000001"].rows.tolist()
    ('e4', [0])
    """
    if not isinstance(settings, ST3DSettings):
        raise TypeError(f"settings: expected ST3DSettings (settings_from_cfg), got {type(settings).__name__}")
    if not settings.repair:
        return None
    res = repair_pseudo_labels(ps_dict, load_points, settings.memory, epoch=epoch, out_dir=out_dir,
                               config=settings.repair_config, origin=_origin(origin),
                               progress=settings.progress, group=group, processes=settings.processes)
    return res.store


def _epoch_of(ps_pkl: Any) -> int:
    m = re.findall(r"ps_label_e(\d+)\.pkl$", Path(str(ps_pkl)).name)
    return int(m[0]) if m else 0  # INIT_PS: ST3D dumps it as ps_label_e0.pkl


def resume_edit_store(ps_dict: Mapping[str, Mapping[str, Any]], ps_pkl: Any, load_points: Callable[[str], Any],
                      settings: ST3DSettings, *, out_dir: Any, origin: Optional[Sequence[float]] = None,
                      group: Any = None) -> Optional[EditStore]:
    """The store for the pseudo labels ``check_already_exsit_pseudo_label`` just loaded.

    ps_pkl: what it returned (``.../ps_label_e{E}.pkl``, or the ``INIT_PS`` path = epoch 0).
    Loads ``simfuse_e{E}.npz`` from ``out_dir`` if it was made from exactly these records by this
    memory with these repair settings; otherwise (missing, another memory or ``REPAIR_CONFIG``,
    labels changed, e.g. ``INIT_PS``) repairs them again, as at a refresh. Every rank takes the same decision (a rank that cannot read the file
    makes all of them repair). Returns ``None`` when ``settings.repair`` is False.

    >>> resume_edit_store({}, "ps_label_e4.pkl", lambda fid: None, ST3DSettings(None, repair=False), out_dir=".")
    """
    if not isinstance(settings, ST3DSettings):
        raise TypeError(f"settings: expected ST3DSettings (settings_from_cfg), got {type(settings).__name__}")
    if not settings.repair:
        return None
    epoch = _epoch_of(ps_pkl)

    def try_load():
        try:
            return load_edit_store(out_dir, epoch, memory=settings.memory, pseudo_labels=ps_dict,
                                   config=settings.repair_config)
        except EditStoreError:
            return None

    _, world = dist_info(group)
    store = try_load() if world == 1 else None
    if world > 1:
        loaded = collective_call(lambda: try_load(), group=group, what="resume_edit_store",
                                 share=lambda s: s is not None)
        store = loaded.result if all(loaded.shared) else None
    if store is not None:
        return store
    return refresh_edit_store(ps_dict, load_points, settings, epoch=epoch, out_dir=out_dir, origin=origin, group=group)
