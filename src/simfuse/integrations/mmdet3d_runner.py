"""What the mmengine refresh hook reads from a run (integration notes §4): the target scans
(:class:`LidarFileLoader`, :func:`dataset_lidar_path`), the teacher's predictions
(:func:`predict_with_model`, gathered over ranks) and the helpers around them
(:func:`resolve_callable`, :func:`reset_dataloader_workers`).

Part of :mod:`simfuse.integrations.mmdet3d` (import from there); used by
:class:`~simfuse.integrations.mmdet3d_hook.SimFuseRefreshHook`. Imports neither mmengine nor
mmdet3d at module level.
"""

from __future__ import annotations

import importlib
import os
from typing import Any, Callable, Dict, List, Mapping, Tuple

import numpy as np

from .._validation import check_int
from .mmdet3d_labels import as_array

__all__ = ["LidarFileLoader", "dataset_lidar_path", "resolve_callable", "reset_dataloader_workers",
           "predict_with_model"]


class LidarFileLoader:
    """``sample_idx -> (N, use_dim) float32``: a sample's scan file read as mmdet3d's
    ``LoadPointsFromFile`` reads it (``np.fromfile`` float32, reshaped to ``load_dim`` columns,
    the first ``use_dim`` kept when it is an int, those columns when it is a list).

    lidar_path: ``sample_idx -> path`` — for an mmdet3d dataset :func:`dataset_lidar_path`.
        ``sample_idx`` is what the pipeline sees in ``results['sample_idx']``: mmengine's
        ``BaseDataset.get_data_info`` sets it to the sample's *position in the dataset*, not
        the KITTI frame id, so the file comes from the dataset's own info.
    A config gives :class:`SimFuseRefreshHook` ``load_points=dict(load_dim=4, use_dim=4)``: the
    hook binds it to its target dataset (the training dataset, same ann_file and order).

    >>> import os, tempfile
    >>> import numpy as np
    >>> with tempfile.TemporaryDirectory() as d:
    ...     np.arange(8, dtype=np.float32).tofile(os.path.join(d, "000007.bin"))
    ...     pts = LidarFileLoader(lambda i: os.path.join(d, "000007.bin"), load_dim=4, use_dim=3)(0)
    >>> pts.tolist()
    [[0.0, 1.0, 2.0], [4.0, 5.0, 6.0]]
    """

    def __init__(self, lidar_path: Callable[[Any], Any], *, load_dim: int = 4, use_dim: Any = 4) -> None:
        if not callable(lidar_path):
            raise TypeError(f"lidar_path: expected a callable sample_idx -> path, got {type(lidar_path).__name__}")
        self.lidar_path = lidar_path
        self.load_dim = check_int(load_dim, "load_dim", minimum=3)
        cols = list(range(check_int(use_dim, "use_dim", minimum=3))) if isinstance(use_dim, (int, np.integer)) \
            else [check_int(c, "use_dim[]", minimum=0) for c in use_dim]
        if not cols or max(cols) >= self.load_dim:
            raise ValueError(f"use_dim: expected columns below load_dim={self.load_dim}, got {use_dim!r}")
        self.use_dim = cols

    def __call__(self, sample_idx: Any) -> np.ndarray:
        path = os.fspath(self.lidar_path(sample_idx))
        raw = np.fromfile(path, dtype=np.float32)
        if raw.size % self.load_dim:
            raise ValueError(f"{path}: {raw.size} floats is not a multiple of load_dim={self.load_dim}")
        return np.ascontiguousarray(raw.reshape(-1, self.load_dim)[:, self.use_dim])


def dataset_lidar_path(dataset: Any) -> Callable[[Any], str]:
    """``sample_idx -> info['lidar_points']['lidar_path']`` of an mmdet3d dataset (the path
    with ``data_prefix['pts']`` already joined, as ``LoadPointsFromFile`` opens it).

    >>> from types import SimpleNamespace as NS
    >>> ds = NS(get_data_info=lambda i: {"lidar_points": {"lidar_path": f"v/{i:06d}.bin"}})
    >>> dataset_lidar_path(ds)(3)
    'v/000003.bin'
    """
    def lidar_path(sample_idx: Any) -> str:
        return dataset.get_data_info(int(sample_idx))["lidar_points"]["lidar_path"]

    return lidar_path


def resolve_callable(obj: Any, name: str) -> Callable:
    """``obj`` if callable, else import ``"package.module:function"`` (or ``"package.module.function"``)
    — config files name functions by import path.

    >>> resolve_callable("math:sqrt", "fn")(9.0), resolve_callable("os.path.basename", "fn")("a/b.bin")
    (3.0, 'b.bin')
    """
    if callable(obj):
        return obj
    if not isinstance(obj, str) or not obj:
        raise TypeError(f"{name}: expected a callable or an import path 'module:function', got {type(obj).__name__}")
    mod, sep, attr = obj.partition(":")
    if not sep:
        mod, _, attr = obj.rpartition(".")
    try:
        fn = getattr(importlib.import_module(mod), attr)
    except (ImportError, AttributeError, ValueError) as exc:
        raise ValueError(f"{name}: cannot import {obj!r} ({type(exc).__name__}: {exc})") from None
    if not callable(fn):
        raise TypeError(f"{name}: {obj!r} is not callable")
    return fn


def reset_dataloader_workers(loader: Any) -> bool:
    """Drop a DataLoader's cached iterator so that its next epoch starts fresh workers.

    With ``persistent_workers=True`` the workers (and their copy of the dataset and pipeline) live
    across epochs. This is the trick of mmdet3d's ``DisableObjectSampleHook``: clear the private
    ``__initialized`` flag, drop ``_iterator`` (its ``__del__`` shuts the old workers down), set
    the flag back. Returns True when an iterator was dropped.

    >>> from types import SimpleNamespace
    >>> loader = SimpleNamespace(_iterator=object())  # stands in for a DataLoader with live workers
    >>> reset_dataloader_workers(loader), loader._iterator, reset_dataloader_workers(loader)
    (True, None, False)
    """
    if getattr(loader, "_iterator", None) is None:
        return False
    loader._DataLoader__initialized = False
    loader._iterator = None
    loader._DataLoader__initialized = True
    return True


def predict_with_model(model: Any, loader: Any) -> Dict[Any, Tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Run ``model.test_step`` (eval mode, no grad) over ``loader``; returns ``sample_idx ->
    (bboxes_3d (M, 7|9), scores_3d (M,), labels_3d (M,))`` numpy, from each output's
    ``metainfo['sample_idx']`` and ``pred_instances_3d.{bboxes_3d, scores_3d, labels_3d}``
    (``Det3DDataSample``; ``bboxes_3d`` may be ``LiDARInstance3DBoxes`` or a tensor). The model's
    training mode is restored.

    >>> import torch
    >>> from types import SimpleNamespace as NS
    >>> class Model(torch.nn.Module):  # stands in for a detector; test_step returns Det3DDataSample-likes
    ...     def test_step(self, batch):
    ...         pred = NS(bboxes_3d=torch.ones(1, 7), scores_3d=torch.tensor([0.5]),
    ...                   labels_3d=torch.tensor([0]))
    ...         return [NS(metainfo={"sample_idx": i}, pred_instances_3d=pred) for i in batch]
    >>> model = Model().train()
    >>> preds = predict_with_model(model, [[0, 1], [2]])
    >>> sorted(preds), preds[2][0].shape, preds[2][1].tolist(), model.training
    ([0, 1, 2], (1, 7), [0.5], True)
    """
    import torch

    was_training = model.training
    model.eval()
    out: Dict[Any, Tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
    try:
        with torch.no_grad():
            for batch in loader:
                for k, sample in enumerate(model.test_step(batch)):
                    meta = getattr(sample, "metainfo", None)
                    if meta is None or "sample_idx" not in meta:
                        raise ValueError(f"model.test_step: output {k} has no metainfo['sample_idx'] (keep 'sample_idx' "
                                         f"in Pack3DDetInputs.meta_keys of the target loader)")
                    pred = getattr(sample, "pred_instances_3d", None)
                    if pred is None:
                        raise ValueError(f"model.test_step: output for sample {meta['sample_idx']!r} has no "
                                         f"pred_instances_3d")
                    kind = type(pred.bboxes_3d).__name__
                    if kind in ("CameraInstance3DBoxes", "DepthInstance3DBoxes"):
                        raise ValueError(f"model.test_step: bboxes_3d of sample {meta['sample_idx']!r} are {kind}; "
                                         f"simfuse repairs LiDAR boxes (LiDARInstance3DBoxes, box_type_3d='LiDAR')")
                    out[meta["sample_idx"]] = (as_array(pred.bboxes_3d, "bboxes_3d").astype(np.float32),
                                               as_array(pred.scores_3d, "scores_3d").astype(np.float32),
                                               as_array(pred.labels_3d, "labels_3d").astype(np.int64))
    finally:
        model.train(was_training)
    return out


def _gather_predictions(preds: Mapping[Any, Any]) -> Dict[Any, Any]:
    from ..repair.distributed import dist_info

    _, world = dist_info()
    if world == 1:
        return dict(preds)
    import torch.distributed as dist

    parts: List[Any] = [None] * world
    dist.all_gather_object(parts, dict(preds))
    merged: Dict[Any, Any] = {}
    for p in parts:  # samples duplicated by a padding sampler carry the same prediction
        merged.update(p)
    return merged
