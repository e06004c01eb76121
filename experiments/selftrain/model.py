"""A small two-stage BEV detector in plain torch, sized for two CPU cores.

Architecture (defaults of :class:`~experiments.selftrain.config.DetectorConfig`):

1. **Pillar encoder** (:func:`~experiments.selftrain.data.pillar_features`): 144 x 144 pillars of
   0.4 m over +-28.8 m, 7 hand-made features per pillar (no learned point net: the cheapest
   encoder that still sees height, density and intensity).
2. **2D backbone**: conv3x3(7->w) @144, conv3x3 s2 (w->2w) + conv3x3 @72, conv3x3 s2 (2w->2w) +
   conv3x3 @36, deconv x2 back to 72, concatenation with the 72-grid features, conv3x3 (4w->2w).
   BatchNorm + ReLU after every conv. Receptive field ~ 13 m, more than a car.
3. **Dense head** (CenterPoint): at 0.8 m cells, a heat map (1 class, focal loss on Gaussian
   targets) and an 8-channel box code at the object-centre slot — offset (2), z, log size (3),
   sin/cos of 2 yaw (yaw modulo pi: IoU cannot tell a half turn) — with L1 loss. These regression losses are the **"RPN localisation"** branch that
   CMLR weights (method.md §4: one unit per heat-map target, the weight of its object).
4. **Second stage** ("R-CNN"): for each top-K proposal, up to 48 points inside the box enlarged by
   0.4 m, in box-local coordinates (x, y, z rotated by -yaw about the box centre; also divided by
   the half-size), through a PointNet (8 -> 32 -> 64, max-pool), concatenated with the BEV
   feature at the box centre and the log box size, -> a 7-dof residual (Voxel R-CNN-style encoding)
   and an IoU-quality logit. The residual L1 loss over foreground RoIs is the **"R-CNN
   regression"** branch that CMLR weights; the quality (BCE, all RoIs) is classification and is
   not weighted.
5. **Decode**: 3x3 max-pool peak picking, top-K, refine, score = sqrt(heat x quality), BEV NMS.

Parameters: ~0.2 M at ``width = 32``.
"""

from __future__ import annotations

import math
from typing import List, NamedTuple, Sequence, Tuple

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

import simfuse

from .config import DetectorConfig
from .data import N_FEATURES, REG_DIM

__all__ = ["BEVDetector", "focal_loss", "decode_dense", "encode_residual", "decode_residual", "crop_roi_points",
           "nms_bev", "Detections"]

_ROI_FEATS = 8


def _cbr(cin: int, cout: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride, 1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


class BEVDetector(nn.Module):
    """The detector of this module's docstring. ``forward(grid) -> (heat_logits, box_code, feat)``."""

    def __init__(self, cfg: DetectorConfig) -> None:
        super().__init__()
        self.cfg = cfg
        w = cfg.width
        self.stem = _cbr(N_FEATURES, w)
        self.down1 = nn.Sequential(_cbr(w, 2 * w, 2), _cbr(2 * w, 2 * w))
        self.down2 = nn.Sequential(_cbr(2 * w, 2 * w, 2), _cbr(2 * w, 2 * w))
        self.up2 = nn.Sequential(nn.ConvTranspose2d(2 * w, 2 * w, 2, 2, bias=False), nn.BatchNorm2d(2 * w),
                                 nn.ReLU(inplace=True))
        self.fuse = _cbr(4 * w, 2 * w)
        if cfg.head_stride != 2:
            raise ValueError("BEVDetector: only head_stride = 2 is implemented")
        self.heat = nn.Conv2d(2 * w, 1, 1)
        self.reg = nn.Conv2d(2 * w, REG_DIM, 1)
        nn.init.constant_(self.heat.bias, -2.19)  # CenterPoint's prior: sigmoid = 0.1
        c = 2 * w
        self.roi_point = nn.Sequential(nn.Linear(_ROI_FEATS, 32), nn.ReLU(inplace=True), nn.Linear(32, 64),
                                       nn.ReLU(inplace=True))
        self.roi_head = nn.Sequential(nn.Linear(64 + c + 3, 64), nn.ReLU(inplace=True), nn.Linear(64, 64),
                                      nn.ReLU(inplace=True))
        self.roi_reg = nn.Linear(64, 7)
        self.roi_quality = nn.Linear(64, 1)
        nn.init.zeros_(self.roi_reg.weight)
        nn.init.zeros_(self.roi_reg.bias)

    def forward(self, grid: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """grid: (B, 7, H, W) -> heat logits (B, 1, H/2, W/2), box code (B, 8, H/2, W/2), features (B, 2w, H/2, W/2)."""
        x1 = self.down1(self.stem(grid))
        x2 = self.up2(self.down2(x1))
        f = self.fuse(torch.cat([x1, x2], 1))
        return self.heat(f), self.reg(f), f

    def roi_forward(self, feat: torch.Tensor, batch_index: torch.Tensor, rois: torch.Tensor,
                    roi_points: torch.Tensor, roi_mask: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
        """Second stage on R RoIs.

        feat: (B, C, h, w) dense features; batch_index: (R,) long; rois: (R, 7) float32 boxes;
        roi_points: (R, P, 8) float32 local point features; roi_mask: (R, P) bool (real points)
        returns residual (R, 7) and quality logit (R,).
        """
        r = rois.shape[0]
        if r == 0:
            return feat.new_zeros((0, 7)), feat.new_zeros((0,))
        g = self.cfg.grid_range
        # BEV feature at the RoI centre (bilinear); grid_sample coords in [-1, 1], x -> width
        uv = (rois[:, :2] / g).clamp(-1, 1)
        samp = feat.new_zeros((r, feat.shape[1]))
        for b in torch.unique(batch_index).tolist():
            sel = batch_index == b
            g_b = F.grid_sample(feat[b:b + 1], uv[sel].view(1, 1, -1, 2), align_corners=False)  # (1, C, 1, R_b)
            samp = samp.index_put((sel.nonzero().squeeze(1),), g_b[0, :, 0].t())
        pf = self.roi_point(roi_points)
        pf = torch.where(roi_mask[..., None], pf, torch.zeros_like(pf)).amax(1)
        h = self.roi_head(torch.cat([pf, samp, torch.log(rois[:, 3:6].clamp(min=1e-2))], 1))
        return self.roi_reg(h), self.roi_quality(h).squeeze(1)


# ---------------------------------------------------------------------------------------------
def focal_loss(logits: torch.Tensor, target: torch.Tensor, care: torch.Tensor = None) -> torch.Tensor:
    """CenterNet's penalty-reduced focal loss (alpha 2, beta 4), normalised by the number of peaks.

    care: optional tensor of ``target``'s shape, 1 where the loss counts and 0 in ignored regions
    (ST3D's ignore band, data.heatmap_targets)."""
    p = torch.sigmoid(logits).clamp(1e-4, 1 - 1e-4)
    pos = target.eq(1).float()
    neg = 1.0 - pos
    if care is not None:
        pos, neg = pos * care, neg * care
    pos_loss = torch.log(p) * (1 - p) ** 2 * pos
    neg_loss = torch.log(1 - p) * p ** 2 * (1 - target) ** 4 * neg
    n = pos.sum()
    return -(pos_loss.sum() + neg_loss.sum()) / torch.clamp(n, min=1.0)


def decode_dense(heat_logits: torch.Tensor, code: torch.Tensor, cfg: DetectorConfig, k: int) -> Tuple[np.ndarray, np.ndarray]:
    """Top-``k`` heat-map peaks (3x3 max-pool) of each scan -> boxes (B, k, 7) float64, scores (B, k)."""
    with torch.no_grad():
        heat = torch.sigmoid(heat_logits)
        peak = heat == F.max_pool2d(heat, 3, 1, 1)
        heat = heat * peak
        b, _, h, w = heat.shape
        k = min(k, h * w)
        scores, idx = heat.view(b, -1).topk(k, dim=1)
        iy, ix = idx // w, idx % w
        c = code.view(b, REG_DIM, -1)
        g = torch.gather(c, 2, idx[:, None, :].expand(b, REG_DIM, k))
        hc = cfg.head_cell
        x = (ix.float() + g[:, 0]) * hc - cfg.grid_range
        y = (iy.float() + g[:, 1]) * hc - cfg.grid_range
        dims = torch.exp(g[:, 3:6].clamp(-3, 3))
        yaw = torch.atan2(g[:, 6], g[:, 7]) / 2  # yaw modulo pi (data.REG_DIM)
        boxes = torch.stack([x, y, g[:, 2], dims[:, 0], dims[:, 1], dims[:, 2], yaw], 2)
    return boxes.double().numpy(), scores.double().numpy()


def _wrap(a):
    return (a + math.pi) % (2 * math.pi) - math.pi


def _wrap_half(a):
    """Angle modulo pi, in [-pi/2, pi/2): boxes are equal under a half turn."""
    return (a + math.pi / 2) % math.pi - math.pi / 2


def encode_residual(rois: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """Voxel R-CNN-style residual of GT boxes w.r.t. RoIs (both (R, 7)): centre offset in the RoI
    frame / RoI BEV diagonal, dz / RoI height, log size ratios, yaw difference modulo pi in [-pi/2, pi/2)."""
    diag = np.hypot(rois[:, 3], rois[:, 4])
    d = gt[:, :2] - rois[:, :2]
    c, s = np.cos(-rois[:, 6]), np.sin(-rois[:, 6])
    lx, ly = c * d[:, 0] - s * d[:, 1], s * d[:, 0] + c * d[:, 1]
    return np.stack([lx / diag, ly / diag, (gt[:, 2] - rois[:, 2]) / rois[:, 5], np.log(gt[:, 3] / rois[:, 3]),
                     np.log(gt[:, 4] / rois[:, 4]), np.log(gt[:, 5] / rois[:, 5]), _wrap_half(gt[:, 6] - rois[:, 6])], 1)


def decode_residual(rois: np.ndarray, res: np.ndarray) -> np.ndarray:
    """Inverse of :func:`encode_residual`."""
    diag = np.hypot(rois[:, 3], rois[:, 4])
    c, s = np.cos(rois[:, 6]), np.sin(rois[:, 6])
    lx, ly = res[:, 0] * diag, res[:, 1] * diag
    out = np.array(rois, np.float64, copy=True)
    out[:, 0] += c * lx - s * ly
    out[:, 1] += s * lx + c * ly
    out[:, 2] += res[:, 2] * rois[:, 5]
    out[:, 3:6] = rois[:, 3:6] * np.exp(np.clip(res[:, 3:6], -2, 2))
    out[:, 6] = _wrap(rois[:, 6] + res[:, 6])
    return out


def crop_roi_points(points: np.ndarray, rois: np.ndarray, cfg: DetectorConfig,
                    rng: np.random.Generator) -> Tuple[np.ndarray, np.ndarray]:
    """Local point features of each RoI: (R, P, 8) float32 and a (R, P) bool mask of real points.

    Features: local xyz (m), local xyz / (half size + margin), intensity, inside-the-unenlarged-box flag.
    """
    r, p = rois.shape[0], cfg.roi_points
    out = np.zeros((r, p, _ROI_FEATS), np.float32)
    mask = np.zeros((r, p), bool)
    if r == 0:
        return out, mask
    big = np.array(rois, np.float64, copy=True)
    big[:, 3:6] = np.maximum(big[:, 3:6], 0.1) + 2 * cfg.roi_enlarge
    inside = simfuse.points_in_boxes_mask(points, big)
    for i in range(r):
        idx = np.nonzero(inside[i])[0]
        if idx.size == 0:
            continue
        sel = idx[rng.choice(idx.size, p, replace=idx.size < p)]
        q = points[sel]
        d = q[:, :3].astype(np.float64) - rois[i, :3]
        c, s = math.cos(-rois[i, 6]), math.sin(-rois[i, 6])
        loc = np.stack([c * d[:, 0] - s * d[:, 1], s * d[:, 0] + c * d[:, 1], d[:, 2]], 1)
        half = np.maximum(rois[i, 3:6], 0.1) / 2
        out[i, :, 0:3] = loc
        out[i, :, 3:6] = loc / (half + cfg.roi_enlarge)
        out[i, :, 6] = q[:, 3]
        out[i, :, 7] = np.all(np.abs(loc) <= half, axis=1)
        mask[i] = True
    return out, mask


def nms_bev(boxes: np.ndarray, scores: np.ndarray, iou: float) -> np.ndarray:
    """Greedy BEV NMS (``simfuse.iou_bev``); returns kept indices in descending score order."""
    order = np.argsort(-scores, kind="stable")
    if order.size == 0:
        return order
    m = simfuse.iou_bev(boxes[order], boxes[order])
    keep: List[int] = []
    dead = np.zeros(order.size, bool)
    for i in range(order.size):
        if dead[i]:
            continue
        keep.append(i)
        dead |= m[i] > iou
    return order[np.asarray(keep, np.int64)]


class Detections(NamedTuple):
    """Per-scan detections: boxes (P, 7) float64, scores (P,) float64, labels (P,) int64 (all 1)."""

    boxes: np.ndarray
    scores: np.ndarray
    labels: np.ndarray


def sanitize(boxes: np.ndarray) -> np.ndarray:
    """Clamp degenerate sizes so every box is valid for the IoU code."""
    b = np.array(boxes, np.float64, copy=True)
    b[:, 3:6] = np.clip(b[:, 3:6], 0.1, 20.0)
    return b


def detect(model: BEVDetector, grids: torch.Tensor, points: Sequence[np.ndarray], rng: np.random.Generator,
           score_threshold: float) -> List[Detections]:
    """Inference on a batch: dense decode, second-stage refinement (if enabled), NMS."""
    cfg = model.cfg
    model.eval()
    out: List[Detections] = []
    with torch.no_grad():
        heat, code, feat = model(grids)
        boxes, scores = decode_dense(heat, code, cfg, cfg.rois_test)
        for b in range(grids.shape[0]):
            bx, sc = sanitize(boxes[b]), scores[b]
            if cfg.second_stage:
                pts, msk = crop_roi_points(points[b], bx, cfg, rng)
                res, q = model.roi_forward(feat, torch.full((bx.shape[0],), b, dtype=torch.long),
                                           torch.from_numpy(bx.astype(np.float32)), torch.from_numpy(pts),
                                           torch.from_numpy(msk))
                bx = sanitize(decode_residual(bx, res.double().numpy()))
                sc = np.sqrt(sc * torch.sigmoid(q).double().numpy())
            ok = sc >= score_threshold
            bx, sc = bx[ok], sc[ok]
            keep = nms_bev(bx, sc, cfg.nms_iou)
            out.append(Detections(bx[keep], sc[keep], np.ones(keep.size, np.int64)))
    return out
