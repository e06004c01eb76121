"""ST3D glue, run time: the refresh, the resume and the start-of-training log line of one ST3D run.

Part of :mod:`simfuse.integrations.openpcdet` (import from there); ``examples/openpcdet/st3d.patch``
calls :func:`refresh_edit_store` after every refresh and :func:`st3d_resume` at the start of
``train_model_st``, then logs :func:`start_log_line` — what simfuse will do in this run (memory,
entries, classes, calibration, gate, whether the edit store was resumed; docs/decisions.md D-23.4).

On resume a saved store is used only if it was made from these pseudo labels with this memory and
these repair settings (else the labels are repaired again, and the log line says why), with the
sensor origin this run uses (``SHIFT_COOR``) and on the scans this run loads: a few frames are read
with ``load_points`` and checked against the store's per-frame provenance
(:meth:`~simfuse.repair.edit_store.EditStore.check_scan`, D-23.1). Another origin or point frame
— e.g. a store made by ``simfuse repair`` on raw velodyne scans while ST3D shifts them by
``SHIFT_COOR`` — raises :class:`~simfuse.repair.ScanMismatchError` naming the frame.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any, Callable, Mapping, NamedTuple, Optional, Sequence

import numpy as np

from ..repair import RepairConfig, ScanMismatchError  # RepairConfig: the doctests' namespace
from ..repair.distributed import collective_call, dist_info
from ..repair.edit_store import EditStore, EditStoreError
from .openpcdet_labels import load_edit_store, repair_pseudo_labels
from .openpcdet_records import store_path
from .openpcdet_st3d import ST3DSettings

__all__ = ["refresh_edit_store", "resume_edit_store", "ST3DResume", "st3d_resume", "start_log_line"]

RESUME_CHECK_FRAMES = 3
"""Frames whose scans are re-read and checked against the store on resume (those with edits
first; docs/decisions.md D-23.1)."""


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
    >>> from simfuse.memory.examples import tiny_memory
    >>> memory, box, obj = tiny_memory()  # one 50-point car box in a 48-dim memory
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


class ST3DResume(NamedTuple):
    """Result of :func:`st3d_resume`.

    >>> ST3DResume(None, "weights only", "REPAIR: False").status
    'weights only'
    """

    store: Optional[EditStore]
    """The store to apply (None: no repair yet, or ``REPAIR: False``)."""
    status: str
    """``"resumed"`` (the saved store, checked), ``"repaired again"`` (no usable saved store),
    ``"none yet"`` (no pseudo labels yet: the first refresh makes the store) or ``"weights only"``."""
    detail: str
    """The file used, or why the saved store was not used."""


def _check_provenance(store: EditStore, path: Path, ps_dict: Mapping[str, Any], load_points: Callable[[str], Any],
                      origin: Sequence[float]) -> str:
    """Raise :class:`ScanMismatchError` when ``store`` was made with another origin or on other scans."""
    where = f"ST3D resume ({path})"
    if not store.has_provenance:
        store.check_scan("", np.zeros((0, 3), np.float32), where=where)  # the one-time ProvenanceWarning
        return "no provenance recorded (format < 3): not checked"
    want = [round(float(v), 6) for v in origin]
    other = [o for o in store.origins if not np.allclose(o, want, atol=1e-4)]
    if other:
        raise ScanMismatchError(
            f"{where}: the store was repaired with sensor origin {other[0]}, this run's DATA_CONFIG_TAR.SHIFT_COOR gives "
            f"{want}: the boxes, the scans and the origin must all be in ST3D's shifted frame (`simfuse repair "
            f"--shift-coor X Y Z` for a store made outside ST3D); delete {path} to have ST3D repair the labels again")
    stamped = [f for f in store if store[f].scan is not None and f in ps_dict]
    stamped.sort(key=lambda f: (store[f].n_objects == 0, f))
    for fid in stamped[:RESUME_CHECK_FRAMES]:
        try:
            store.check_scan(fid, np.asarray(load_points(fid)), where=where, count="raise")
        except ScanMismatchError as exc:
            raise ScanMismatchError(f"{exc}. Delete {path} to have ST3D repair the labels again on its own scans") \
                from None
    return f"{min(len(stamped), RESUME_CHECK_FRAMES)} frames' scans checked"


def st3d_resume(ps_dict: Mapping[str, Mapping[str, Any]], ps_pkl: Any, load_points: Callable[[str], Any],
                settings: ST3DSettings, *, out_dir: Any, origin: Optional[Sequence[float]] = None,
                group: Any = None) -> ST3DResume:
    """The store for the pseudo labels ``check_already_exsit_pseudo_label`` just loaded, and what
    was done (:class:`ST3DResume`, for :func:`start_log_line`).

    ps_pkl: what it returned (``.../ps_label_e{E}.pkl``, the ``INIT_PS`` path = epoch 0, or None:
    no pseudo labels yet). Loads ``simfuse_e{E}.npz`` from ``out_dir`` if it was made from exactly
    these records by this memory with these repair settings; otherwise (missing, another memory or
    ``REPAIR_CONFIG``, labels changed, e.g. ``INIT_PS``) repairs them again, as at a refresh. A
    store that passes those checks but was made with another origin or on other scans raises
    :class:`~simfuse.repair.ScanMismatchError` (module docstring). Every rank takes the same
    decision (a rank that cannot read the file makes all of them repair).

    >>> st3d_resume({}, None, lambda fid: None, ST3DSettings(None, repair=False), out_dir=".").status
    'weights only'
    """
    if not isinstance(settings, ST3DSettings):
        raise TypeError(f"settings: expected ST3DSettings (settings_from_cfg), got {type(settings).__name__}")
    if not settings.repair:
        return ST3DResume(None, "weights only", "REPAIR: False")
    if ps_pkl is None:
        return ST3DResume(None, "none yet", "no pseudo labels yet: the first refresh makes the store")
    epoch = _epoch_of(ps_pkl)
    path = store_path(out_dir, epoch)
    reasons = []

    def try_load():
        try:
            store = load_edit_store(out_dir, epoch, memory=settings.memory, pseudo_labels=ps_dict,
                                    config=settings.repair_config)
        except EditStoreError as exc:
            reasons.append(str(exc))
            return None
        return store, _check_provenance(store, path, ps_dict, load_points, _origin(origin))

    _, world = dist_info(group)
    loaded = try_load() if world == 1 else None
    if world > 1:
        res = collective_call(lambda: try_load(), group=group, what="resume_edit_store", share=lambda s: s is not None)
        loaded = res.result if all(res.shared) else None
    if loaded is not None:
        return ST3DResume(loaded[0], "resumed", f"{path} ({loaded[1]})")
    store = refresh_edit_store(ps_dict, load_points, settings, epoch=epoch, out_dir=out_dir, origin=origin, group=group)
    why = reasons[0] if reasons else "another rank could not use it"
    return ST3DResume(store, "repaired again", f"{path} not used: {why}")


def resume_edit_store(ps_dict: Mapping[str, Mapping[str, Any]], ps_pkl: Any, load_points: Callable[[str], Any],
                      settings: ST3DSettings, *, out_dir: Any, origin: Optional[Sequence[float]] = None,
                      group: Any = None) -> Optional[EditStore]:
    """:func:`st3d_resume`'s store only (the call of patches before D-23.4).

    >>> resume_edit_store({}, "ps_label_e4.pkl", lambda fid: None, ST3DSettings(None, repair=False), out_dir=".")
    """
    return st3d_resume(ps_dict, ps_pkl, load_points, settings, out_dir=out_dir, origin=origin, group=group).store


def start_log_line(settings: Optional[ST3DSettings], resume: Optional[ST3DResume] = None) -> str:
    """One line saying what simfuse will do in this run (the patch logs it at the start of training).

    >>> start_log_line(None)
    'simfuse: off (SELF_TRAIN.SIMFUSE absent or ENABLED: False): plain ST3D'
    >>> start_log_line(ST3DSettings(None, repair=False), ST3DResume(None, "weights only", "REPAIR: False"))
    'simfuse: on; REPAIR: False (CMLR weights only: gamma=1.0, omega_min=0.1, beta=0.5)'
    """
    if settings is None:
        return "simfuse: off (SELF_TRAIN.SIMFUSE absent or ENABLED: False): plain ST3D"
    w = settings.weights
    cmlr = f"gamma={w.gamma}, omega_min={w.omega_min}, beta={w.beta}"
    if not settings.repair:
        return f"simfuse: on; REPAIR: False (CMLR weights only: {cmlr})"
    mem = settings.memory
    names = getattr(mem, "class_names", None)
    gate = settings.repair_config.gate.name
    calibrated = mem.calibration is not None
    cal = ("calibrated" if calibrated else
           "NOT calibrated (the verified gate uses built-in thresholds: `simfuse memory calibrate`)"
           if gate == "verified" else "not calibrated (not used by the paper gate)")
    store = "not known yet" if resume is None else f"{resume.status}: {resume.detail}"
    return (f"simfuse: on; memory {settings.memory_path or '(given in code)'} ({len(mem)} entries, classes "
            f"{list(names) if names else 'not recorded'}, {cal}); gate {gate}; CMLR {cmlr}; "
            f"on_mismatch {settings.on_mismatch}; edit store {store}")
