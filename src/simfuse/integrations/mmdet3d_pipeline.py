"""MMDetection3D pipeline transforms that keep ``gt_weights_3d`` aligned with ``gt_bboxes_3d``
(docs/method.md §4; integration notes §4).

Needs ``mmdet3d`` (1.x): importing this module registers, in mmdet3d's ``TRANSFORMS``,

- :class:`ObjectSampleWithWeights` — ``ObjectSample``: the pasted source objects weigh 1;
- :class:`ObjectRangeFilterWithWeights`, :class:`ObjectNameFilterWithWeights` — the same mask on
  the weights as on the boxes;
- :class:`Pack3DDetInputsWithWeights` — packs ``gt_weights_3d`` as a float32 tensor
  ``gt_instances_3d.weights_3d`` (added to ``keys`` when missing; ones when a sample has no
  weights), and ``simfuse_refresh_id`` in the metainfo; raises when the weights and boxes differ
  in length (a box-masking transform upstream of it does not know the weights).

examples/mmdet3d/pointpillars_simfuse_kitti-3d-car.py shows the pipeline. ``PointsRangeFilter``, ``RandomFlip3D``, ``GlobalRotScaleTrans``,
``ObjectNoise`` and ``PointShuffle`` keep the number and order of boxes, so they need no twin
(checked against mmdet3d 1.4.0 by ``tests_frameworks/test_mmdet3d_pipeline.py``).

Each twin runs the upstream transform unchanged (``super().transform``) and derives the weights
from what it did, so it follows upstream's behaviour rather than re-implementing it.
"""

from __future__ import annotations

import warnings
from typing import Any

import numpy as np

try:
    from mmdet3d.datasets.transforms import ObjectNameFilter, ObjectRangeFilter, ObjectSample, Pack3DDetInputs
    from mmdet3d.registry import TRANSFORMS
except ImportError as exc:  # pragma: no cover - exercised only without mmdet3d
    raise ImportError("simfuse.integrations.mmdet3d_pipeline needs mmdet3d (1.x); the rest of simfuse does not "
                      "(see examples/mmdet3d/README.md, `make test-frameworks`)") from exc

from .mmdet3d_transform import GT_WEIGHTS_KEY, REFRESH_ID_KEY

__all__ = ["ObjectSampleWithWeights", "ObjectRangeFilterWithWeights", "ObjectNameFilterWithWeights",
           "Pack3DDetInputsWithWeights", "box_count", "weights_of"]


def box_count(results: dict) -> int:
    """Number of rows of ``results['gt_bboxes_3d']`` (0 when absent).

    >>> import numpy as np
    >>> box_count({"gt_bboxes_3d": np.zeros((3, 7))}), box_count({})
    (3, 0)
    """
    boxes = results.get("gt_bboxes_3d")
    if boxes is None:
        return 0
    return int(boxes.tensor.shape[0]) if hasattr(boxes, "tensor") else int(len(boxes))


def weights_of(results: dict, where: str) -> Any:
    """``results['gt_weights_3d']`` as a float32 (M,) numpy array checked against the boxes, or
    ``None`` when the sample has no weights (a source sample: unweighted).

    >>> import numpy as np
    >>> weights_of({"gt_bboxes_3d": np.zeros((2, 7)), "gt_weights_3d": [1, 0.5]}, "here").tolist()
    [1.0, 0.5]
    >>> weights_of({"gt_bboxes_3d": np.zeros((2, 7)), "gt_weights_3d": [1.0]}, "here")
    Traceback (most recent call last):
    ...
    ValueError: here: gt_weights_3d has 1 rows, gt_bboxes_3d 2 (a transform before it masked or appended boxes without the weights: use the *WithWeights transforms, examples/mmdet3d/README.md)
    """
    w = results.get(GT_WEIGHTS_KEY)
    if w is None:
        return None
    if hasattr(w, "detach"):
        w = w.detach().cpu().numpy()
    w = np.asarray(w, dtype=np.float32).reshape(-1)
    n = box_count(results)
    if w.shape[0] != n:
        raise ValueError(f"{where}: {GT_WEIGHTS_KEY} has {w.shape[0]} rows, gt_bboxes_3d {n} (a transform before it "
                         f"masked or appended boxes without the weights: use the *WithWeights "
                         f"transforms, examples/mmdet3d/README.md)")
    return w


def _mask_numpy(mask: Any) -> np.ndarray:
    if hasattr(mask, "detach"):
        mask = mask.detach().cpu().numpy()
    return np.asarray(mask).astype(bool).reshape(-1)


class ObjectSampleWithWeights(ObjectSample):
    """``ObjectSample`` that keeps ``gt_weights_3d`` aligned: upstream keeps every existing box
    in order and appends the pasted database objects, which are source ground truth and weigh 1
    (docs/method.md §4).

    Also works around mmdet3d 1.4.0's ``DataBaseSampler.sample_all``, which builds the sampled
    labels with ``dtype=np.long`` — an alias numpy 1.24-1.26 removed (``AttributeError``); when
    ``np.long`` is missing it is set to ``np.int64`` once, with a warning (numpy 2 has
    ``np.long`` again). Same arguments as ``ObjectSample``.
    """

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        if not hasattr(np, "long"):
            warnings.warn("simfuse: numpy has no np.long (removed in 1.24, back in 2.0); mmdet3d 1.4.0's "
                          "DataBaseSampler.sample_all needs it: setting np.long = np.int64", RuntimeWarning,
                          stacklevel=2)
            np.long = np.int64  # type: ignore[attr-defined]

    def transform(self, input_dict: dict) -> dict:
        w = weights_of(input_dict, "ObjectSampleWithWeights (input)")
        n_in = box_count(input_dict)
        out = super().transform(input_dict)
        if w is not None:
            n_out = box_count(out)
            if n_out < n_in:
                raise RuntimeError(f"ObjectSampleWithWeights: ObjectSample dropped boxes ({n_in} -> {n_out}); this "
                                   f"mmdet3d version does not keep the existing boxes first")
            out[GT_WEIGHTS_KEY] = np.concatenate([w, np.ones(n_out - n_in, np.float32)])
        return out


class ObjectRangeFilterWithWeights(ObjectRangeFilter):
    """``ObjectRangeFilter`` that applies its BEV-range mask to ``gt_weights_3d`` too (same
    arguments). The mask is recomputed exactly as upstream does, from the boxes before the filter."""

    def transform(self, input_dict: dict) -> dict:
        w = weights_of(input_dict, "ObjectRangeFilterWithWeights (input)")
        if w is None:
            return super().transform(input_dict)
        boxes = input_dict["gt_bboxes_3d"]
        bev = self.pcd_range[[0, 2, 3, 5]] if type(boxes).__name__ == "CameraInstance3DBoxes" else \
            self.pcd_range[[0, 1, 3, 4]]
        mask = _mask_numpy(boxes.in_range_bev(bev))
        out = super().transform(input_dict)
        if box_count(out) != int(mask.sum()):
            raise RuntimeError(f"ObjectRangeFilterWithWeights: upstream kept {box_count(out)} boxes, the recomputed "
                               f"mask {int(mask.sum())}")
        out[GT_WEIGHTS_KEY] = w[mask]
        return out


class ObjectNameFilterWithWeights(ObjectNameFilter):
    """``ObjectNameFilter`` that applies its class mask to ``gt_weights_3d`` too (same arguments)."""

    def transform(self, input_dict: dict) -> dict:
        w = weights_of(input_dict, "ObjectNameFilterWithWeights (input)")
        if w is None:
            return super().transform(input_dict)
        mask = np.array([int(n) in self.labels for n in np.asarray(input_dict["gt_labels_3d"]).reshape(-1)], bool)
        out = super().transform(input_dict)
        out[GT_WEIGHTS_KEY] = w[mask]
        return out


class Pack3DDetInputsWithWeights(Pack3DDetInputs):
    """``Pack3DDetInputs`` that also packs ``gt_weights_3d`` -> ``gt_instances_3d.weights_3d``
    ((M,) float32 tensor) and ``simfuse_refresh_id`` into the metainfo.

    keys: as upstream; ``'gt_weights_3d'`` is appended when ``'gt_bboxes_3d'`` is among them and it
        is not (upstream would drop the weights silently). A sample without weights (a source
        sample, or a pipeline without ``ApplySimFuseEdits``) gets ones — unweighted, upstream's loss.
    meta_keys: as upstream; ``'simfuse_refresh_id'`` is appended.
    Raises ``ValueError`` when the weights and the boxes differ in length.
    """

    INSTANCEDATA_3D_KEYS = list(Pack3DDetInputs.INSTANCEDATA_3D_KEYS) + [GT_WEIGHTS_KEY]

    def __init__(self, keys: Any, meta_keys: Any = None, **kwargs: Any) -> None:
        keys = list(keys)
        if "gt_bboxes_3d" in keys and GT_WEIGHTS_KEY not in keys:
            keys.append(GT_WEIGHTS_KEY)
        if meta_keys is None:
            super().__init__(keys=tuple(keys), **kwargs)
        else:
            super().__init__(keys=tuple(keys), meta_keys=meta_keys, **kwargs)
        if REFRESH_ID_KEY not in self.meta_keys:
            self.meta_keys = tuple(self.meta_keys) + (REFRESH_ID_KEY,)

    def pack_single_results(self, results: dict) -> dict:
        import torch

        if GT_WEIGHTS_KEY in self.keys and "gt_bboxes_3d" in results:
            w = weights_of(results, "Pack3DDetInputsWithWeights")
            if w is None:
                w = np.ones(box_count(results), np.float32)
            results[GT_WEIGHTS_KEY] = torch.from_numpy(np.ascontiguousarray(w, dtype=np.float32))
        return super().pack_single_results(results)


for _cls in (ObjectSampleWithWeights, ObjectRangeFilterWithWeights, ObjectNameFilterWithWeights,
             Pack3DDetInputsWithWeights):
    TRANSFORMS.register_module(module=_cls, force=True)
