"""ST3D / OpenPCDet: repair pseudo labels at refresh, apply the edits and CMLR weights at load time.

The ST3D record (integration notes §1.3), one per frame id::

    {'gt_boxes':       (N, 9) float32 [x, y, z, dx, dy, dz, heading, signed label, score],
     'cls_scores':     (N,) or None,
     'iou_scores':     (N,) or None,
     'memory_counter': (N,) float64}

A negative label means "ignore" (score between ``NEG_THRESH`` and ``SCORE_THRESH``, or voted out by
the memory ensemble): those rows are never repaired. Only rows with label > 0 are sent to the
Object Memory.

Workflow (examples/openpcdet/README.md has the patch):

1. refresh: :func:`repair_pseudo_labels` right after ST3D's ``gather_and_dump_pseudo_label_result``
   → an :class:`~simfuse.repair.edit_store.EditStore` saved as ``simfuse_e{E}.npz`` beside
   ``ps_label_e{E}.pkl`` (refresh id ``"e{E}"``). ST3D's ``PSEUDO_LABELS`` stay raw: the memory
   ensemble keeps matching detector outputs, and it rebuilds every record with its 4 keys anyway.
2. resume: :func:`load_edit_store` (checks refresh id, memory fingerprint and — given the records —
   that the store was made from exactly these pseudo labels).
3. load time: :func:`apply_edits` in ``DatasetTemplate.fill_pseudo_labels`` (before augmentation)
   replaces the points, writes the repaired boxes into their rows and adds the aligned side key
   ``gt_weights`` (CMLR, docs/method.md §4). Weights never ride in ``gt_boxes`` columns: the
   augmentors read columns 7-8 as velocity and the assigners read the class from the last column.

Ensemble robustness (decision): edits are tied to the *original box* of each edited row
(``ScanEdit.clear_boxes``), not only to its row number. :func:`apply_edits` applies an edited
object where the record's row still holds that box (positive label); if the row moved, it follows
the box; if the box is gone (changed or removed by a rebuild), that object's edit is stale and is
skipped with a :class:`StaleEditWarning` (or raises, ``on_mismatch="raise"``), leaving the row and
its raw points exactly as ST3D would have used them.
The matching uses ``clear_boxes`` only: a store made with ``RepairConfig(clear_replacement=...)``
carries each object's extra clear region (:attr:`ScanEdit.clear_regions`) beside it, and a stale
object's region is skipped with it (docs/decisions.md D-11.8).
"""

from __future__ import annotations

from typing import Any, Callable, Dict, Mapping, NamedTuple, Optional, Sequence, Union

import numpy as np

from .._validation import check_int
from ..repair.edit_store import EditStore, EditStoreError
from .openpcdet_records import check_pseudo_labels, pseudo_labels_fingerprint, store_path
from ..repair.distributed import collective_call, dist_info, repair_frames_distributed
from ..repair.frames import Frame, repair_frames
from ..repair import RepairConfig, ScanEdit, empty_edit
from .openpcdet_apply import StaleEditError, StaleEditWarning, apply_edits

__all__ = ["StaleEditWarning", "StaleEditError", "PseudoLabelRepair", "repair_pseudo_labels", "load_edit_store",
           "apply_edits"]



class PseudoLabelRepair(NamedTuple):
    """Result of :func:`repair_pseudo_labels`.

    >>> r = PseudoLabelRepair({}, EditStore({}, refresh_id="e4", memory_id="0123456789abcdef"))
    >>> r.pseudo_labels, r.store.refresh_id
    ({}, 'e4')
    """

    pseudo_labels: Dict[str, dict]
    """frame id -> a new ST3D record (same 4 keys, ensemble-compatible): repaired boxes, voted
    label and score 1.0 in the simulated rows, every other row as given. For inspection,
    evaluation or offline (MS3D-style) use; training keeps ST3D's records raw and calls
    :func:`apply_edits`."""
    store: EditStore
    """frame id -> ScanEdit whose ``rows`` index the *original* record's rows; refresh id
    ``"e{epoch}"``; ``meta['pseudo_labels_fingerprint']`` identifies the input records."""


def repair_pseudo_labels(
    ps_dict: Mapping[str, Mapping[str, Any]],
    load_points: Callable[[str], Any],
    memory: Any,
    *,
    epoch: int,
    out_dir: Any = None,
    config: RepairConfig = RepairConfig(),
    origin: Union[Sequence[float], Callable[[str], Any]] = (0.0, 0.0, 0.0),
    chunk_frames: int = 64,
    progress: bool = True,
    group: Any = None,
    processes: int = 0,
) -> PseudoLabelRepair:
    """Repair ST3D pseudo labels after a refresh (docs/method.md §2.4, §3; integration notes §1.7).

    ps_dict: frame id -> ST3D record (validated first, :func:`check_pseudo_labels`); not modified
    load_points: ``frame_id -> (N, 3+C) float32`` — the scan exactly as ``fill_pseudo_labels``
        sees it (after FOV cropping and ``SHIFT_COOR``, all source feature columns), i.e. the
        frame the pseudo boxes were predicted in. Called only for frames with a positive row.
    memory: the :class:`~simfuse.memory.ObjectMemory` (its labels must be the target's class ids)
    epoch: the refresh epoch E of ``ps_label_e{E}.pkl``; the store's refresh id is ``f"e{E}"``
    out_dir: when given (ST3D's ``ps_label_dir``), the store is saved atomically to
        :func:`store_path` ``(out_dir, epoch)`` — only after every frame was repaired, so a
        failure leaves no file (an older store of the same name stays as it was)
    config: :class:`~simfuse.repair.RepairConfig`
    origin: (3,) sensor position in the points' frame (``SHIFT_COOR`` in ST3D, not zeros when a
        shift is configured), or a callable ``frame_id -> (3,)``
    chunk_frames, progress: as :func:`simfuse.repair_frames`
    group: ``torch.distributed`` process group (default: the default group, when initialised).
        With more than one rank, call it on **every** rank with the same ``ps_dict`` (ST3D: right
        after ``gather_and_dump_pseudo_label_result``, where every rank holds all records): the
        frames are shared out (:func:`simfuse.repair_frames_distributed`), every rank returns the
        whole result, rank 0 saves the store, and a failure on any rank — repair or save — is
        raised on every rank as the same
        :class:`~simfuse.repair.distributed.DistributedRepairError` (nobody is left waiting).
    processes: forked worker processes (per rank) for the per-frame repair work, as
        :func:`simfuse.repair_frames` (pays for the verified gate on multi-core Linux machines;
        ST3D's ``SELF_TRAIN.SIMFUSE.PROCESSES``). Default 0; the result is the same for any value.

    Only rows with label > 0 are eligible; ignored (negative) rows are never repaired.

    Example (a one-entry memory with a tiny descriptor; the frame shows the same object again):

    >>> import numpy as np
    >>> from simfuse.memory.examples import tiny_memory
    >>> memory, box, obj = tiny_memory()  # one 50-point car box in a 48-dim memory
    >>> gb = np.float32([[*box, 1, 0.4], [30, 0, 0, 4, 2, 1.5, 0, -1, 0.2]])  # the ignored row is left alone
    >>> ps = {"000001": {"gt_boxes": gb, "cls_scores": None, "iou_scores": None, "memory_counter": np.zeros(2)}}
    >>> res = repair_pseudo_labels(ps, lambda fid: obj, memory, epoch=4, config=RepairConfig.paper(), progress=False)
    >>> res.pseudo_labels["000001"]["gt_boxes"][:, 7:].tolist()  # row 0 simulated: score 1.0
    [[1.0, 1.0], [-1.0, 0.20000000298023224]]
    >>> res.store.refresh_id, res.store["000001"].rows.tolist()
    ('e4', [0])
    """
    check_pseudo_labels(ps_dict)
    epoch = check_int(epoch, "epoch", minimum=0)
    processes = check_int(processes, "processes", minimum=0)
    if not callable(load_points):
        raise TypeError(f"load_points: expected a callable frame_id -> points, got {type(load_points).__name__}")
    eligible: Dict[str, np.ndarray] = {}
    for fid, rec in ps_dict.items():
        gb = np.asarray(rec["gt_boxes"]).reshape(-1, 9)
        eligible[fid] = np.nonzero(gb[:, 7] > 0)[0].astype(np.int64)

    def frames():
        for fid, rec in ps_dict.items():
            rows = eligible[fid]
            if rows.size == 0:
                continue
            gb = np.asarray(rec["gt_boxes"], np.float64).reshape(-1, 9)[rows]
            org = origin(fid) if callable(origin) else origin
            yield Frame(fid, load_points(fid), gb[:, :7], np.round(gb[:, 7]).astype(np.int64), gb[:, 8], org)

    n_active = sum(1 for r in eligible.values() if r.size)
    _, world = dist_info(group)
    if world == 1:
        res = repair_frames(frames(), memory, config=config, refresh_id=f"e{epoch}", chunk_frames=chunk_frames,
                            progress=progress, total=n_active, processes=processes)
    else:  # sorted: ST3D's all_gather leaves the records in a different dict order on each rank
        active = sorted(fid for fid, rows in eligible.items() if rows.size)

        def load_frame(fid):
            rec = ps_dict[fid]
            gb = np.asarray(rec["gt_boxes"], np.float64).reshape(-1, 9)[eligible[fid]]
            org = origin(fid) if callable(origin) else origin
            return Frame(fid, load_points(fid), gb[:, :7], np.round(gb[:, 7]).astype(np.int64), gb[:, 8], org)

        res = repair_frames_distributed(active, load_frame, memory, config=config, refresh_id=f"e{epoch}",
                                        chunk_frames=chunk_frames, progress=progress, group=group,
                                        processes=processes)
    n_cols = res.store.n_columns
    edits: Dict[str, ScanEdit] = {}
    out: Dict[str, dict] = {}
    for fid, rec in ps_dict.items():
        rows = eligible[fid]
        new = dict(rec)
        gb = np.array(rec["gt_boxes"], copy=True).reshape(-1, 9)
        if fid in res.store:
            e = res.store[fid]
            # (ScanEdit overrides __len__, so NamedTuple._replace does not work on it)
            edits[fid] = ScanEdit(rows[e.rows], e.clear_boxes, e.boxes, e.labels, e.memory_index, e.points, e.offsets,
                                  e.clear_regions, e.scan)
            lab = res.labels[fid]
            sim_rows = rows[lab.simulated]
            gb[sim_rows, :7] = lab.boxes[lab.simulated]
            gb[sim_rows, 7] = lab.labels[lab.simulated]
            gb[sim_rows, 8] = 1.0
        else:
            edits[fid] = empty_edit(n_cols)
        new["gt_boxes"] = gb
        out[fid] = new
    meta = dict(res.store.meta)
    meta.update({"adapter": "openpcdet", "epoch": epoch, "frames_in_record": len(ps_dict),
                 "eligible_boxes": int(sum(r.size for r in eligible.values())),
                 "pseudo_labels_fingerprint": pseudo_labels_fingerprint(ps_dict)})
    store = EditStore(edits, refresh_id=f"e{epoch}", memory_id=res.store.memory_id, n_columns=n_cols, meta=meta)
    if out_dir is not None:
        path = store_path(out_dir, epoch)
        collective_call(lambda: store.save(path), ranks=0, group=group, what=f"repair_pseudo_labels: saving {path}")
    return PseudoLabelRepair(out, store)


def load_edit_store(ps_label_dir: Any, epoch: int, *, memory: Any = None, memory_id: Optional[str] = None,
                    pseudo_labels: Optional[Mapping[str, Mapping[str, Any]]] = None,
                    config: Optional[RepairConfig] = None) -> EditStore:
    """Load ``simfuse_e{epoch}.npz`` from ``ps_label_dir`` (e.g. on resume).

    Checks (:class:`~simfuse.repair.edit_store.EditStoreError` naming the file): the refresh id is
    ``f"e{epoch}"``; the memory (``memory`` or ``memory_id``) when given; given the records
    it will be applied to (``pseudo_labels``, e.g. ST3D's ``PSEUDO_LABELS`` after loading
    ``ps_label_e{epoch}.pkl``), that it was made from exactly those records; and given ``config``,
    that it was made with exactly these repair settings (:meth:`RepairConfig.fingerprint`; a store
    written before the settings were recorded fails this check).

    >>> import tempfile
    >>> from simfuse.repair import empty_edit
    >>> with tempfile.TemporaryDirectory() as d:
    ...     store = EditStore({"000001": empty_edit(4)}, refresh_id="e4", memory_id="0123456789abcdef")
    ...     _ = store.save(store_path(d, 4))
    ...     store = load_edit_store(d, 4, memory_id="0123456789abcdef")
    >>> store
    EditStore(refresh_id='e4', memory_id='0123456789abcdef', frames=1, edited_objects=0)
    """
    path = store_path(ps_label_dir, epoch)
    store = EditStore.load(path, refresh_id=f"e{epoch}", memory=memory, memory_id=memory_id)
    if pseudo_labels is not None:
        want = pseudo_labels_fingerprint(pseudo_labels)
        got = store.meta.get("pseudo_labels_fingerprint")
        if got is None:
            raise EditStoreError(f"edit store: {path} records no pseudo-label fingerprint (not made by "
                                 f"repair_pseudo_labels)")
        if got != want:
            raise EditStoreError(f"edit store: {path} was made from other pseudo labels (fingerprint {got}, these "
                                 f"records {want}); re-run repair_pseudo_labels after every refresh")
    if config is not None:
        if not isinstance(config, RepairConfig):
            raise TypeError(f"config: expected a RepairConfig or None, got {type(config).__name__}")
        got, want = store.meta.get("repair_config"), config.fingerprint()
        if got != want:
            raise EditStoreError(f"edit store: {path} was made with other repair settings (fingerprint {got}, "
                                 f"these settings {want})" if got else
                                 f"edit store: {path} records no repair settings (written before they were recorded)")
    return store


# ------------------------------------------------------------------------------------ load time
