"""MMDetection3D (v1.x, mmengine) adapter (integration notes §3.2, §4): one import for the whole
integration.

``import simfuse.integrations.mmdet3d as sf_mm3d`` — needs ``mmengine`` (for the hook), never
imports mmdet3d or mmcv; torch is imported by the loss helpers when called. Importing it registers
:class:`SimFuseRefreshHook` in mmengine's ``HOOKS`` and :class:`ApplySimFuseEdits` in mmengine's
``TRANSFORMS`` — the parents of mmdet3d's registries, so a config reaches both by ``type`` name
after ``custom_imports = dict(imports=['simfuse.integrations.mmdet3d'])``. The config snippet and
the head patch are examples/mmdet3d/README.md.

Conventions translated at this edge: mmdet3d boxes are bottom-centre, labels 0-based; simfuse's
core sees centre boxes and labels >= 1 (:mod:`~simfuse.integrations.mmdet3d_labels`).

- source memory: :func:`iter_gt_database` (``{prefix}_dbinfos_train.pkl``);
- conversions: :func:`frame_from_predictions`, :func:`labels_to_mmdet3d`, :func:`as_array`;
- refresh (:mod:`~simfuse.integrations.mmdet3d_labels`, :mod:`~simfuse.integrations.mmdet3d_hook`):
  :class:`SimFuseRefreshHook` (``before_train_epoch`` on a schedule: predict, repair —
  sharded over ``torch.distributed`` ranks, :mod:`simfuse.repair.distributed` —, write
  ``simfuse_e{E}.npz`` + ``simfuse_e{E}_labels.npz``, publish ``simfuse_latest.json``, restart
  persistent train workers), :func:`repair_predictions`, :func:`load_refresh`,
  :func:`predict_with_model`, :func:`reset_dataloader_workers`, :class:`LidarFileLoader`
  (``load_points`` from scan files), :func:`check_keeps_empty_samples`;
- load time (:mod:`~simfuse.integrations.mmdet3d_transform`): :class:`ApplySimFuseEdits`
  (repaired points, pseudo boxes and ``gt_weights_3d``);
- with mmdet3d installed, two more imports register the weight-aware pipeline transforms
  (:mod:`~simfuse.integrations.mmdet3d_pipeline`) and heads (:mod:`~simfuse.integrations.mmdet3d_heads`);
- loss recipe (:mod:`~simfuse.integrations.mmdet3d_losses`): :func:`anchor_bbox_weights`,
  :func:`anchor_avg_factor`, :func:`rcnn_bbox_weights`, :func:`positive_gt_weights`.
"""

from mmengine.registry import HOOKS, TRANSFORMS

from .mmdet3d_hook import (LidarFileLoader, SimFuseRefreshHook, check_keeps_empty_samples, check_same_samples,
                           dataset_lidar_path, predict_with_model, reset_dataloader_workers, resolve_callable)
from .mmdet3d_labels import (POINTER_NAME, Mmdet3dRefresh, PseudoLabels, RefreshState, as_array, clear_refresh,
                             find_refreshes, frame_from_predictions, iter_gt_database, labels_path, labels_to_mmdet3d,
                             load_pseudo_labels, load_refresh, publish_refresh, repair_predictions,
                             save_pseudo_labels, store_path)
from .mmdet3d_losses import anchor_avg_factor, anchor_bbox_weights, positive_gt_weights, rcnn_bbox_weights
from .mmdet3d_transform import GT_WEIGHTS_KEY, REFRESH_ID_KEY, ApplySimFuseEdits

__all__ = ["iter_gt_database", "as_array", "frame_from_predictions", "labels_to_mmdet3d",
           "PseudoLabels", "Mmdet3dRefresh", "RefreshState", "repair_predictions", "store_path", "labels_path",
           "POINTER_NAME", "save_pseudo_labels", "load_pseudo_labels", "publish_refresh", "clear_refresh",
           "load_refresh", "find_refreshes",
           "SimFuseRefreshHook", "predict_with_model", "reset_dataloader_workers", "resolve_callable",
           "LidarFileLoader", "dataset_lidar_path", "check_same_samples", "check_keeps_empty_samples",
           "ApplySimFuseEdits", "GT_WEIGHTS_KEY", "REFRESH_ID_KEY",
           "positive_gt_weights", "anchor_bbox_weights", "anchor_avg_factor", "rcnn_bbox_weights"]

# force=True: a re-import (importlib.reload) re-registers the new class objects instead of failing
HOOKS.register_module(module=SimFuseRefreshHook, force=True)
TRANSFORMS.register_module(module=ApplySimFuseEdits, force=True)
