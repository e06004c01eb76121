"""MMDetection3D: conversions at the edge and refresh-time repair (the refresh files are in
:mod:`~simfuse.integrations.mmdet3d_files`, re-exported here).

Part of :mod:`simfuse.integrations.mmdet3d` (import from there). Pure numpy; torch tensors are
accepted where documented and never required; neither mmdet3d nor mmengine is imported here.

MMDetection3D conventions translated here (integration notes §3.2, §4; docs/method.md §1):

- boxes ``bboxes_3d`` / ``gt_bboxes_3d`` are ``LiDARInstance3DBoxes``: ``(M, 7)``
  ``[x, y, z_bottom, dx, dy, dz, yaw]`` or ``(M, 9)`` with ``(vx, vy)`` (nuScenes) — the *bottom*
  centre; simfuse's core gets centre boxes ``(M, 7)``;
- labels ``labels_3d`` / ``gt_labels_3d`` are 0-based class indices; simfuse's are ``>= 1``
  (``simfuse = mmdet3d + 1``; the memory's label 1 is the dataset's class 0);
- ``sample_idx`` (int or str) names a sample; simfuse frame ids are ``str(sample_idx)``.

A refresh at epoch E (:func:`repair_predictions`) writes, into one directory:

- ``simfuse_e{E}.npz`` — the :class:`~simfuse.repair.edit_store.EditStore` (refresh id ``"e{E}"``; the
  edits' ``rows`` index the sample's rows in the pseudo-label file);
- ``simfuse_e{E}_labels.npz`` — the repaired pseudo labels of every predicted sample, in
  MMDetection3D's conventions (format in :func:`save_pseudo_labels`);
- ``simfuse_latest.json`` — the pointer to the current refresh, written last (the commit point);
  :class:`~simfuse.integrations.mmdet3d.ApplySimFuseEdits` follows it.
"""

from __future__ import annotations

from typing import Any, Callable, Dict, Mapping, NamedTuple, Optional, Sequence, Tuple, Union

import numpy as np

from .._validation import check_array, check_int, check_points, check_vector, is_torch_tensor
from ..boxes import boxes_from_bottom_center, boxes_to_bottom_center
from ..repair.edit_store import EditStore
from ..repair.frames import Frame
from ..repair import RepairConfig, ScanEdit, empty_edit
from .mmdet3d_files import (POINTER_NAME, PseudoLabels, RefreshState, clear_refresh, find_refreshes, labels_path,
                            load_pseudo_labels, load_refresh, publish_refresh, save_pseudo_labels, store_path)

__all__ = ["iter_gt_database", "as_array", "frame_from_predictions", "labels_to_mmdet3d", "PseudoLabels",
           "Mmdet3dRefresh", "RefreshState", "repair_predictions", "store_path", "labels_path", "POINTER_NAME",
           "save_pseudo_labels", "load_pseudo_labels", "publish_refresh", "clear_refresh", "load_refresh",
           "find_refreshes"]




def iter_gt_database(dbinfos: Any, root: Any = None, *, classes: Optional[Sequence[str]] = None, min_points: int = 1,
                     num_point_features: int = 4):
    """Source instances from an MMDetection3D gt database (``{prefix}_dbinfos_train.pkl``):
    :func:`simfuse.io.iter_mmdet3d_gt_database` (bottom-centre boxes and points converted to the
    centre convention; class label = position in ``classes`` + 1, i.e. mmdet3d's 0-based index
    + 1 when ``classes`` is the config's ``class_names``).

    >>> import tempfile
    >>> import numpy as np
    >>> from simfuse.io import write_mmdet3d_gt_database
    >>> from simfuse.synthetic import Scene
    >>> pts = np.float32([[10, 0, -1, 0.5], [10.5, 0.2, -0.8, 0.3], [30, 0, 0, 0.1]])
    >>> scene = Scene(pts, [[10, 0, -1.05, 4.4, 1.8, 1.5, 0.3]], [1], [2], np.zeros(3), "vehicle", "f0",
    ...               1.8, 0.0, 0.0)
    >>> with tempfile.TemporaryDirectory() as d:
    ...     (inst,) = iter_gt_database(write_mmdet3d_gt_database([scene], d), classes=["Car"])
    >>> inst.label, inst.points.shape, inst.box.round(4).tolist()  # centre z again
    (1, (2, 4), [10.0, 0.0, -1.05, 4.4, 1.8, 1.5, 0.3])
    """
    from ..io import iter_mmdet3d_gt_database

    return iter_mmdet3d_gt_database(dbinfos, root, classes=classes, min_points=min_points,
                                    num_point_features=num_point_features)


# ------------------------------------------------------------------------------ conversions
def as_array(x: Any, name: str) -> np.ndarray:
    """A numpy view of ``x``: a numpy array, a torch tensor (any device), or an mmdet3d structure
    with a ``.tensor`` (``LiDARInstance3DBoxes``, ``LiDARPoints``).

    >>> import torch
    >>> from types import SimpleNamespace
    >>> as_array(torch.ones(2, 7), "b").shape, as_array(SimpleNamespace(tensor=torch.zeros(3, 4)), "p").dtype
    ((2, 7), dtype('float32'))
    """
    if hasattr(x, "tensor") and not isinstance(x, np.ndarray):
        x = x.tensor
    if is_torch_tensor(x):
        return x.detach().cpu().numpy()
    if isinstance(x, (np.ndarray, list, tuple)):
        return np.asarray(x)
    raise TypeError(f"{name}: expected a numpy array, a torch tensor or an object with .tensor, got {type(x).__name__}")


def _check_predictions(bboxes_3d: Any, scores_3d: Any, labels_3d: Any, where: str):
    b = as_array(bboxes_3d, f"{where} bboxes_3d")
    if b.ndim != 2 or b.shape[1] not in (7, 9):
        raise ValueError(f"{where} bboxes_3d: expected shape (M, 7) or (M, 9) (LiDARInstance3DBoxes, bottom centre), "
                         f"got {tuple(b.shape)}")
    boxes = check_array(b, f"{where} bboxes_3d", shape=(None, b.shape[1]))
    m = boxes.shape[0]
    if m and np.any(boxes[:, 3:6] <= 0):
        raise ValueError(f"{where} bboxes_3d: non-positive sizes dx, dy, dz in rows "
                         f"{np.nonzero(np.any(boxes[:, 3:6] <= 0, axis=1))[0][:5].tolist()}")
    scores = check_array(as_array(scores_3d, f"{where} scores_3d"), f"{where} scores_3d", shape=(m,))
    if m and (scores.min() < 0 or scores.max() > 1):
        raise ValueError(f"{where} scores_3d: expected values in [0, 1], got range [{scores.min():.6g}, "
                         f"{scores.max():.6g}]")
    labels = check_array(as_array(labels_3d, f"{where} labels_3d"), f"{where} labels_3d", shape=(m,), dtype=np.int64,
                         kind="int")
    if m and labels.min() < 0:
        raise ValueError(f"{where} labels_3d: expected 0-based class indices >= 0 (mmdet3d), got minimum "
                         f"{int(labels.min())}")
    return boxes, scores, labels


def frame_from_predictions(sample_idx: Any, points: Any, bboxes_3d: Any, scores_3d: Any, labels_3d: Any, *,
                           origin: Any = (0.0, 0.0, 0.0)) -> Frame:
    """One sample's mmdet3d predictions as a simfuse :class:`~simfuse.Frame`.

    points: (N, 3+C) float32 (numpy, tensor or ``LiDARPoints``) — the scan as the training
        pipeline sees it right after ``LoadAnnotations3D`` (the frame the boxes are in)
    bboxes_3d: (M, 7|9) — bottom-centre boxes (velocity columns are dropped for the core)
    scores_3d: (M,) in [0, 1]; labels_3d: (M,) int, 0-based
    origin: (3,) sensor position in the points' frame
    returns ``Frame(str(sample_idx), points, centre boxes (M, 7), labels + 1, scores, origin)``.

    >>> import numpy as np
    >>> f = frame_from_predictions(7, np.zeros((5, 4), np.float32), np.array([[10, 0, -1.8, 4, 2, 1.5, 0]]),
    ...                            np.array([0.6]), np.array([0]))
    >>> f.frame_id, f.boxes.tolist(), f.labels.tolist()  # centre z, labels + 1
    ('7', [[10.0, 0.0, -1.05, 4.0, 2.0, 1.5, 0.0]], [1])
    """
    where = f"predictions[{sample_idx!r}]"
    boxes, scores, labels = _check_predictions(bboxes_3d, scores_3d, labels_3d, where)
    pts = check_points(as_array(points, f"points of {sample_idx!r}"), f"points of {sample_idx!r}")
    return Frame(str(sample_idx), pts, boxes_from_bottom_center(boxes[:, :7]), labels + 1, scores,
                 check_vector(origin, "origin"))


def labels_to_mmdet3d(boxes: Any, labels: Any) -> Tuple[np.ndarray, np.ndarray]:
    """simfuse centre boxes (M, 7) and labels >= 1 -> mmdet3d bottom-centre boxes (M, 7) float64
    and 0-based labels (M,) int64.

    >>> import numpy as np
    >>> b, lab = labels_to_mmdet3d(np.array([[10, 0, -1.05, 4, 2, 1.5, 0]]), np.array([2]))
    >>> b.tolist(), lab.tolist()
    ([[10.0, 0.0, -1.8, 4.0, 2.0, 1.5, 0.0]], [1])
    """
    b = boxes_to_bottom_center(check_array(boxes, "boxes", shape=(None, 7)))
    lab = check_array(labels, "labels", shape=(b.shape[0],), dtype=np.int64, kind="int")
    if lab.size and lab.min() < 1:
        raise ValueError(f"labels: expected simfuse labels >= 1, got minimum {int(lab.min())}")
    return b, lab - 1


# ------------------------------------------------------------------------------ refresh
class Mmdet3dRefresh(NamedTuple):
    """Result of :func:`repair_predictions`.

    >>> r = Mmdet3dRefresh(EditStore({}, refresh_id="e0", memory_id="0123456789abcdef"), {})
    >>> r.store.refresh_id, r.pseudo_labels
    ('e0', {})
    """

    store: EditStore
    """str(sample_idx) -> ScanEdit (rows index ``pseudo_labels[sid]`` rows); refresh id ``"e{E}"``."""
    pseudo_labels: Dict[str, PseudoLabels]
    """str(sample_idx) -> repaired pseudo labels (every predicted sample, sorted by sample_idx)."""


def _sort_key(k: Any):
    return (0, int(k), "") if isinstance(k, (int, np.integer)) and not isinstance(k, bool) else (1, 0, str(k))


def _thresholds(score_thr: Union[float, Sequence[float]]) -> Callable[[np.ndarray], np.ndarray]:
    if isinstance(score_thr, (int, float, np.floating, np.integer)) and not isinstance(score_thr, bool):
        t = float(score_thr)
        if not 0.0 <= t <= 1.0:
            raise ValueError(f"score_thr: expected a value in [0, 1], got {score_thr!r}")
        return lambda labels: np.full(labels.shape, t)
    arr = check_array(list(score_thr), "score_thr", shape=(None,))
    if arr.size == 0 or arr.min() < 0 or arr.max() > 1:
        raise ValueError(f"score_thr: expected one value in [0, 1] per class, got {arr.tolist()}")

    def per_class(labels: np.ndarray) -> np.ndarray:
        if labels.size and labels.max() >= arr.size:
            raise ValueError(f"score_thr: {arr.size} per-class thresholds, predicted class {int(labels.max())}")
        return arr[labels]

    return per_class


def repair_predictions(
    predictions: Mapping[Any, Tuple[Any, Any, Any]],
    load_points: Callable[[Any], Any],
    memory: Any,
    *,
    epoch: int,
    out_dir: Any = None,
    config: RepairConfig = RepairConfig(),
    memory_config: Any = None,
    score_thr: Union[float, Sequence[float]] = 0.0,
    origin: Any = (0.0, 0.0, 0.0),
    chunk_frames: int = 64,
    progress: bool = False,
    group: Any = None,
    processes: int = 0,
) -> Mmdet3dRefresh:
    """Repair one refresh's mmdet3d predictions (docs/method.md §2.4, §3), sharded over the ranks of a
    ``torch.distributed`` group when one is initialised (:mod:`simfuse.repair.distributed`).

    predictions: ``sample_idx -> (bboxes_3d (M, 7|9) bottom centre, scores_3d (M,), labels_3d
        (M,) 0-based)`` — numpy, tensors or ``LiDARInstance3DBoxes``; the same on every rank
    load_points: ``sample_idx -> (N, 3+C) float32`` — the scan exactly as
        :class:`ApplySimFuseEdits` will see ``results['points']`` (after ``LoadPointsFromFile`` /
        ``LoadPointsFromMultiSweeps``, same ``use_dim``); called only for samples with a box left
    memory: the memory directory (each rank opens it memory-mapped, read-only) or an ObjectMemory;
        its labels are the dataset's 0-based classes + 1
    epoch: the refresh epoch E (refresh id ``"e{E}"``)
    out_dir: when given, rank 0 writes ``simfuse_e{E}.npz``, ``simfuse_e{E}_labels.npz`` and then
        the pointer (all atomic, only after every sample was repaired; on failure nothing is
        published); other ranks wait for it, and a failure on rank 0 raises the same
        :class:`~simfuse.repair.distributed.DistributedRepairError` on every rank
    config, memory_config, chunk_frames, progress, group, processes: as
        :func:`simfuse.repair.distributed.repair_frames_distributed` (``processes``: forked worker
        processes per rank for the per-frame repair work; pays for the verified gate on multi-core
        Linux machines; default 0; the result is the same for any value)
    score_thr: boxes below it (a float, or one per 0-based class) are dropped from the pseudo labels
    origin: (3,) sensor position, or a callable ``sample_idx -> (3,)``

    Example (a one-entry memory with a tiny descriptor; sample 7 shows the same object again):

    >>> import os, tempfile
    >>> import numpy as np
    >>> from simfuse.memory.examples import tiny_memory
    >>> memory, box, obj = tiny_memory()  # one 50-point car box in a 48-dim memory
    >>> preds = {7: (np.array([[10, 0, -0.75, 4, 2, 1.5, 0], [30, 0, -0.75, 4, 2, 1.5, 0]]),  # bottom centre
    ...              np.array([0.4, 0.05]), np.array([0, 0]))}
    >>> with tempfile.TemporaryDirectory() as d:
    ...     res = repair_predictions(preds, lambda sid: obj, memory, epoch=0, out_dir=d, score_thr=0.1,
    ...                              config=RepairConfig.paper())
    ...     files = sorted(os.listdir(d))
    >>> files
    ['simfuse_e0.npz', 'simfuse_e0_labels.npz', 'simfuse_latest.json']
    >>> p = res.pseudo_labels["7"]  # the low-score box was dropped; the other one simulated
    >>> p.boxes_3d.shape, p.simulated.tolist(), p.scores_3d.tolist(), res.store["7"].n_objects
    ((1, 7), [True], [1.0], 1)
    """
    from ..repair.distributed import collective_call, repair_frames_distributed

    if not isinstance(predictions, Mapping):
        raise TypeError(f"predictions: expected a dict sample_idx -> (bboxes_3d, scores_3d, labels_3d), got "
                        f"{type(predictions).__name__}")
    if not callable(load_points):
        raise TypeError(f"load_points: expected a callable sample_idx -> points, got {type(load_points).__name__}")
    epoch = check_int(epoch, "epoch", minimum=0)
    processes = check_int(processes, "processes", minimum=0)
    thr = _thresholds(score_thr)
    keys = sorted(predictions, key=_sort_key)
    if len({str(k) for k in keys}) != len(keys):
        raise ValueError("predictions: two sample_idx have the same str() (frame ids must be unique)")
    kept: Dict[str, Tuple[Any, np.ndarray, np.ndarray, np.ndarray]] = {}
    for k in keys:
        pred = predictions[k]
        if not isinstance(pred, (tuple, list)) or len(pred) != 3:
            raise TypeError(f"predictions[{k!r}]: expected a tuple (bboxes_3d, scores_3d, labels_3d)")
        b, s, lab = _check_predictions(*pred, where=f"predictions[{k!r}]")
        keep = s >= thr(lab)
        kept[str(k)] = (k, b[keep], s[keep], lab[keep])
    active = [k for k in keys if kept[str(k)][1].shape[0]]

    def load_frame(k):
        _, b, s, lab = kept[str(k)]
        org = origin(k) if callable(origin) else origin
        return frame_from_predictions(k, load_points(k), b, s, lab, origin=org)

    res = repair_frames_distributed(active, load_frame, memory, config=config, refresh_id=f"e{epoch}",
                                    memory_config=memory_config, chunk_frames=chunk_frames, progress=progress,
                                    group=group, processes=processes)
    n_cols = res.store.n_columns
    edits: Dict[str, ScanEdit] = {}
    out: Dict[str, PseudoLabels] = {}
    for k in keys:
        sid = str(k)
        _, b, s, lab = kept[sid]
        boxes = b.astype(np.float32)
        labels, scores, sim = lab.copy(), s.astype(np.float32), np.zeros(b.shape[0], bool)
        if sid in res.labels:
            r = res.labels[sid]
            sim = r.simulated.copy()
            bottom, lab0 = labels_to_mmdet3d(r.boxes[sim], r.labels[sim])
            boxes[sim, :7] = bottom.astype(np.float32)
            labels[sim] = lab0
            scores[sim] = 1.0
            edits[sid] = res.store[sid]
        else:
            edits[sid] = empty_edit(n_cols)
        out[sid] = PseudoLabels(boxes, labels.astype(np.int64), scores, sim)
    meta = dict(res.store.meta)
    meta.update({"adapter": "mmdet3d", "epoch": epoch, "samples": len(keys),
                 "boxes_kept": int(sum(v[1].shape[0] for v in kept.values()))})
    store = EditStore(edits, refresh_id=f"e{epoch}", memory_id=res.store.memory_id, n_columns=n_cols, meta=meta)
    if out_dir is not None:
        def save() -> None:
            save_pseudo_labels(labels_path(out_dir, epoch), out, refresh_id=store.refresh_id, memory_id=store.memory_id)
            store.save(store_path(out_dir, epoch))
            publish_refresh(out_dir, epoch, refresh_id=store.refresh_id, memory_id=store.memory_id)

        # rank 0 writes; a failure there raises on every rank instead of leaving them at a barrier
        collective_call(save, ranks=0, group=group, what="repair_predictions: saving the refresh")
    return Mmdet3dRefresh(store, out)
