"""Training, inference and evaluation of the BEV detector (:mod:`experiments.selftrain.model`).

Losses (per batch):

- ``L_heat``: focal loss on the Gaussian heat map (classification, never reweighted).
- ``L_rpn``: L1 on the 8-dim box code at each object's centre slot, ``weighted_loss`` with the
  per-object weights mapped onto slots by ``unit_weights`` — the "RPN localisation" branch.
- ``L_rcnn``: L1 on the second-stage residual over foreground RoIs (BEV IoU >= ``fg_iou``), each
  RoI taking the weight of the object it is assigned to — the "R-CNN regression" branch.
- ``L_quality``: BCE of the RoI quality against Voxel R-CNN's IoU target
  ``clip((IoU_3d - 0.25) / 0.5, 0, 1)`` (classification, never reweighted).

With every object weight 1 (plain self-training, source training) both weighted losses are the
usual means over positives (method.md §4), so the arms differ only in the weights they pass.

Ignored pseudo boxes (ST3D's ignore band, ``Sample.ignored``) carve their window out of
``L_heat`` and get no ``L_rpn`` slot; the second stage matches RoIs to positive boxes only, so a
RoI on an ignored box is background for ``L_quality`` — as in ST3D's configs, whose RoI sampler
matches by class and an ignored box's class is negative (experiments/selftrain/st3d.py).
"""

from __future__ import annotations

import math
import time
from typing import Dict, List, NamedTuple, Optional, Sequence

import numpy as np
import torch
import torch.nn.functional as F

import simfuse
from simfuse.metrics import average_precision, recall_by_support

from .config import DetectorConfig, RunConfig
from .data import REG_DIM, Sample, augment, ground_level, heatmap_targets, load_points, pillar_features
from .model import (BEVDetector, Detections, crop_roi_points, decode_dense, detect, encode_residual, focal_loss,
                    sanitize)

__all__ = ["train_epochs", "predict", "evaluate", "RPN_WEIGHT", "RCNN_WEIGHT", "QUALITY_WEIGHT", "EpochStats"]

RPN_WEIGHT = 0.5
"""Weight of ``L_rpn`` (CenterPoint weighs its summed-over-channels L1 by 0.25; ours 0.5, a guess
that keeps it comparable to the heat-map loss early on)."""
RCNN_WEIGHT = 1.0
QUALITY_WEIGHT = 1.0
_JITTER = np.array([0.3, 0.3, 0.1, 0.1, 0.1, 0.1, 0.15])
"""Std of the jitter of GT RoIs: metres for xyz, relative for size, radians for yaw."""


class EpochStats(NamedTuple):
    epoch: int
    loss: float
    heat: float
    rpn: float
    rcnn: float
    quality: float
    seconds: float


def _grid(points: np.ndarray, cfg: DetectorConfig) -> torch.Tensor:
    return torch.from_numpy(pillar_features(points, cfg))


def _to_ground(points: np.ndarray, boxes: np.ndarray, cfg: DetectorConfig):
    """Points and boxes shifted so that the estimated ground is at z = 0 (``cfg.ground_align``)."""
    g = ground_level(points, cfg)
    if g == 0.0:
        return points, boxes
    p = np.array(points, np.float32, copy=True)
    b = np.array(boxes, np.float64, copy=True)
    p[:, 2] -= g
    b[:, 2] -= g
    return p, b


def _jitter_gt(boxes: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    pick = boxes[rng.integers(0, boxes.shape[0], n)]
    noise = rng.normal(size=(n, 7)) * _JITTER
    out = pick.copy()
    out[:, :3] += noise[:, :3]
    out[:, 3:6] *= np.exp(noise[:, 3:6])
    out[:, 6] += noise[:, 6]
    return out


def _roi_targets(rois: np.ndarray, gt: np.ndarray, cfg: DetectorConfig):
    """Per RoI: assigned GT row (-1 none), foreground flag, residual target (R, 7), quality target (R,)."""
    r = rois.shape[0]
    if gt.shape[0] == 0:
        return np.full(r, -1), np.zeros(r, bool), np.zeros((r, 7)), np.zeros(r)
    bev = simfuse.iou_bev(rois, gt)
    assign = np.argmax(bev, 1)
    best = bev[np.arange(r), assign]
    fg = best >= cfg.fg_iou
    i3 = simfuse.iou_3d(rois, gt)[np.arange(r), assign]
    quality = np.clip((i3 - 0.25) / 0.5, 0.0, 1.0)
    res = encode_residual(rois, gt[assign])
    return np.where(fg, assign, -1), fg, res, quality


def _step(model: BEVDetector, batch: List[Sample], rng: np.random.Generator, rotation: float,
          augment_sample=None) -> Dict[str, torch.Tensor]:
    cfg = model.cfg
    pts_l, box_l, w_l, grids = [], [], [], []
    ign_l = []
    for s in batch:
        p, b = load_points(s), s.boxes
        if augment_sample is not None:
            p, b = augment_sample(p, b, rng)
        p, b = _to_ground(p, b, cfg)
        p, b = augment(p, b, rng, rotation)
        pts_l.append(p)
        box_l.append(b)
        w_l.append(np.asarray(s.weights, np.float64))
        ign_l.append(None if s.ignored is None else np.asarray(s.ignored, bool))
        grids.append(_grid(p, cfg))
    tg = [heatmap_targets(b, cfg, ig) for b, ig in zip(box_l, ign_l)]
    bsz = len(batch)
    g_max = max(1, max(b.shape[0] for b in box_l))
    index = np.zeros((bsz, g_max), np.int64)
    reg = np.zeros((bsz, g_max, REG_DIM), np.float32)
    valid = np.zeros((bsz, g_max), bool)
    obj_w = np.zeros((bsz, g_max))
    for i, t in enumerate(tg):
        m = t.index.shape[0]
        index[i, :m], reg[i, :m], valid[i, :m], obj_w[i, :m] = t.index, t.reg, t.valid, w_l[i]
    heat_l, code, feat = model(torch.stack(grids))
    l_heat = focal_loss(heat_l.squeeze(1), torch.from_numpy(np.stack([t.heat for t in tg])),
                        torch.from_numpy(np.stack([t.care for t in tg])))
    flat = code.view(bsz, REG_DIM, -1)
    pred = torch.gather(flat, 2, torch.from_numpy(index)[:, None, :].expand(bsz, REG_DIM, g_max)).permute(0, 2, 1)
    l1 = (pred - torch.from_numpy(reg)).abs()
    slot_w = simfuse.unit_weights(torch.from_numpy(obj_w), torch.arange(g_max).expand(bsz, g_max),
                                  torch.from_numpy(valid))
    l_rpn = simfuse.weighted_loss(l1, slot_w)
    out = {"heat": l_heat, "rpn": l_rpn}
    if cfg.second_stage:
        props, _ = decode_dense(heat_l.detach(), code.detach(), cfg, cfg.rois_train)
        rois_l, bidx, rp_l, rm_l, assign_l, fg_l, res_l, q_l = [], [], [], [], [], [], [], []
        n_tot = cfg.rois_train + cfg.gt_rois
        for i in range(bsz):
            # the second stage sees positive boxes only: ST3D samples RoIs by class
            # (SAMPLE_ROI_BY_EACH_CLASS) and an ignored box's class is negative, so RoIs on it are
            # background there (docs/decisions.md D-14.1)
            pos_idx = np.arange(box_l[i].shape[0]) if ign_l[i] is None else np.nonzero(~ign_l[i])[0]
            gt = box_l[i][pos_idx]
            extra = _jitter_gt(gt, cfg.gt_rois, rng) if gt.shape[0] else props[i, :cfg.gt_rois]
            rois = sanitize(np.concatenate([props[i], extra])[:n_tot])
            a, fg, res, q = _roi_targets(rois, gt, cfg)
            a = np.where(a >= 0, pos_idx[np.maximum(a, 0)] if pos_idx.size else -1, -1)  # rows of box_l[i]
            rp, rm = crop_roi_points(pts_l[i], rois, cfg, rng)
            rois_l.append(rois), bidx.append(np.full(rois.shape[0], i)), rp_l.append(rp), rm_l.append(rm)
            assign_l.append(a), fg_l.append(fg), res_l.append(res), q_l.append(q)
        rois = np.concatenate(rois_l)
        res_p, q_p = model.roi_forward(feat, torch.from_numpy(np.concatenate(bidx)), torch.from_numpy(rois.astype(np.float32)),
                                       torch.from_numpy(np.concatenate(rp_l)), torch.from_numpy(np.concatenate(rm_l)))
        roi_w = simfuse.unit_weights(torch.from_numpy(obj_w), torch.from_numpy(np.stack(assign_l)),
                                     torch.from_numpy(np.stack(fg_l)))
        res_t = torch.from_numpy(np.concatenate(res_l).astype(np.float32))
        l_rcnn = simfuse.weighted_loss((res_p - res_t).abs().view(bsz, n_tot, 7), roi_w)
        l_q = F.binary_cross_entropy_with_logits(q_p, torch.from_numpy(np.concatenate(q_l).astype(np.float32)))
        out.update(rcnn=l_rcnn, quality=l_q)
    else:
        out.update(rcnn=torch.zeros(()), quality=torch.zeros(()))
    out["loss"] = l_heat + RPN_WEIGHT * l_rpn + RCNN_WEIGHT * out["rcnn"] + QUALITY_WEIGHT * out["quality"]
    return out


def train_epochs(model: BEVDetector, samples_for_epoch, epochs: Sequence[int], *, lr: float, run: RunConfig,
                 rng: np.random.Generator, total_epochs: Optional[int] = None, log=None,
                 on_epoch_end=None, augment_sample=None) -> List[EpochStats]:
    """Train ``model`` for the given epochs (AdamW, cosine decay from ``lr`` to ``lr / 10`` over
    ``total_epochs``). ``samples_for_epoch(epoch) -> list[Sample]`` lets the caller refresh the
    pseudo labels between epochs. ``on_epoch_end(epoch, model)``, when given, is called after every
    epoch with the model in train mode (the held-out source evaluation of the convergence curve;
    whatever it changes it must restore). ``augment_sample(points, boxes, rng) -> (points, boxes)``,
    when given, is applied to every loaded scan before the global augmentation (ROS, D-22.12).
    Returns one :class:`EpochStats` per epoch."""
    total = total_epochs or len(epochs)
    opt = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=run.weight_decay)
    stats: List[EpochStats] = []
    steps_done = 0
    for e in epochs:
        samples = samples_for_epoch(e)
        n_steps = math.ceil(len(samples) / run.batch_size)
        order = rng.permutation(len(samples))
        model.train()
        t0 = time.perf_counter()
        acc = {k: 0.0 for k in ("loss", "heat", "rpn", "rcnn", "quality")}
        for s in range(n_steps):
            frac = (e + s / n_steps) / total
            for g in opt.param_groups:
                g["lr"] = lr * (0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * min(frac, 1.0))))
            batch = [samples[i] for i in order[s * run.batch_size:(s + 1) * run.batch_size]]
            out = _step(model, batch, rng, run.rotation, augment_sample)
            opt.zero_grad(set_to_none=True)
            out["loss"].backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), 10.0)
            opt.step()
            for k in acc:
                acc[k] += float(out[k].detach()) / n_steps
            steps_done += 1
        st = EpochStats(e, acc["loss"], acc["heat"], acc["rpn"], acc["rcnn"], acc["quality"], time.perf_counter() - t0)
        stats.append(st)
        if log:
            log(f"    epoch {e}: loss {st.loss:.3f} (heat {st.heat:.3f} rpn {st.rpn:.3f} rcnn {st.rcnn:.3f} "
                f"q {st.quality:.3f}) {st.seconds:.1f}s")
        if on_epoch_end is not None:
            on_epoch_end(e, model)
            model.train()
    return stats


def predict(model: BEVDetector, point_sets: Sequence[np.ndarray], *, score_threshold: float,
            batch_size: int = 8) -> List[Detections]:
    """Detections on raw scans, in the scans' frame (no augmentation; second-stage point sampling
    seeded with 0, so the same model gives the same output)."""
    rng = np.random.default_rng(0)
    out: List[Detections] = []
    for i in range(0, len(point_sets), batch_size):
        ground = [ground_level(p, model.cfg) for p in point_sets[i:i + batch_size]]
        chunk = [_to_ground(p, np.zeros((0, 7)), model.cfg)[0] for p in point_sets[i:i + batch_size]]
        grids = torch.stack([_grid(p, model.cfg) for p in chunk])
        for d, g in zip(detect(model, grids, chunk, rng, score_threshold), ground):
            b = d.boxes.copy()
            b[:, 2] += g
            out.append(Detections(b, d.scores, d.labels))
    return out


def evaluate(dets: Sequence[Detections], scenes: Sequence, *, recall_score_threshold: float,
             ap_options: Optional[Dict] = None) -> Dict:
    """AP_BEV / AP_3D at 0.7 and 0.5 (percent, ``simfuse.metrics.average_precision`` with its
    default protocol — the official KITTI one since issue 13 — or ``ap_options`` passed through,
    e.g. ``{"protocol": "exact"}``, the protocol of issue 7's tables) and recall by GT point
    support (3D IoU 0.5 and 0.7) of detections against the scenes' ground truth. The scenes
    themselves are passed as ground truth, so any attribute a protocol reads from a Scene reaches
    it."""
    preds = [(d.boxes, d.scores, d.labels) for d in dets]
    ap = average_precision(preds, list(scenes), iou_thresholds=(0.7, 0.5), kinds=("bev", "3d"), classes=[1],
                           **(ap_options or {}))
    out: Dict = {"ap": {f"{k}@{t:g}": ap.get(1, k, t) for k in ("bev", "3d") for t in (0.7, 0.5)},
                 "n_gt": int(ap.n_gt[1]), "n_pred": int(ap.n_pred[1]), "ap_protocol": ap.protocol}
    for t in (0.5, 0.7):
        r = recall_by_support(preds, [(s.boxes, s.labels) for s in scenes], [s.num_points for s in scenes], iou_threshold=t, kind="3d",
                              score_threshold=recall_score_threshold)
        out[f"recall@{t:g}"] = r.as_dict()
    return out
