"""The MMDetection3D pipeline transform that applies a refresh (integration notes §4).

Part of :mod:`simfuse.integrations.mmdet3d` (import from there). Imports neither mmcv nor
mmdet3d: it is a plain class with mmcv's ``BaseTransform`` calling convention
(``__call__(results) -> results``, the work in ``transform``) and is registered in mmengine's
``TRANSFORMS`` registry (the parent of mmdet3d's) when :mod:`simfuse.integrations.mmdet3d` is
imported, so a config names it ``dict(type='ApplySimFuseEdits', refresh_dir=...)``.
"""

from __future__ import annotations

import os
import warnings
from typing import Any, Optional, Tuple

import numpy as np

from .._validation import check_points
from ..cmlr import CMLRConfig
from ..repair.edit_store import EditStoreError
from ..repair import apply_edit
from ..repair._scan import with_scan
from .mmdet3d_checks import AUGMENTATION_KEYS
from .mmdet3d_labels import POINTER_NAME, RefreshState, as_array, load_refresh

__all__ = ["ApplySimFuseEdits", "GT_WEIGHTS_KEY", "REFRESH_ID_KEY"]

GT_WEIGHTS_KEY = "gt_weights_3d"
"""(M,) float32 CMLR weights aligned with ``gt_bboxes_3d`` (packed as ``gt_instances_3d.weights_3d``
by a ``Pack3DDetInputs`` whose ``INSTANCEDATA_3D_KEYS`` include it; examples/mmdet3d/README.md)."""
REFRESH_ID_KEY = "simfuse_refresh_id"
"""The refresh id applied to a sample (``None`` before the first refresh); informational."""


_POLICIES = ("raise", "empty", "keep_gt")


def _check_policy(value: Any, name: str) -> str:
    if value == "keep":
        raise ValueError(f"{name}: 'keep' is now 'keep_gt' (it trains on the sample's own target annotations at "
                         f"weight 1); 'empty' trains on no target boxes instead")
    if value not in _POLICIES:
        raise ValueError(f"{name}: expected one of {list(_POLICIES)}, got {value!r}")
    return value


def _check_position(results: dict) -> None:
    # the refresh's boxes and edits are in the frame of the loaded scan: after an augmentation they
    # would land on moved points (D-23.20); camera / depth boxes have other axes than the refresh's
    moved = [k for k in AUGMENTATION_KEYS if k in results]
    if moved:
        raise ValueError(f"ApplySimFuseEdits: sample {results.get('sample_idx')!r} was already augmented ({moved} set "
                         f"by an earlier transform): put ApplySimFuseEdits right after LoadAnnotations3D, before any "
                         f"augmentation")
    kind = type(results.get("gt_bboxes_3d")).__name__
    if kind in ("CameraInstance3DBoxes", "DepthInstance3DBoxes"):
        raise ValueError(f"ApplySimFuseEdits: results['gt_bboxes_3d'] are {kind}; the refreshes are LiDAR boxes "
                         f"(bottom centre): set the dataset's box_type_3d='LiDAR'")


class ApplySimFuseEdits:
    """Replace a sample's annotations by the current refresh's repaired pseudo labels and its
    points by the repaired scan (docs/method.md §3 Eq. 6), and add CMLR weights (docs/method.md §4).

    Insert right after ``LoadAnnotations3D`` (before any filter or augmentation), in the *target*
    training pipeline.

    refresh_dir: the :class:`SimFuseRefreshHook`'s ``out_dir``. The transform follows its
        ``simfuse_latest.json`` pointer: every call ``stat``\\ s it and reloads the store and
        labels when it changed (so persistent workers, spawned workers and resumed runs all
        apply the newest published refresh).
    gamma, omega_min, beta: CMLR parameters (:class:`~simfuse.cmlr.CMLRConfig`; defaults there)
    before_refresh: a sample loaded while no refresh is published (no pointer):
        ``"raise"`` (default, ``RuntimeError``: the hook is missing, or its ``refresh_epochs`` do
        not cover the start epoch), ``"empty"`` (train on no target boxes: every anchor is
        background, pasted source objects still count) or ``"keep_gt"`` (train on the sample's
        own target annotations at weight 1 — only when that is meant, e.g. an oracle run)
    on_missing: a sample the published refresh did not predict: ``"raise"`` (default,
        ``KeyError`` naming it — the hook's target loader is not the training dataset),
        ``"empty"`` or ``"keep_gt"`` (as above)

    Target ground truth therefore never reaches training unless a ``"keep_gt"`` says so
    (docs/decisions.md D-12.3).

    On ``results`` (mmcv style: the dict is updated in place and returned; arrays the caller
    passed in are never modified):

    - ``points``: the repaired scan. A numpy ``(N, 3+C)`` array stays a numpy array; an object
      with ``.tensor`` (``LiDARPoints``) is rebuilt with its own ``new_point(array)`` (same class,
      ``points_dim`` and ``attribute_dims``; the inserted points carry the scan's columns).
    - ``gt_bboxes_3d``: the refresh's boxes (bottom centre), same kind as before — ``new_box`` of
      the existing ``LiDARInstance3DBoxes`` (its box_dim: velocity columns are zero-padded or
      dropped to match), else ``results['box_type_3d'](array, box_dim=D)`` when the dataset put
      the box class there, else a float32 numpy ``(M, D)``.
    - ``gt_labels_3d``: (M,) int64, 0-based; ``gt_weights_3d``: (M,) float32 (1 for simulated
      rows); ``simfuse_refresh_id``: the refresh id.

    Example (a refresh written by hand: sample 7's box 0 is replaced by one inserted point):

    >>> import tempfile
    >>> import numpy as np
    >>> from simfuse.repair.edit_store import EditStore
    >>> from simfuse.integrations.mmdet3d_labels import (PseudoLabels, labels_path, publish_refresh,
    ...                                                  save_pseudo_labels, store_path)
    >>> from simfuse.repair import ScanEdit, scan_stamp
    >>> box = np.array([[10.0, 0, 0, 4, 2, 1.5, 0]])
    >>> scan = np.float32([[10, 0, 0, 0.25], [0, 10, 0, 0.5]])
    >>> edit = ScanEdit(np.array([0]), box, box, np.array([1]), np.array([0]), np.float32([[11, 0, 0, 0.5]]),
    ...                 np.array([0, 1]), scan=scan_stamp(scan, (0, 0, 0)))  # made on this scan (D-23.1)
    >>> labels = {"7": PseudoLabels(np.float32([[10, 0, -0.75, 4, 2, 1.5, 0], [30, 0, -0.75, 4, 2, 1.5, 0]]),
    ...                             np.array([0, 0]), np.float32([1.0, 0.6]), np.array([True, False]))}
    >>> with tempfile.TemporaryDirectory() as d:
    ...     mid = "0123456789abcdef"
    ...     _ = EditStore({"7": edit}, refresh_id="e0", memory_id=mid).save(store_path(d, 0))
    ...     _ = save_pseudo_labels(labels_path(d, 0), labels, refresh_id="e0", memory_id=mid)
    ...     _ = publish_refresh(d, 0, refresh_id="e0", memory_id=mid)
    ...     out = ApplySimFuseEdits(d)({"sample_idx": 7, "points": scan})
    >>> out["points"].tolist(), out["simfuse_refresh_id"]
    ([[0.0, 10.0, 0.0, 0.5], [11.0, 0.0, 0.0, 0.5]], 'e0')
    >>> out["gt_bboxes_3d"].shape, out["gt_labels_3d"].tolist()
    ((2, 7), [0, 0])
    >>> [round(w, 4) for w in out["gt_weights_3d"].tolist()]  # 1 where simulated, CMLR of the score elsewhere
    [1.0, 0.8]
    """

    def __init__(self, refresh_dir: Any, *, gamma: Optional[float] = None, omega_min: Optional[float] = None,
                 beta: Optional[float] = None, before_refresh: str = "raise", on_missing: str = "raise") -> None:
        if not isinstance(refresh_dir, (str, os.PathLike)) or isinstance(refresh_dir, bytes) or str(refresh_dir) == "":
            raise TypeError(f"refresh_dir: expected a non-empty str or os.PathLike, got {refresh_dir!r}")
        self.before_refresh = _check_policy(before_refresh, "before_refresh")
        self._no_refresh_warned = False
        _check_policy(on_missing, "on_missing")
        given = {k: v for k, v in (("gamma", gamma), ("omega_min", omega_min), ("beta", beta)) if v is not None}
        self.refresh_dir = os.fspath(refresh_dir)
        self.weights_config = CMLRConfig(**given)
        self.on_missing = on_missing
        self._key: Optional[Tuple[int, int, int]] = None
        self._state: Optional[RefreshState] = None

    def __repr__(self) -> str:
        c = self.weights_config
        return (f"ApplySimFuseEdits(refresh_dir={self.refresh_dir!r}, gamma={c.gamma}, omega_min={c.omega_min}, "
                f"beta={c.beta}, before_refresh={self.before_refresh!r}, on_missing={self.on_missing!r})")

    def __getstate__(self) -> dict:  # workers reload the refresh themselves
        d = dict(self.__dict__)
        d["_key"], d["_state"] = None, None
        return d

    # ------------------------------------------------------------------------------ state
    def current(self) -> Optional[RefreshState]:
        """The refresh applied now (reloaded when the pointer file changed), or ``None``."""
        ptr = os.path.join(self.refresh_dir, POINTER_NAME)
        try:
            st = os.stat(ptr)
        except FileNotFoundError:
            self._key, self._state = None, None
            return None
        key = (st.st_mtime_ns, st.st_size, st.st_ino)
        if key != self._key:
            state = load_refresh(self.refresh_dir)
            self._key, self._state = key, state
        return self._state

    # ------------------------------------------------------------------------------ transform
    def __call__(self, results: dict) -> dict:
        return self.transform(results)

    def transform(self, results: dict) -> dict:
        """Apply the current refresh to one sample (class docstring)."""
        if not isinstance(results, dict):
            raise TypeError(f"results: expected the pipeline's dict, got {type(results).__name__}")
        if "sample_idx" not in results or "points" not in results:
            lacks = [k for k in ("sample_idx", "points") if k not in results]
            raise KeyError(f"ApplySimFuseEdits: results lacks {lacks} (insert it after LoadPointsFromFile and "
                           f"LoadAnnotations3D)")
        _check_position(results)
        state = self.current()
        sid = str(results["sample_idx"])
        if state is None:
            if self.before_refresh != "raise" and not self._no_refresh_warned:
                # without a SimFuseRefreshHook writing here no refresh ever comes, and the asked-for
                # policy would train every epoch this way with no word (D-23.20)
                self._no_refresh_warned = True
                warnings.warn(f"ApplySimFuseEdits: no refresh published in {self.refresh_dir} yet (sample {sid!r}): "
                              f"before_refresh={self.before_refresh!r} trains target samples "
                              f"{'with no boxes' if self.before_refresh == 'empty' else 'on their own annotations'} "
                              f"until SimFuseRefreshHook(out_dir={self.refresh_dir!r}) publishes one; without that "
                              f"hook none ever will", RuntimeWarning, stacklevel=2)
            return self._without_refresh(results, self.before_refresh, None, RuntimeError(
                f"ApplySimFuseEdits: no refresh published in {self.refresh_dir} (no {POINTER_NAME}) when sample "
                f"{sid!r} was loaded: add SimFuseRefreshHook with out_dir={self.refresh_dir!r} and a refresh at the "
                f"start epoch (refresh_epochs=[0]); before_refresh='empty' trains on no target boxes, "
                f"'keep_gt' on the target's own annotations"))
        if sid not in state.labels:
            return self._without_refresh(results, self.on_missing, state.refresh_id, KeyError(
                f"ApplySimFuseEdits: sample {sid!r} has no pseudo labels in refresh {state.refresh_id!r} "
                f"({self.refresh_dir}); is the hook's target loader the training dataset? "
                f"(on_missing='empty' trains on no target boxes for such samples, 'keep_gt' on their annotations)"))
        lab = state.labels[sid]
        edit = state.store.get(sid)
        if edit is not None and edit.n_objects:
            if edit.rows.size and int(edit.rows.max()) >= lab.boxes_3d.shape[0]:
                raise EditStoreError(f"ApplySimFuseEdits: refresh {state.refresh_id!r}: edit rows of sample {sid!r} "
                                     f"exceed its {lab.boxes_3d.shape[0]} pseudo labels (files out of step)")
            raw = results["points"]
            pts = check_points(as_array(raw, "results['points']"), "results['points']")
            if pts.shape[1] != state.store.n_columns:
                raise ValueError(f"results['points']: {pts.shape[1]} columns, the refresh {state.refresh_id!r} was "
                                 f"made on scans with {state.store.n_columns} (the hook's load_points must return "
                                 f"the columns this pipeline loads)")
            # the scan must be the one the hook repaired (D-23.1): another frame or crop raises here
            state.store.check_scan(sid, pts, where=f"ApplySimFuseEdits (refresh {state.refresh_id!r})")
            new = apply_edit(pts, with_scan(edit, None))  # checked just above, under this sample's name
            results["points"] = raw.new_point(new) if hasattr(raw, "new_point") else new
        results["gt_bboxes_3d"] = self._boxes(results, np.array(lab.boxes_3d, np.float32))
        results["gt_labels_3d"] = np.array(lab.labels_3d, np.int64)
        results[GT_WEIGHTS_KEY] = self.weights_config.weights(lab.scores_3d.astype(np.float64),
                                                              simulated=lab.simulated).astype(np.float32)
        results[REFRESH_ID_KEY] = state.refresh_id
        return results

    def _without_refresh(self, results: dict, policy: str, refresh_id: Optional[str], error: Exception) -> dict:
        if policy == "raise":
            raise error
        if policy == "empty":
            old = results.get("gt_bboxes_3d")
            d = int(as_array(old, "results['gt_bboxes_3d']").shape[-1]) if old is not None else 7
            results["gt_bboxes_3d"] = self._boxes(results, np.zeros((0, d), np.float32))
            results["gt_labels_3d"] = np.zeros(0, np.int64)
            results[GT_WEIGHTS_KEY] = np.zeros(0, np.float32)
        elif "gt_bboxes_3d" in results:  # keep_gt: asked for explicitly
            n = as_array(results["gt_bboxes_3d"], "results['gt_bboxes_3d']").shape[0]
            results[GT_WEIGHTS_KEY] = np.ones(n, np.float32)
        results[REFRESH_ID_KEY] = refresh_id
        return results

    @staticmethod
    def _boxes(results: dict, boxes: np.ndarray) -> Any:
        old = results.get("gt_bboxes_3d")
        if old is not None and hasattr(old, "new_box") and hasattr(old, "tensor"):
            d = int(old.tensor.shape[-1])
            if boxes.shape[1] != d:
                fixed = np.zeros((boxes.shape[0], d), np.float32)
                c = min(d, boxes.shape[1])
                fixed[:, :c] = boxes[:, :c]
                boxes = fixed
            return old.new_box(boxes)
        box_type = results.get("box_type_3d")
        if callable(box_type):
            return box_type(boxes, box_dim=boxes.shape[1])
        return boxes
