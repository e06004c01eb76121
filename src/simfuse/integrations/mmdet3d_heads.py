"""MMDetection3D heads whose box-regression losses take CMLR weights (docs/method.md §4; integration
notes §4), and nothing else.

Needs ``mmdet3d`` (1.x): importing this module registers, in mmdet3d's ``MODELS``,

- anchor heads :class:`SimFuseAnchor3DHead` (``Anchor3DHead``: PointPillars, SECOND) and
  :class:`SimFusePartA2RPNHead` (``PartA2RPNHead``: the RPN of PartA2 and PV-RCNN);
- R-CNN box heads :class:`SimFusePartA2BboxHead`, :class:`SimFusePVRCNNBBoxHead`,
  :class:`SimFusePointRCNNBboxHead`, and the RoI heads that hand them each sample's weights,
  :class:`SimFusePartAggregationROIHead`, :class:`SimFusePVRCNNRoiHead`,
  :class:`SimFusePointRCNNRoIHead`.

Swap ``type`` in a model config (``type='Anchor3DHead'`` -> ``'SimFuseAnchor3DHead'``); every
other argument stays. The weights are ``gt_instances_3d.weights_3d`` ((G,) per sample, packed by
:class:`~simfuse.integrations.mmdet3d_pipeline.Pack3DDetInputsWithWeights`). A batch without
them (or with all weights 1) gives upstream's losses exactly (tested against mmdet3d 1.4.0).

Anchor heads: each positive anchor's ``bbox_weights`` row is scaled by the weight of the gt it is
assigned to, and only ``loss_bbox`` is renormalised: upstream divides it, like ``loss_cls`` and
``loss_dir``, by ``num_total_samples`` = Σ_samples max(P_s, 1) (P_s positive anchors of sample s);
here ``loss_bbox`` is divided by ``max(1, Σ_s (W_s if P_s > 0 else 1))``, W_s the sum of the
weights of sample s's positive anchors — Σ w L / Σ w with upstream's count of 1 for a sample
without positives, so with unit weights it is upstream's normaliser exactly (docs/decisions.md
D-12.4). ``loss_cls`` and ``loss_dir`` are upstream's, untouched.

R-CNN box heads: per sample, each foreground RoI takes the weight of its gt
(``sampling_result.pos_assigned_gt_inds``, global gt rows — the per-class assigners of the RoI
heads map them back), *before* the batch is concatenated; then ``bbox_weights /=
clamp(sum, 1)`` as upstream (:func:`~simfuse.integrations.mmdet3d_losses.rcnn_bbox_weights`).
The classification and corner losses are untouched.
"""

from __future__ import annotations

import warnings
from typing import Any, List, Optional

try:
    import torch
    from mmdet3d.models.dense_heads import Anchor3DHead, PartA2RPNHead
    from mmdet3d.models.roi_heads import PartAggregationROIHead, PointRCNNRoIHead, PVRCNNRoiHead
    from mmdet3d.models.roi_heads.bbox_heads import PartA2BboxHead, PointRCNNBboxHead, PVRCNNBBoxHead
    from mmdet3d.registry import MODELS
except ImportError as exc:  # pragma: no cover - exercised only without mmdet3d
    raise ImportError("simfuse.integrations.mmdet3d_heads needs mmdet3d (1.x); the rest of simfuse does not "
                      "(see examples/mmdet3d/README.md, `make test-frameworks`)") from exc

from .mmdet3d_losses import positive_gt_weights, rcnn_bbox_weights

__all__ = ["SimFuseAnchor3DHead", "SimFusePartA2RPNHead", "SimFusePartA2BboxHead", "SimFusePVRCNNBBoxHead",
           "SimFusePointRCNNBboxHead", "SimFusePartAggregationROIHead", "SimFusePVRCNNRoiHead",
           "SimFusePointRCNNRoIHead", "WEIGHTS_FIELD"]

WEIGHTS_FIELD = "weights_3d"
"""The ``gt_instances_3d`` field the heads read ((G,) float)."""


class _RecordingSampler:
    """Wraps a head's ``bbox_sampler`` and keeps the last ``SamplingResult``: upstream's
    ``anchor_target_single_assigner`` does not return ``pos_assigned_gt_inds``."""

    def __init__(self, sampler: Any) -> None:
        self.sampler = sampler
        self.last = None

    def sample(self, *args: Any, **kwargs: Any) -> Any:
        self.last = self.sampler.sample(*args, **kwargs)
        return self.last

    def __getattr__(self, name: str) -> Any:  # everything else is the wrapped sampler's
        if name in ("sampler", "last") or name.startswith("__"):  # not yet set (copy, unpickle)
            raise AttributeError(name)
        return getattr(self.sampler, name)


def _gt_weights(gt_instance_3d: Any) -> Optional[torch.Tensor]:
    if WEIGHTS_FIELD not in gt_instance_3d:
        return None
    w = gt_instance_3d[WEIGHTS_FIELD]
    if not isinstance(w, torch.Tensor):
        raise TypeError(f"gt_instances_3d.{WEIGHTS_FIELD}: expected a torch.Tensor (pack with "
                        f"Pack3DDetInputsWithWeights), got {type(w).__name__}")
    return w


_NO_WEIGHTS = ("{head}: the batch's gt_instances_3d carry no weights_3d, so the box-regression loss is upstream's, "
               "unweighted (CMLR off); pack the train pipeline with Pack3DDetInputsWithWeights "
               "(simfuse.integrations.mmdet3d_pipeline)")


def _warn_once(obj: Any, text: str) -> None:
    if not getattr(obj, "_sf_warned", False):
        obj._sf_warned = True
        warnings.warn(text, RuntimeWarning, stacklevel=3)


class _WeightedAnchorMixin:
    """CMLR for ``Anchor3DHead`` and its subclasses (module docstring)."""

    _simfuse_cmlr = True  # mmdet3d_checks.simfuse_heads finds the heads that read the weights by this

    def _init_assigner_sampler(self) -> None:
        super()._init_assigner_sampler()
        if getattr(self, "bbox_sampler", None) is not None and not isinstance(self.bbox_sampler, _RecordingSampler):
            self.bbox_sampler = _RecordingSampler(self.bbox_sampler)

    def anchor_target_3d_single(self, anchors, gt_instance_3d, gt_instance_ignore, input_meta, **kwargs):
        # assign_per_class rebuilds per-class InstanceData with only labels and boxes: remember the
        # sample's full gt so anchor_target_single_assigner can find the weights of the subset
        self._sf_full_gt = gt_instance_3d
        try:
            return super().anchor_target_3d_single(anchors, gt_instance_3d, gt_instance_ignore, input_meta, **kwargs)
        finally:
            self._sf_full_gt = None

    def _subset_weights(self, bbox_assigner, gt_instance_3d) -> Optional[torch.Tensor]:
        w = _gt_weights(gt_instance_3d)
        if w is not None:
            return w
        full = getattr(self, "_sf_full_gt", None)
        if full is None or full is gt_instance_3d or _gt_weights(full) is None:
            return None
        if not (self.assign_per_class and isinstance(self.bbox_assigner, list)):
            return None
        cls = next(i for i, a in enumerate(self.bbox_assigner) if a is bbox_assigner)
        mask = full.labels_3d == cls  # the subset upstream built (anchor_target_3d_single)
        if int(mask.sum()) != len(gt_instance_3d):
            raise RuntimeError(f"SimFuse anchor head: class {cls} subset has {len(gt_instance_3d)} gts, the labels "
                               f"say {int(mask.sum())}")
        return _gt_weights(full)[mask]

    def anchor_target_single_assigner(self, bbox_assigner, anchors, gt_instance_3d, gt_instance_ignore, input_meta,
                                      num_classes=1, sampling=True):
        w = self._subset_weights(bbox_assigner, gt_instance_3d)
        if isinstance(self.bbox_sampler, _RecordingSampler):
            self.bbox_sampler.last = None
        out = super().anchor_target_single_assigner(bbox_assigner, anchors, gt_instance_3d, gt_instance_ignore,
                                                    input_meta, num_classes, sampling)
        pos_inds = out[6]
        if w is None or len(pos_inds) == 0:
            return out
        res = self.bbox_sampler.last
        if res is None or not torch.equal(res.pos_inds, pos_inds):
            raise RuntimeError("SimFuse anchor head: could not recover the positive anchors' gt rows")
        bbox_weights = out[3]
        pw = positive_gt_weights(res.pos_assigned_gt_inds, w).to(bbox_weights)
        bbox_weights[pos_inds, :] = bbox_weights[pos_inds, :] * pw[:, None]
        return out

    def anchor_target_3d(self, anchor_list, batch_gt_instances_3d, batch_input_metas, *args, **kwargs):
        targets = super().anchor_target_3d(anchor_list, batch_gt_instances_3d, batch_input_metas, *args, **kwargs)
        self._sf_bbox_ratio = None
        if targets is None:
            return targets
        if all(_gt_weights(g) is None for g in batch_gt_instances_3d):
            _warn_once(self, _NO_WEIGHTS.format(head=type(self).__name__))
            return targets
        labels_list, bbox_weights_list, num_total_pos = targets[0], targets[3], targets[6]
        # per sample s: P_s positives, W_s their weight sum (levels are stacked (B, A_level, ...))
        pos = sum(((lab >= 0) & (lab < self.num_classes)).reshape(lab.shape[0], -1).sum(1) for lab in labels_list)
        wsum = sum(bw[..., 0].reshape(bw.shape[0], -1).sum(1) for bw in bbox_weights_list)
        has = pos > 0
        extra = float((wsum[has] - pos[has].to(wsum)).sum())
        n_total = num_total_pos + targets[7] if self.sampling else num_total_pos
        factor = max(1.0, float(n_total) + extra)
        self._sf_bbox_ratio = float(n_total) / factor
        return targets

    def _loss_by_feat_single(self, *args, **kwargs):
        loss_cls, loss_bbox, loss_dir = super()._loss_by_feat_single(*args, **kwargs)
        ratio = getattr(self, "_sf_bbox_ratio", None)
        if ratio is not None and ratio != 1.0:
            loss_bbox = loss_bbox * ratio  # upstream divided by num_total_samples; CMLR divides by Σw
        return loss_cls, loss_bbox, loss_dir


class SimFuseAnchor3DHead(_WeightedAnchorMixin, Anchor3DHead):
    """``Anchor3DHead`` with CMLR box-regression weights (module docstring); same arguments."""


class SimFusePartA2RPNHead(_WeightedAnchorMixin, PartA2RPNHead):
    """``PartA2RPNHead`` (PartA2, PV-RCNN RPN) with CMLR box-regression weights; same arguments."""


class _WeightedRcnnTargetsMixin:
    """CMLR for the R-CNN box heads: weights enter per sample, before the concatenation."""

    _simfuse_cmlr = True

    def get_targets(self, sampling_results: List[Any], rcnn_train_cfg: Any, concat: bool = True):
        if sampling_results and not all(hasattr(r, "gt_weights") for r in sampling_results):
            raise ValueError(f"{type(self).__name__}: its RoI head did not attach the samples' weights "
                             f"(sampling_result.gt_weights): pair it with its SimFuse RoI head "
                             f"(SimFusePartAggregationROIHead / SimFusePVRCNNRoiHead / SimFusePointRCNNRoIHead)")
        per = super().get_targets(sampling_results, rcnn_train_cfg, concat=False)
        weights = [getattr(r, "gt_weights", None) for r in sampling_results]
        if concat and all(w is None for w in weights):
            _warn_once(self, _NO_WEIGHTS.format(head=type(self).__name__))
        if not concat:
            if all(w is None for w in weights):
                return per
            raise ValueError("SimFuse R-CNN head: get_targets(concat=False) returns upstream's unnormalised "
                             "weights; CMLR needs concat=True")
        label, bbox_targets, pos_gt_bboxes, reg_mask, label_weights, bbox_weights = per
        label_weights = torch.cat(label_weights, 0)
        label_weights = label_weights / torch.clamp(label_weights.sum(), min=1.0)
        if all(w is None for w in weights):
            bw = torch.cat(bbox_weights, 0)
            bw = bw / torch.clamp(bw.sum(), min=1.0)
        else:
            ws = [w if w is not None else torch.ones(int(r.num_gts), device=m.device)
                  for w, r, m in zip(weights, sampling_results, reg_mask)]
            bw = rcnn_bbox_weights(list(reg_mask), [r.pos_assigned_gt_inds for r in sampling_results], ws)
        return (torch.cat(label, 0), torch.cat(bbox_targets, 0), torch.cat(pos_gt_bboxes, 0),
                torch.cat(reg_mask, 0), label_weights, bw)


class SimFusePartA2BboxHead(_WeightedRcnnTargetsMixin, PartA2BboxHead):
    """``PartA2BboxHead`` with CMLR box-regression weights; same arguments."""


class SimFusePVRCNNBBoxHead(_WeightedRcnnTargetsMixin, PVRCNNBBoxHead):
    """``PVRCNNBBoxHead`` with CMLR box-regression weights; same arguments."""


class SimFusePointRCNNBboxHead(_WeightedRcnnTargetsMixin, PointRCNNBboxHead):
    """``PointRCNNBboxHead`` with CMLR box-regression weights; same arguments."""


class _GtWeightsOnSamplingMixin:
    """Attach each sample's ``gt_instances_3d.weights_3d`` to its sampling result (``gt_weights``)."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        bbox_head = getattr(self, "bbox_head", None)
        if bbox_head is not None and not getattr(type(bbox_head), "_simfuse_cmlr", False):
            raise ValueError(f"{type(self).__name__}: its bbox_head is {type(bbox_head).__name__}, which ignores the "
                             f"weights this RoI head attaches; set roi_head.bbox_head.type to its SimFuse twin "
                             f"(SimFusePartA2BboxHead / SimFusePVRCNNBBoxHead / SimFusePointRCNNBboxHead)")

    def _assign_and_sample(self, rpn_results_list, batch_gt_instances_3d, batch_gt_instances_ignore):
        results = super()._assign_and_sample(rpn_results_list, batch_gt_instances_3d, batch_gt_instances_ignore)
        for res, gt in zip(results, batch_gt_instances_3d):
            w = _gt_weights(gt)
            res.gt_weights = None if w is None else w.to(res.pos_assigned_gt_inds.device)
        return results


class SimFusePartAggregationROIHead(_GtWeightsOnSamplingMixin, PartAggregationROIHead):
    """``PartAggregationROIHead`` passing CMLR weights to its bbox head; same arguments."""


class SimFusePVRCNNRoiHead(_GtWeightsOnSamplingMixin, PVRCNNRoiHead):
    """``PVRCNNRoiHead`` passing CMLR weights to its bbox head; same arguments."""


class SimFusePointRCNNRoIHead(_GtWeightsOnSamplingMixin, PointRCNNRoIHead):
    """``PointRCNNRoIHead`` passing CMLR weights to its bbox head; same arguments."""


for _cls in (SimFuseAnchor3DHead, SimFusePartA2RPNHead, SimFusePartA2BboxHead, SimFusePVRCNNBBoxHead,
             SimFusePointRCNNBboxHead, SimFusePartAggregationROIHead, SimFusePVRCNNRoiHead, SimFusePointRCNNRoIHead):
    MODELS.register_module(module=_cls, force=True)
