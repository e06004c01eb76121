"""CMLR ``bbox_weights`` recipe for MMDetection3D's anchor and R-CNN heads (docs/method.md §4;
integration notes §4).

Part of :mod:`simfuse.integrations.mmdet3d` (import from there). Pure torch, imported when a
helper is called. G = gt boxes of one sample (``gt_instances_3d.weights_3d``, from
``gt_weights_3d``), P = its positive anchors / RoIs, in ``sampling_result.pos_inds`` order,
``pos_assigned_gt_inds`` (P,) their gt rows, C = box code size.

- ``Anchor3DHead``: in ``anchor_target_single_assigner`` replace ``bbox_weights[pos_inds, :] = 1.0``
  by ``bbox_weights[pos_inds, :] = anchor_bbox_weights(torch.ones_like(bbox_weights[pos_inds, :]),
  sampling_result.pos_assigned_gt_inds, gt_instance_3d.weights_3d)``, and in ``loss_by_feat`` use
  :func:`anchor_avg_factor` of the batch's ``bbox_weights`` as ``num_total_samples``:
  ``sum_a w_a L_a / max(1, sum_a w_a)``. With all weights 1 this is upstream's
  ``num_total_pos`` whenever every sample has a positive anchor (upstream counts a sample with
  none as 1, ``max(num_pos, 1)`` per sample; docs/method.md §4 normalises once per batch).
- PartA2 / PV-RCNN / PointRCNN bbox heads: :func:`rcnn_bbox_weights` replaces the ``bbox_weights``
  of ``get_targets`` — per sample ``reg_mask`` rows get the weight of their gt, then
  ``bbox_weights /= clamp(bbox_weights.sum(), 1)`` over the batch, exactly upstream's formula
  (equal to it with unit weights, tested).
"""

from __future__ import annotations

from typing import Any, List, Sequence, Union

from .._validation import is_torch_tensor

__all__ = ["positive_gt_weights", "anchor_bbox_weights", "anchor_avg_factor", "rcnn_bbox_weights"]


def _tensor(x: Any, name: str, ndim: int):
    if not is_torch_tensor(x):
        raise TypeError(f"{name}: expected a torch.Tensor, got {type(x).__name__}")
    if x.dim() != ndim:
        raise ValueError(f"{name}: expected a {ndim}-d tensor, got shape {tuple(x.shape)}")
    return x


def positive_gt_weights(pos_assigned_gt_inds: Any, gt_weights: Any):
    """(P,) float — ``gt_weights[pos_assigned_gt_inds]``, validated.

    pos_assigned_gt_inds: (P,) int — ``sampling_result.pos_assigned_gt_inds`` (rows in [0, G))
    gt_weights: (G,) float >= 0 — the sample's ``gt_instances_3d.weights_3d``

    >>> import torch
    >>> positive_gt_weights(torch.tensor([1, 1, 0]), torch.tensor([0.5, 0.25])).tolist()
    [0.25, 0.25, 0.5]
    """
    import torch

    idx = _tensor(pos_assigned_gt_inds, "pos_assigned_gt_inds", 1)
    w = _tensor(gt_weights, "gt_weights", 1)
    if not torch.is_floating_point(w):
        w = w.float()
    if w.numel() and (not bool(torch.isfinite(w).all()) or float(w.min()) < 0):
        raise ValueError("gt_weights: expected finite values >= 0")
    idx = idx.to(device=w.device, dtype=torch.long)
    if idx.numel() and (int(idx.min()) < 0 or int(idx.max()) >= w.numel()):
        raise ValueError(f"pos_assigned_gt_inds: expected gt rows in [0, {w.numel()}), got range "
                         f"[{int(idx.min())}, {int(idx.max())}] (gt_weights must be aligned with the gts the "
                         f"assigner saw: copy it where the head rebuilds its InstanceData)")
    return w[idx]


def anchor_bbox_weights(bbox_weights: Any, pos_assigned_gt_inds: Any, gt_weights: Any):
    """(P, C) — the positive anchors' ``bbox_weights`` rows scaled by their gt's weight.

    bbox_weights: (P, C) float — upstream's weights of the positive anchors (ones)
    pos_assigned_gt_inds: (P,) int; gt_weights: (G,) float >= 0 (module docstring)
    returns ``bbox_weights * gt_weights[pos_assigned_gt_inds, None]`` (a new tensor, dtype and
    device of ``bbox_weights``).

    >>> import torch
    >>> anchor_bbox_weights(torch.ones(2, 3), torch.tensor([1, 0]), torch.tensor([0.5, 0.25])).tolist()
    [[0.25, 0.25, 0.25], [0.5, 0.5, 0.5]]
    """
    bw = _tensor(bbox_weights, "bbox_weights", 2)
    idx = _tensor(pos_assigned_gt_inds, "pos_assigned_gt_inds", 1)
    if idx.shape[0] != bw.shape[0]:
        raise ValueError(f"pos_assigned_gt_inds: expected shape ({bw.shape[0]},) (one per bbox_weights row), got "
                         f"{tuple(idx.shape)}")
    w = positive_gt_weights(idx, gt_weights).to(device=bw.device, dtype=bw.dtype)
    return bw * w[:, None]


def anchor_avg_factor(bbox_weights: Union[Any, Sequence[Any]]):
    """``max(1, sum of the anchors' weights)`` — the ``avg_factor`` (``num_total_samples``) that
    turns ``loss_bbox(..., weight=bbox_weights, avg_factor=...)`` into ``sum w L / max(1, sum w)``.

    bbox_weights: (..., C) float, or a list of them (per level / per sample) — the batch's
        ``bbox_weights`` before ``code_weight`` (rows of negatives are 0; column 0 is the weight)
    returns a 0-d float tensor (``float(...)`` for a Python number).

    >>> import torch
    >>> bw = torch.tensor([[0.25, 0.25], [0.0, 0.0], [0.5, 0.5]])  # (A, C); a negative anchor in the middle
    >>> float(anchor_avg_factor(bw)), float(anchor_avg_factor([bw, bw * 2]))
    (1.0, 2.25)
    """
    import torch

    items = list(bbox_weights) if isinstance(bbox_weights, (list, tuple)) else [bbox_weights]
    total = None
    for k, bw in enumerate(items):
        if not is_torch_tensor(bw) or bw.dim() < 1:
            raise TypeError(f"bbox_weights[{k}]: expected a (..., C) torch.Tensor, got {type(bw).__name__}")
        s = bw[..., 0].sum() if bw.dim() >= 2 else bw.sum()
        total = s if total is None else total + s.to(total.device)
    if total is None:
        raise ValueError("bbox_weights: expected at least one tensor")
    return torch.clamp(total.float(), min=1.0)


def rcnn_bbox_weights(reg_mask: Union[Any, List[Any]], pos_assigned_gt_inds: Union[Any, List[Any]],
                      gt_weights: Union[Any, List[Any]], *, normalize: bool = True):
    """R-CNN ``bbox_weights`` of ``get_targets``: per sample, each foreground RoI (``reg_mask > 0``)
    takes its gt's weight; concatenated over the batch and divided by ``clamp(sum, min=1)``.

    reg_mask: (R,) long per sample — ``_get_target_single``'s ``reg_mask`` (a list of them for a
        batch, as ``multi_apply`` returns)
    pos_assigned_gt_inds: (P,) per sample, P = its foreground RoIs in order
        (``sampling_result.pos_assigned_gt_inds``); a list for a batch
    gt_weights: (G,) per sample (``gt_instances_3d.weights_3d``); a list for a batch
    normalize: apply upstream's ``bbox_weights /= clamp(bbox_weights.sum(), min=1.0)``
    returns (sum R,) float: with all weights 1 exactly upstream's ``bbox_weights``.

    >>> import torch
    >>> t = torch.tensor
    >>> w = rcnn_bbox_weights([t([1, 0, 1]), t([1])], [t([0, 1]), t([0])], [t([1.0, 0.5]), t([0.5])])
    >>> w.tolist()  # (1, 0, 0.5, 0.5) / 2
    [0.5, 0.0, 0.25, 0.25]
    """
    import torch

    batch = isinstance(reg_mask, (list, tuple))
    masks = list(reg_mask) if batch else [reg_mask]
    inds = list(pos_assigned_gt_inds) if batch else [pos_assigned_gt_inds]
    ws = list(gt_weights) if batch else [gt_weights]
    if not (len(masks) == len(inds) == len(ws)) or not masks:
        raise ValueError(f"rcnn_bbox_weights: expected one reg_mask, pos_assigned_gt_inds and gt_weights per sample, "
                         f"got {len(masks)}, {len(inds)}, {len(ws)}")
    out = []
    for b, (m, idx, w) in enumerate(zip(masks, inds, ws)):
        m = _tensor(m, f"reg_mask[{b}]", 1)
        fg = m > 0
        n_fg = int(fg.sum())
        idx = _tensor(idx, f"pos_assigned_gt_inds[{b}]", 1)
        if idx.shape[0] != n_fg:
            raise ValueError(f"pos_assigned_gt_inds[{b}]: expected {n_fg} entries (foreground RoIs in reg_mask), got "
                             f"{idx.shape[0]}")
        pw = positive_gt_weights(idx, w)
        bw = torch.zeros(m.shape, dtype=pw.dtype, device=m.device)
        bw[fg] = pw.to(m.device)
        out.append(bw)
    bw = torch.cat(out, 0)
    if normalize:
        bw = bw / torch.clamp(bw.sum(), min=1.0)
    return bw
