"""CMLR weight hooks for OpenPCDet's box-regression losses (docs/method.md §4; integration notes §2).

Pure torch functions, called from a patched head (examples/openpcdet/README.md). Shapes are
OpenPCDet's: B samples, A anchors per sample, R sampled RoIs per sample (``ROI_PER_IMAGE``),
K heat-map slots (``NUM_MAX_OBJS``), G the padded gt count of the collated ``gt_boxes`` (B, G, 8)
and of ``gt_weights`` (B, G) (:func:`~simfuse.integrations.openpcdet.collate_gt_weights`).

Each hook returns weights that drop into the place of OpenPCDet's own positive-count
normalisation and reproduce it exactly when every weight is 1 (tests/test_openpcdet_integration.py
writes the upstream formulas as references):

- anchor head: :func:`anchor_reg_weights` replaces ``positives / clamp(positives.sum(1), 1)`` in
  ``AnchorHeadTemplate.get_box_reg_layer_loss`` (per-sample normaliser, as upstream);
- RoI head: :func:`roi_reg_weights` replaces ``fg_mask / max(fg_sum, 1)`` in
  ``RoIHeadTemplate.get_box_reg_layer_loss`` (batch-level normaliser, as upstream);
- CenterHead: :func:`centerhead_weight_mask` turns the long slot ``mask`` into a float weight
  mask and :func:`centerhead_reg_loss` is ``loss_utils._reg_loss`` with it:
  ``sum(w * |pred - target|) / max(1, sum(w))`` per code dimension. (Upstream ``_reg_loss``
  itself cannot take a float mask: it multiplies an *expanded view* in place, which only works
  because ``.float()`` copies a long mask — a float mask raises "more than one element of the
  written-to tensor refers to a single memory location"; tested.)

torch is imported when a hook is called, never at import.
"""

from __future__ import annotations

from typing import Any

from .._validation import check_int, is_torch_tensor
from ..cmlr import unit_weights

__all__ = ["remap_gt_index", "anchor_gt_index", "anchor_reg_weights", "roi_reg_weights",
           "centerhead_slot_weights", "centerhead_slot_weights_per_head", "centerhead_weight_mask",
           "centerhead_reg_loss"]


def _tensor(x: Any, name: str, ndim: int):
    if not is_torch_tensor(x):
        raise TypeError(f"{name}: expected a torch.Tensor, got {type(x).__name__}")
    if x.dim() != ndim:
        want = {1: "(A,)", 2: "(B, *)"}[ndim]
        raise ValueError(f"{name}: expected shape {want}, got {tuple(x.shape)}")
    return x


def _check_weights(gt_weights: Any, batch: int):
    import torch

    w = _tensor(gt_weights, "gt_weights", 2)
    if w.shape[0] != batch:
        raise ValueError(f"gt_weights: expected shape ({batch}, G), got {tuple(w.shape)}")
    if w.numel() and (not bool(torch.isfinite(w).all()) or float(w.min()) < 0):
        raise ValueError("gt_weights: expected finite values >= 0")
    return w


def _unit(gt_weights, index, positive, name: str):
    """(B, U) :func:`simfuse.unit_weights`, its error re-worded for the hook argument ``name``."""
    try:
        return unit_weights(gt_weights, index, positive)
    except ValueError as exc:
        raise ValueError(f"{name}: positive units must be matched to gt rows in [0, {gt_weights.shape[1]}) "
                         f"({exc})") from None


# ------------------------------------------------------------------------------ anchor head
def remap_gt_index(local_index: Any, subset_mask: Any):
    """Map indices into a masked gt subset back to gt rows.

    local_index: (A,) int — e.g. ``anchor_to_gt_argmax`` computed on ``cur_gt[mask]`` (the
        class-masked gts of ``AxisAlignedTargetAssigner.assign_targets``); -1 = unmatched
    subset_mask: (G,) bool — that ``mask`` over the sample's gt rows
    returns (A,) long — the row in the sample's gt (and ``gt_weights``) rows, -1 kept.

    >>> import torch
    >>> remap_gt_index(torch.tensor([1, -1, 0]), torch.tensor([False, True, False, True])).tolist()
    [3, -1, 1]
    """
    import torch

    li = _tensor(local_index, "local_index", 1)
    sm = _tensor(subset_mask, "subset_mask", 1).to(device=li.device, dtype=torch.bool)
    rows = torch.nonzero(sm, as_tuple=False).view(-1)
    li = li.long()
    if bool(((li >= rows.numel())).any()):
        raise ValueError(f"local_index: values must be < {rows.numel()} (rows in the subset), got max {int(li.max())}")
    if rows.numel() == 0:
        return torch.full_like(li, -1)
    return torch.where(li >= 0, rows[li.clamp(min=0)], torch.full_like(li, -1))


def anchor_gt_index(labels: Any, anchor_to_gt_argmax: Any):
    """(A,) long — the gt (within the gts passed to ``assign_targets_single``) each positive
    anchor regresses to, -1 elsewhere. ``labels`` (A,) int are the assigner's final anchor labels
    (> 0 positive); ``anchor_to_gt_argmax`` (A,) is the index its ``bbox_targets`` use.

    >>> import torch
    >>> anchor_gt_index(torch.tensor([1, 0, 2, -1]), torch.tensor([0, 1, 1, 0])).tolist()
    [0, -1, 1, -1]
    """
    import torch

    lab = _tensor(labels, "labels", 1)
    arg = _tensor(anchor_to_gt_argmax, "anchor_to_gt_argmax", 1).to(lab.device)
    if arg.shape != lab.shape:
        raise ValueError(f"anchor_to_gt_argmax: expected shape {tuple(lab.shape)} like labels, got {tuple(arg.shape)}")
    return torch.where(lab > 0, arg.long(), torch.full_like(arg.long(), -1))


def anchor_reg_weights(box_cls_labels: Any, anchor_gt_index: Any, gt_weights: Any, *, normalize: str = "unit"):
    """Per-anchor regression weights for ``AnchorHeadTemplate.get_box_reg_layer_loss``.

    box_cls_labels: (B, A) int — ``forward_ret_dict['box_cls_labels']`` (> 0 positive)
    anchor_gt_index: (B, A) int — each anchor's gt row (:func:`anchor_gt_index` +
        :func:`remap_gt_index`, concatenated like ``box_cls_labels``), anything where not positive
    gt_weights: (B, G) float — collated ``gt_weights``
    normalize: ``"unit"`` (default, docs/method.md §4): ``w_a / max(1, sum_a w_a)`` per sample — with
        all weights 1 exactly upstream's ``positives / clamp(positives.sum(1), min=1)``.
        ``"object"``: strict object-level variant, each matched object counts once:
        ``w_i / n_i / max(1, sum_i w_i)`` (n_i = its positive anchors, the sum over matched
        objects of the sample); with unit weights this is a mean over objects of the mean over
        their anchors — *not* upstream's normalisation.
    returns (B, A) float, to use as ``reg_weights`` for the loc (and direction) loss.

    >>> import torch
    >>> t = torch.tensor
    >>> w = anchor_reg_weights(t([[1, 0, 1]]), t([[0, -1, 1]]), t([[1.0, 0.5]]))
    >>> [round(v, 4) for v in w[0].tolist()]  # (1, 0, 0.5) / 1.5
    [0.6667, 0.0, 0.3333]
    """
    import torch

    if anchor_gt_index is None:
        raise ValueError("anchor_gt_index: None — the target assigner did not export it (st3d.patch patches "
                         "AxisAlignedTargetAssigner; ATSSTargetAssigner is not patched)")
    lab = _tensor(box_cls_labels, "box_cls_labels", 2)
    idx = _tensor(anchor_gt_index, "anchor_gt_index", 2)
    if idx.shape != lab.shape:
        raise ValueError(f"anchor_gt_index: expected shape {tuple(lab.shape)} like box_cls_labels, got {tuple(idx.shape)}")
    w = _check_weights(gt_weights, lab.shape[0])
    if not torch.is_floating_point(w):
        w = w.float()
    positive = lab.to(w.device) > 0
    u = _unit(w, idx, positive, "anchor_gt_index")
    if normalize == "unit":
        return u / torch.clamp(u.sum(1, keepdim=True), min=1.0)
    if normalize == "object":
        g = w.shape[1]
        if g == 0:
            return u
        safe = torch.where(positive, idx.to(w.device).long(), torch.zeros_like(idx, device=w.device).long())
        counts = torch.zeros_like(w).scatter_add_(1, safe, positive.to(w.dtype))
        matched = counts > 0
        denom = torch.clamp((w * matched).sum(1, keepdim=True), min=1.0)
        per_anchor_n = torch.gather(counts, 1, safe).clamp(min=1.0)
        return torch.where(positive, u / per_anchor_n / denom, torch.zeros_like(u))
    raise ValueError(f"normalize: expected 'unit' or 'object', got {normalize!r}")


# ------------------------------------------------------------------------------ RoI head
def roi_reg_weights(reg_valid_mask: Any, gt_assignment: Any, gt_weights: Any, *, normalize: bool = True):
    """Per-RoI regression weights for ``RoIHeadTemplate.get_box_reg_layer_loss``.

    reg_valid_mask: (B, R) long — ``forward_ret_dict['reg_valid_mask']`` (> 0 foreground)
    gt_assignment: (B, R) long — the gt row of each *sampled* RoI, ``gt_assignment[sampled_inds]``
        of ``ProposalTargetLayer.sample_rois_for_rcnn`` (one-line export, README)
    gt_weights: (B, G) float — collated ``gt_weights``
    normalize: divide by ``max(1, sum of all RoI weights in the batch)`` — upstream's batch-level
        ``max(fg_sum, 1)``; with all weights 1 the result equals ``fg_mask / max(fg_sum, 1)``
    returns (B, R) float; the loss is ``(rcnn_loss_reg.view(B*R, -1) * w.view(-1, 1)).sum()``
    and the corner loss ``(loss_corner * w.view(-1)[fg_mask]).sum()``.

    >>> import torch
    >>> w = roi_reg_weights(torch.tensor([[1, 1, 0]]), torch.tensor([[1, 0, 0]]), torch.tensor([[1.0, 0.5]]))
    >>> [round(v, 4) for v in w[0].tolist()]  # (0.5, 1, 0) / 1.5
    [0.3333, 0.6667, 0.0]
    """
    import torch

    mask = _tensor(reg_valid_mask, "reg_valid_mask", 2)
    idx = _tensor(gt_assignment, "gt_assignment", 2)
    if idx.shape != mask.shape:
        raise ValueError(f"gt_assignment: expected shape {tuple(mask.shape)} like reg_valid_mask, got {tuple(idx.shape)}")
    w = _check_weights(gt_weights, mask.shape[0])
    if not torch.is_floating_point(w):
        w = w.float()
    u = _unit(w, idx, mask.to(w.device) > 0, "gt_assignment")
    return u / torch.clamp(u.sum(), min=1.0) if normalize else u


# ------------------------------------------------------------------------------ CenterHead
def centerhead_slot_weights(gt_weights: Any, head_gt_mask: Any, num_max_objs: int):
    """Per-slot weights of one CenterHead head.

    gt_weights: (B, G) float — collated ``gt_weights``
    head_gt_mask: (B, G) bool — gt rows that ``CenterHead.assign_targets`` gives this head (class
        in the head's names; padding rows excluded), in their original order
    num_max_objs: K — the head's ``NUM_MAX_OBJS``
    returns (B, K) float: slot k holds the weight of the head's k-th gt (as ``ret_boxes``/``mask``
    are filled), 0 beyond.

    >>> import torch
    >>> t = torch.tensor
    >>> centerhead_slot_weights(t([[0.5, 1.0, 0.25]]), t([[True, False, True]]), 4).tolist()
    [[0.5, 0.25, 0.0, 0.0]]
    """
    import torch

    w = _check_weights(gt_weights, gt_weights.shape[0] if is_torch_tensor(gt_weights) else 0)
    hm = _tensor(head_gt_mask, "head_gt_mask", 2).to(device=w.device, dtype=torch.bool)
    if hm.shape != w.shape:
        raise ValueError(f"head_gt_mask: expected shape {tuple(w.shape)} like gt_weights, got {tuple(hm.shape)}")
    k = check_int(num_max_objs, "num_max_objs", minimum=1)
    out = torch.zeros((w.shape[0], k), dtype=w.dtype if torch.is_floating_point(w) else torch.float32, device=w.device)
    for b in range(w.shape[0]):
        sel = w[b][hm[b]][:k]
        out[b, :sel.numel()] = sel
    return out


def centerhead_slot_weights_per_head(gt_weights: Any, gt_labels: Any, class_names: Any, class_names_each_head: Any,
                                     num_max_objs: int) -> list:
    """The slot weights of every CenterHead head, from the *original* class column.

    Call it at the top of ``CenterHead.assign_targets``, before its loop overwrites the class
    column of ``gt_boxes`` in place with head-local ids (read at OpenPCDet 8cacccec).

    gt_weights: (B, G) float — collated ``gt_weights``
    gt_labels: (B, G) — ``gt_boxes[..., -1]``: 1-based class ids into ``class_names``, 0 padding,
        negative = ignored (ST3D); padding and ignored rows are in no head
    class_names: the model's class names; class_names_each_head: the head's names per head
    num_max_objs: ``NUM_MAX_OBJS``
    returns a list with one (B, K) float tensor per head (:func:`centerhead_slot_weights`).

    >>> import torch
    >>> t = torch.tensor
    >>> w = centerhead_slot_weights_per_head(t([[0.5, 1.0, 0.25]]), t([[1.0, 2.0, 1.0]]), ["Car", "Ped"],
    ...                                      [["Car"], ["Ped"]], 3)
    >>> [x.tolist() for x in w]
    [[[0.5, 0.25, 0.0]], [[1.0, 0.0, 0.0]]]
    """
    import torch

    lab = _tensor(gt_labels, "gt_labels", 2)
    names = [str(n) for n in class_names]
    masks = []
    for h, head in enumerate(class_names_each_head):
        unknown = [n for n in head if n not in names]
        if unknown:
            raise ValueError(f"class_names_each_head[{h}]: {unknown} not in class_names {names}")
        ids = torch.tensor([names.index(n) + 1 for n in head], device=lab.device)
        lab_long = torch.round(lab.detach()).long()
        masks.append((lab_long > 0) & torch.isin(lab_long, ids))
    return [centerhead_slot_weights(gt_weights, m, num_max_objs) for m in masks]


def centerhead_weight_mask(mask: Any, slot_weights: Any):
    """(B, K) float ``mask * slot_weights`` to pass as the ``mask`` of ``RegLossCenterNet`` —
    its ``_reg_loss`` then computes ``sum(w * L) / max(1, sum(w))``; with all weights 1 the
    result equals the long mask's exactly.

    mask: (B, K) long/bool — ``target_dicts['masks'][head]``
    slot_weights: (B, K) float — :func:`centerhead_slot_weights`

    >>> import torch
    >>> centerhead_weight_mask(torch.tensor([[1, 1, 0, 0]]), torch.tensor([[0.5, 0.25, 0.0, 0.0]])).tolist()
    [[0.5, 0.25, 0.0, 0.0]]
    """
    import torch

    m = _tensor(mask, "mask", 2)
    sw = _tensor(slot_weights, "slot_weights", 2).to(m.device)
    if sw.shape != m.shape:
        raise ValueError(f"slot_weights: expected shape {tuple(m.shape)} like mask, got {tuple(sw.shape)}")
    if sw.numel() and (not bool(torch.isfinite(sw).all()) or float(sw.min()) < 0):
        raise ValueError("slot_weights: expected finite values >= 0")
    dt = sw.dtype if torch.is_floating_point(sw) else torch.float32
    return (m > 0).to(dt) * sw.to(dt)


def centerhead_reg_loss(pred: Any, target: Any, weight_mask: Any):
    """Weighted ``loss_utils._reg_loss`` (the L1 loss of ``RegLossCenterNet``).

    pred: (B, K, C) float — predictions gathered at the slots' indices
    target: (B, K, C) float — ``target_boxes``; NaN entries are ignored, as upstream
    weight_mask: (B, K) float >= 0 — :func:`centerhead_weight_mask` (or the long ``mask``)
    returns (C,) — ``sum_{b,k} w |pred - target| / max(1, sum_{b,k} w)`` per code dimension;
    with the long mask it equals upstream ``_reg_loss``.

    >>> import torch
    >>> pred, target = torch.zeros(1, 4, 2), torch.full((1, 4, 2), 2.0)
    >>> centerhead_reg_loss(pred, target, torch.tensor([[0.5, 0.25, 0.0, 0.0]])).tolist()  # 0.75 * 2 / 1
    [1.5, 1.5]
    """
    import torch

    p = _tensor(pred, "pred", 3) if is_torch_tensor(pred) and pred.dim() == 3 else None
    if p is None:
        raise ValueError(f"pred: expected a (B, K, C) tensor, got {type(pred).__name__} "
                         f"{tuple(getattr(pred, 'shape', ()))}")
    if not is_torch_tensor(target) or tuple(target.shape) != tuple(p.shape):
        raise ValueError(f"target: expected a tensor of shape {tuple(p.shape)}, got {tuple(getattr(target, 'shape', ()))}")
    wm = _tensor(weight_mask, "weight_mask", 2)
    if tuple(wm.shape) != tuple(p.shape[:2]):
        raise ValueError(f"weight_mask: expected shape {tuple(p.shape[:2])}, got {tuple(wm.shape)}")
    w = wm.to(device=p.device, dtype=p.dtype)
    num = w.sum()
    valid = ~torch.isnan(target)
    w3 = torch.where(valid, w[..., None].expand_as(p), torch.zeros_like(p))
    # upstream's order of operations (|p*m - t*m|, summed over B then K), so that a 0/1 mask gives
    # its result bit for bit; NaN targets are zeroed first (upstream: NaN * 0 stays NaN)
    loss = (p * w3 - torch.nan_to_num(target) * w3).abs().transpose(2, 0)
    return loss.sum(dim=2).sum(dim=1) / torch.clamp_min(num, 1.0)
