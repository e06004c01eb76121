"""ST3D / OpenPCDet at load time: :func:`apply_edits` applies a refresh's edits to one frame's
record and points in ``DatasetTemplate.fill_pseudo_labels`` and adds the CMLR ``gt_weights``
(docs/method.md §4); an edit whose original box is gone from the record is stale
(:class:`StaleEditWarning` / :class:`StaleEditError`). The workflow and the matching rule:
:mod:`simfuse.integrations.openpcdet_labels` (which re-exports these names).
"""

from __future__ import annotations

import warnings
from typing import Any, Dict, Mapping, Optional, Sequence

import numpy as np

from .._validation import check_array, check_points
from ..cmlr import CMLRConfig
from .openpcdet_records import GT_WEIGHTS_KEY
from ..repair import ScanEdit, apply_edit
from ..repair.edit_store import EditStore

__all__ = ["StaleEditWarning", "StaleEditError", "apply_edits"]


class StaleEditWarning(UserWarning):
    """An edited object's original box is no longer in the record it is applied to (skipped).

    >>> import warnings
    >>> with warnings.catch_warnings(record=True) as caught:
    ...     warnings.simplefilter("always")
    ...     warnings.warn("frame '000001': 1 of 1 edited objects are stale", StaleEditWarning)
    >>> caught[0].category.__name__, issubclass(StaleEditWarning, UserWarning)
    ('StaleEditWarning', True)
    """


class StaleEditError(ValueError):
    """Raised instead of :class:`StaleEditWarning` with ``on_mismatch="raise"``.

    >>> raise StaleEditError("apply_edits: frame '000001': 1 of 1 edited objects ... refusing")
    Traceback (most recent call last):
        ...
    simfuse.integrations.openpcdet_apply.StaleEditError: apply_edits: frame '000001':
    1 of 1 edited objects ... refusing
    """


# ------------------------------------------------------------------------------------ refresh


def _match_objects(edit: ScanEdit, boxes: np.ndarray, classes: np.ndarray, atol: float):
    """For each edited object: the row holding its original box now (or -1 when gone)."""
    n = boxes.shape[0]
    pos = classes > 0
    used = np.zeros(n, bool)
    target = np.full(edit.n_objects, -1, np.int64)
    same = lambda r, e: bool(np.all(np.abs(boxes[r, :7] - edit.clear_boxes[e]) <= atol))  # noqa: E731
    for e, r in enumerate(edit.rows):  # rows still in place first
        if 0 <= r < n and pos[r] and not used[r] and same(r, e):
            target[e] = r
            used[r] = True
    for e in np.nonzero(target < 0)[0]:  # then follow boxes that moved
        cand = [r for r in np.nonzero(pos & ~used)[0] if same(r, e)]
        if len(cand) == 1:
            target[e] = cand[0]
            used[cand[0]] = True
    return target


def _sub_edit(edit: ScanEdit, keep: np.ndarray, rows: np.ndarray) -> ScanEdit:
    off = edit.offsets
    segs = [edit.points[off[e]:off[e + 1]] for e in keep]
    counts = np.array([s.shape[0] for s in segs], np.int64)
    pts = np.concatenate(segs, axis=0) if segs else edit.points[:0]
    return ScanEdit(rows.astype(np.int64), edit.clear_boxes[keep], edit.boxes[keep], edit.labels[keep],
                    edit.memory_index[keep], pts, np.r_[0, np.cumsum(counts)].astype(np.int64),
                    None if edit.clear_regions is None else edit.clear_regions[keep])


def apply_edits(
    data_dict: Mapping[str, Any],
    store: Optional[EditStore],
    *,
    weights_config: CMLRConfig = CMLRConfig(),
    class_names: Optional[Sequence[str]] = None,
    on_mismatch: str = "warn",
    atol: float = 1e-4,
) -> Dict[str, Any]:
    """Apply a frame's edits and CMLR weights in ``DatasetTemplate.fill_pseudo_labels``.

    data_dict: OpenPCDet's ``input_dict`` right after ST3D's ``fill_pseudo_labels`` body —
        ``frame_id`` str; ``points`` (N, 3+C) float32 in the frame the boxes were predicted in;
        ``gt_boxes`` (M, 7) float (rows = the record's rows); ``gt_classes`` (M,) signed labels;
        ``gt_scores`` (M,) in [0, 1]; optional ``gt_names`` (M,) str
    store: the refresh's :class:`~simfuse.repair.edit_store.EditStore`, or ``None`` (weights only); a
        frame the store does not hold gets no edit
    weights_config: CMLR parameters (docs/method.md §4)
    class_names: the dataset's class names; needed only when a voted class changes an edited
        row's class (then ``gt_names`` of that row is rewritten)
    on_mismatch: ``"warn"`` (skip stale objects, :class:`StaleEditWarning`), ``"raise"``
        (:class:`StaleEditError`) or ``"ignore"`` (skip silently) — see the module docstring; also
        what a scan with the recorded first rows but another point count gets
        (:func:`~simfuse.repair.check_scan` ``count``)

    The scan is checked first against what the store recorded for this frame
    (:meth:`EditStore.check_scan`, docs/decisions.md D-23.1): points in another frame (e.g. raw
    velodyne for a store made on ST3D's shifted points), another crop or another scan raise
    :class:`~simfuse.repair.ScanMismatchError` naming the frame; a store without provenance
    (format < 3) warns once.
    atol: box tolerance (metres / radians) of the original-box check

    returns a *new* dict (the caller's dict and arrays are untouched; ST3D code does
    ``input_dict.update(apply_edits(input_dict, store))``) with ``points``, ``gt_boxes``,
    ``gt_classes``, ``gt_scores``, ``gt_names`` (when given) replaced and ``gt_weights`` (M,)
    float32 added: 1 for simulated rows, CMLR of the score elsewhere (ignored rows included;
    they are never regressed). Simulated rows get the repaired box, the voted label and score 1.0.

    >>> import numpy as np
    >>> box = np.array([[10.0, 0, 0, 4, 2, 1.5, 0]])
    >>> from simfuse.repair import scan_stamp
    >>> d = {"frame_id": "000001", "points": np.float32([[10, 0, 0, 0.25], [0, 10, 0, 0.5]]),
    ...      "gt_boxes": np.vstack([box, [[30, 0, 0, 4, 2, 1.5, 0]]]), "gt_classes": np.array([1, 1]),
    ...      "gt_scores": np.array([0.4, 0.6])}
    >>> edit = ScanEdit(np.array([0]), box, box + [0, 0, 0.1, 0, 0, 0, 0], np.array([1]), np.array([0]),
    ...                 np.float32([[11, 0, 0, 0.5]]), np.array([0, 1]), scan=scan_stamp(d["points"], (0, 0, 0)))
    >>> store = EditStore({"000001": edit}, refresh_id="e4", memory_id="0123456789abcdef")
    >>> out = apply_edits(d, store)
    >>> out["points"].tolist(), out["gt_boxes"][:, 2].tolist(), out["gt_scores"].tolist()
    ([[0.0, 10.0, 0.0, 0.5], [11.0, 0.0, 0.0, 0.5]], [0.1, 0.0], [1.0, 0.6])
    >>> [round(w, 4) for w in out["gt_weights"].tolist()]  # 1 where simulated, CMLR of the score elsewhere
    [1.0, 0.8]
    """
    if not isinstance(data_dict, Mapping):
        raise TypeError(f"data_dict: expected a dict, got {type(data_dict).__name__}")
    missing = [k for k in ("frame_id", "points", "gt_boxes", "gt_classes", "gt_scores") if k not in data_dict]
    if missing:
        raise ValueError(f"data_dict: missing keys {missing} (call apply_edits after ST3D's fill_pseudo_labels body)")
    if on_mismatch not in ("warn", "raise", "ignore"):
        raise ValueError(f"on_mismatch: expected 'warn', 'raise' or 'ignore', got {on_mismatch!r}")
    if not isinstance(weights_config, CMLRConfig):
        raise TypeError(f"weights_config: expected a CMLRConfig, got {type(weights_config).__name__}")
    if store is not None and not isinstance(store, EditStore):
        raise TypeError(f"store: expected an EditStore or None, got {type(store).__name__}")
    fid = str(data_dict["frame_id"])
    gb_in = np.asarray(data_dict["gt_boxes"])
    boxes = check_array(gb_in, "data_dict['gt_boxes']", shape=(None, None), min_last=7)
    m = boxes.shape[0]
    classes_in = np.asarray(data_dict["gt_classes"])
    classes = check_array(classes_in, "data_dict['gt_classes']", shape=(m,))
    scores_in = np.asarray(data_dict["gt_scores"])
    scores = check_array(scores_in, "data_dict['gt_scores']", shape=(m,))
    simulated = np.zeros(m, bool)
    out: Dict[str, Any] = dict(data_dict)
    new_boxes = np.array(gb_in, dtype=gb_in.dtype if np.issubdtype(gb_in.dtype, np.floating) else np.float32)
    new_classes = np.array(classes_in, copy=True)
    new_scores = np.array(scores_in, copy=True)
    new_names = np.array(data_dict["gt_names"], copy=True) if "gt_names" in data_dict else None

    edit = store.get(fid) if store is not None else None
    if store is not None:  # the scan must be the one the edits were made on (D-23.1); reads 64 rows
        pts_in = np.asarray(data_dict["points"])
        if pts_in.ndim != 2:
            raise ValueError(f"data_dict['points']: expected (N, 3+C), got shape {pts_in.shape}")
        if store.has_provenance and fid in store and pts_in.shape[1] != store.n_columns:
            raise ValueError(f"data_dict['points']: {pts_in.shape[1]} columns, the edit store was made on scans with "
                             f"{store.n_columns} (load_points must return the columns fill_pseudo_labels sees)")
        store.check_scan(fid, pts_in, where="apply_edits (ST3D fill_pseudo_labels)", count=on_mismatch)
    if edit is not None and edit.n_objects:
        target = _match_objects(edit, boxes, classes, float(atol))
        stale = np.nonzero(target < 0)[0]
        if stale.size:
            msg = (f"apply_edits: frame {fid!r}: {stale.size} of {edit.n_objects} edited objects (stored rows "
                   f"{edit.rows[stale][:5].tolist()}) are no longer in its pseudo-label record (store "
                   f"{store.refresh_id!r}); {'refusing' if on_mismatch == 'raise' else 'skipping them'}. The store "
                   f"must be re-derived after every refresh (repair_pseudo_labels).")
            if on_mismatch == "raise":
                raise StaleEditError(msg)
            if on_mismatch == "warn":
                warnings.warn(msg, StaleEditWarning, stacklevel=2)
        keep = np.nonzero(target >= 0)[0]
        if keep.size:
            rows = target[keep]
            sub = _sub_edit(edit, keep, rows)
            pts = check_points(data_dict["points"], "data_dict['points']")
            if pts.shape[1] != store.n_columns:
                raise ValueError(f"data_dict['points']: {pts.shape[1]} columns, the edit store was made on scans with "
                                 f"{store.n_columns} (load_points must return the columns fill_pseudo_labels sees)")
            out["points"] = apply_edit(pts, sub)
            new_boxes[rows, :7] = sub.boxes
            changed = sub.labels != np.abs(np.round(classes[rows])).astype(np.int64)
            if new_names is not None and changed.any():
                if class_names is None:
                    raise ValueError(f"class_names: needed to rename rows {rows[changed][:5].tolist()} of frame {fid!r} "
                                     f"whose voted class differs from the pseudo label")
                names = np.asarray(list(class_names))
                if sub.labels.max() > names.size:
                    raise ValueError(f"class_names: {names.size} names, voted class {int(sub.labels.max())}")
                new_names[rows] = names[sub.labels - 1]
            new_classes[rows] = sub.labels.astype(new_classes.dtype)
            new_scores[rows] = 1.0
            simulated[rows] = True
    out["gt_boxes"] = new_boxes
    out["gt_classes"] = new_classes
    out["gt_scores"] = new_scores
    if new_names is not None:
        out["gt_names"] = new_names
    out[GT_WEIGHTS_KEY] = weights_config.weights(scores, simulated=simulated).astype(np.float32)
    return out
