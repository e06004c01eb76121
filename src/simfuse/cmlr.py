"""CMLR: confidence-guided localisation reweighting (docs/method.md §4, paper §III-D).

- :func:`cmlr_weights` — per-object weights from pseudo-label scores:
  ``w~ = max(s**gamma, omega_min)``, ``w = beta * w~ + (1 - beta)``; simulated replacements and
  source objects get ``w = 1``.
- :func:`weighted_loss` — ``sum_i w_i L_i / max(1, sum_i w_i)`` over the units a detector already
  averages over (positive anchors, foreground RoIs, heat-map targets).
- :func:`unit_weights` — per-object weights mapped onto those units through the detector's
  matched-object index (0 for negatives and ignored units).
- :class:`CMLRConfig` — the three parameters as a frozen, validated record.

With every weight 1, ``weighted_loss(L, unit_weights(ones, assigned, positive))`` equals the
detector's usual ``sum(L * positive) / max(1, #positive)`` (tests/test_cmlr.py). Classification
losses are never reweighted (docs/method.md §4).

Every function here is "numpy in -> numpy out, torch in -> torch out on the same device"; torch is
imported only when a tensor is passed. :func:`weighted_loss` is autograd-safe.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from ._validation import check_fraction, check_positive, is_torch_tensor, to_numpy

__all__ = ["CMLRConfig", "cmlr_weights", "weighted_loss", "unit_weights",
           "DEFAULT_GAMMA", "DEFAULT_OMEGA_MIN", "DEFAULT_BETA"]

DEFAULT_GAMMA = 1.0
"""Score exponent: the weight follows the score linearly. The paper gives no value; kept after
the self-training sweep of docs/decisions.md D-14.8 (docs/method.md §4)."""
DEFAULT_OMEGA_MIN = 0.1
"""Weight floor before blending: binds only for scores below 0.1, so low-score rows kept by a low
score threshold never lose all localisation supervision (docs/decisions.md D7, D-14.8)."""
DEFAULT_BETA = 0.5
"""Blend with unit weight, halfway: weights lie in ``[0.55, 1]``, since teacher scores are only
moderately related to box quality (docs/decisions.md D7, D-14.8)."""


def _check_params(gamma: Any, omega_min: Any, beta: Any) -> tuple:
    return (check_positive(gamma, "gamma"), check_fraction(omega_min, "omega_min"), check_fraction(beta, "beta"))


@dataclass(frozen=True)
class CMLRConfig:
    """Parameters of :func:`cmlr_weights` (docs/method.md §4). Frozen; validated on construction.

    >>> cfg = CMLRConfig(beta=1.0)
    >>> cfg.gamma, cfg.omega_min, cfg.weights([0.05, 0.8]).tolist()
    (1.0, 0.1, [0.1, 0.8])
    """

    gamma: float = DEFAULT_GAMMA
    """Score exponent, ``> 0``. Default measured, see :data:`DEFAULT_GAMMA`."""
    omega_min: float = DEFAULT_OMEGA_MIN
    """Weight floor before blending, in ``[0, 1]``. Default measured, see :data:`DEFAULT_OMEGA_MIN`."""
    beta: float = DEFAULT_BETA
    """Blend with unit weight, in ``[0, 1]`` (0 switches CMLR off). Default measured, see
    :data:`DEFAULT_BETA`."""

    def __post_init__(self) -> None:
        g, o, b = _check_params(self.gamma, self.omega_min, self.beta)
        object.__setattr__(self, "gamma", g)
        object.__setattr__(self, "omega_min", o)
        object.__setattr__(self, "beta", b)

    def weights(self, scores: Any, *, simulated: Any = None) -> Any:
        """:func:`cmlr_weights` with these parameters."""
        return cmlr_weights(scores, simulated=simulated, gamma=self.gamma, omega_min=self.omega_min, beta=self.beta)


# ---------------------------------------------------------------------------------------------
def cmlr_weights(scores: Any, *, simulated: Any = None, gamma: float = DEFAULT_GAMMA,
                 omega_min: float = DEFAULT_OMEGA_MIN, beta: float = DEFAULT_BETA) -> Any:
    """Per-object localisation weights from pseudo-label scores (docs/method.md §4).

    scores: (...) float — pseudo-label scores in [0, 1] (any shape, e.g. (M,) or padded (B, G))
    simulated: optional (...) bool, same shape — objects whose weight is 1: simulated
        replacements (their score is reset to 1.0) and source-domain ground truth
    gamma: > 0; omega_min: in [0, 1]; beta: in [0, 1] (defaults: docs/decisions.md D7, D-14.8; see the
        module constants)

    returns weights of ``scores``' shape in ``[1 - beta + beta * omega_min, 1]``: float64 numpy
    for numpy input; for a tensor, a tensor of its floating dtype (float32 for integer tensors) on
    its device, detached (weights are constants of the loss).
    Raises ``ValueError`` for scores outside [0, 1] or NaN, a ``simulated`` of another shape, or
    a parameter out of range.

    >>> import numpy as np
    >>> cmlr_weights(np.array([0.0, 0.5, 1.0, 0.2]), simulated=np.array([False, False, False, True])).tolist()
    [0.55, 0.75, 1.0, 1.0]
    >>> import torch
    >>> cmlr_weights(torch.tensor([0.5]), beta=1.0, gamma=2.0)
    tensor([0.2500])
    """
    g, o, b = _check_params(gamma, omega_min, beta)
    if is_torch_tensor(scores):
        import torch

        s = scores.detach()
        if not torch.is_floating_point(s):
            s = s.to(torch.float32)
        if s.numel():
            if bool(torch.isnan(s).any()):
                raise ValueError(f"scores: expected values in [0, 1], got {int(torch.isnan(s).sum())} NaN entries")
            lo, hi = float(s.min()), float(s.max())
            if lo < 0.0 or hi > 1.0:
                raise ValueError(f"scores: expected values in [0, 1], got range [{lo:.6g}, {hi:.6g}]")
        w = b * torch.clamp(s ** g, min=o) + (1.0 - b)
        if simulated is not None:
            sim = simulated if is_torch_tensor(simulated) else torch.as_tensor(np.asarray(simulated))
            if tuple(sim.shape) != tuple(s.shape):
                raise ValueError(f"simulated: expected shape {tuple(s.shape)} like scores, got {tuple(sim.shape)}")
            w = torch.where(sim.to(device=w.device, dtype=torch.bool), torch.ones_like(w), w)
        return w
    arr, _ = to_numpy(scores, "scores")
    if arr.dtype == object or not (np.issubdtype(arr.dtype, np.number) or arr.dtype == np.bool_):
        raise TypeError(f"scores: expected a numeric array, got dtype {arr.dtype}")
    s = np.array(arr, dtype=np.float64)
    if s.size:
        if np.isnan(s).any():
            raise ValueError(f"scores: expected values in [0, 1], got {int(np.isnan(s).sum())} NaN entries")
        if s.min() < 0.0 or s.max() > 1.0:
            raise ValueError(f"scores: expected values in [0, 1], got range [{s.min():.6g}, {s.max():.6g}]")
    w = b * np.maximum(s ** g, o) + (1.0 - b)
    if simulated is not None:
        sim, _ = to_numpy(simulated, "simulated")
        if sim.shape != s.shape:
            raise ValueError(f"simulated: expected shape {s.shape} like scores, got {sim.shape}")
        w = np.where(sim.astype(bool), 1.0, w)
    return w


# ---------------------------------------------------------------------------------------------
def _check_weight_shape(w_shape: tuple, l_shape: tuple) -> None:
    if len(w_shape) == 0 or len(w_shape) > len(l_shape) or tuple(l_shape[:len(w_shape)]) != tuple(w_shape):
        raise ValueError(f"weights: expected shape {tuple(l_shape[:max(1, len(w_shape))])} (the leading dimensions "
                         f"of losses {tuple(l_shape)}), got {tuple(w_shape)}")


def weighted_loss(losses: Any, weights: Any, *, validate: bool = True) -> Any:
    """``sum_i w_i L_i / max(1, sum_i w_i)`` (docs/method.md §4).

    losses: (U,) or (U, C) float — per-unit losses (C e.g. box-code components); any shape whose
        leading dimensions are ``weights``' shape, e.g. (B, U, C) with (B, U) weights
    weights: (U,) float >= 0 — per-unit weights (:func:`unit_weights`), broadcast over the
        trailing loss dimensions; the normaliser is ``sum_i w_i`` over units, not over C
    validate: check that the weights are finite and >= 0 (one device sync for tensors)

    returns a scalar: a 0-d torch tensor (differentiable in ``losses``) for tensor losses
    (numpy weights are moved to their device), a numpy float64 scalar otherwise. Units with
    weight 0 contribute exactly 0 even if their loss is inf/NaN, and zero total weight gives 0
    with a zero (not NaN) gradient.

    >>> import numpy as np
    >>> float(weighted_loss(np.array([1.0, 3.0, np.inf]), np.array([1.0, 0.5, 0.0])))  # (1 + 1.5) / 1.5
    1.6666666666666667
    >>> import torch
    >>> L = torch.tensor([[1.0, 2.0], [3.0, 4.0]], requires_grad=True)  # (U, C)
    >>> loss = weighted_loss(L, torch.tensor([1.0, 1.0]))
    >>> loss.item(), loss.requires_grad
    (5.0, True)
    """
    if is_torch_tensor(losses):
        import torch

        w = weights if is_torch_tensor(weights) else torch.as_tensor(np.asarray(weights))
        _check_weight_shape(tuple(w.shape), tuple(losses.shape))
        w = w.to(device=losses.device, dtype=losses.dtype if torch.is_floating_point(losses) else torch.float32)
        if validate and w.numel():
            if not bool(torch.isfinite(w).all()) or float(w.min()) < 0:
                raise ValueError("weights: expected finite values >= 0")
        wb = w.reshape(tuple(w.shape) + (1,) * (losses.dim() - w.dim()))
        num = torch.where(wb > 0, losses * wb, torch.zeros_like(losses)).sum()
        return num / torch.clamp(w.sum(), min=1.0)
    la, _ = to_numpy(losses, "losses")
    wa, _ = to_numpy(weights, "weights")
    if la.dtype == object or not np.issubdtype(la.dtype, np.number):
        raise TypeError(f"losses: expected a numeric array, got dtype {la.dtype}")
    _check_weight_shape(wa.shape, la.shape)
    wa = np.asarray(wa, np.float64)
    if validate and wa.size and (not np.all(np.isfinite(wa)) or wa.min() < 0):
        raise ValueError("weights: expected finite values >= 0")
    wb = wa.reshape(wa.shape + (1,) * (la.ndim - wa.ndim))
    with np.errstate(invalid="ignore"):
        num = np.where(wb > 0, la.astype(np.float64) * wb, 0.0).sum()
    return np.float64(num / max(1.0, float(wa.sum())))


# ---------------------------------------------------------------------------------------------
def unit_weights(object_weights: Any, assigned_gt: Any, positive: Any) -> Any:
    """Map per-object weights onto detector units (anchors / RoIs / heat-map slots).

    object_weights: (G,) float — one weight per ground-truth row; or (B, G_max) per sample, zero
        padded like OpenPCDet's collated ``gt_boxes`` (B, G_max, 8)
    assigned_gt: (U,) int — the object row each unit is matched to (OpenPCDet's
        ``anchor_to_gt_argmax`` / ``gt_assignment``); any value (e.g. -1) where not positive;
        (B, U) in the batched form, indices into that sample's row of ``object_weights``
    positive: (U,) bool — units that are regressed (positive anchors, foreground RoIs, valid
        heat-map slots); (B, U) in the batched form

    returns (U,) / (B, U) weights: ``object_weights[assigned_gt]`` where positive, 0 elsewhere
    (negatives and ignored units). Type follows ``object_weights`` (tensor: same device).
    Raises ``ValueError`` for shape mismatches or a positive unit assigned outside ``[0, G)``.

    >>> import numpy as np
    >>> w = np.array([0.6, 0.9])  # two pseudo objects
    >>> unit_weights(w, np.array([1, -1, 0, 1]), np.array([True, False, True, False])).tolist()
    [0.9, 0.0, 0.6, 0.0]
    """
    if is_torch_tensor(object_weights):
        import torch

        w = object_weights
        idx = assigned_gt if is_torch_tensor(assigned_gt) else torch.as_tensor(np.asarray(assigned_gt))
        pos = positive if is_torch_tensor(positive) else torch.as_tensor(np.asarray(positive))
        _check_unit_shapes(tuple(w.shape), tuple(idx.shape), tuple(pos.shape))
        idx = idx.to(device=w.device, dtype=torch.long)
        pos = pos.to(device=w.device, dtype=torch.bool)
        g = w.shape[-1]
        if pos.any():
            bad = pos & ((idx < 0) | (idx >= g))
            if bool(bad.any()):
                raise ValueError(f"assigned_gt: positive units must be assigned to rows in [0, {g}), got "
                                 f"{idx[bad][:5].tolist()}")
        safe = torch.where(pos, idx, torch.zeros_like(idx)).clamp(0, max(g - 1, 0))
        if g == 0:
            return torch.zeros(pos.shape, dtype=w.dtype if torch.is_floating_point(w) else torch.float32,
                               device=w.device)
        vals = torch.gather(w, w.dim() - 1, safe) if w.dim() == 2 else w[safe]
        return torch.where(pos, vals, torch.zeros_like(vals))
    w, _ = to_numpy(object_weights, "object_weights")
    idx, _ = to_numpy(assigned_gt, "assigned_gt")
    pos, _ = to_numpy(positive, "positive")
    _check_unit_shapes(w.shape, idx.shape, pos.shape)
    if idx.size and not np.issubdtype(idx.dtype, np.integer):
        raise TypeError(f"assigned_gt: expected an integer array, got dtype {idx.dtype}")
    w = np.asarray(w, np.float64)
    pos = pos.astype(bool)
    idx = idx.astype(np.int64)
    g = w.shape[-1]
    bad = pos & ((idx < 0) | (idx >= g))
    if bad.any():
        raise ValueError(f"assigned_gt: positive units must be assigned to rows in [0, {g}), got {idx[bad][:5].tolist()}")
    safe = np.where(pos, idx, 0)
    if g == 0:
        return np.zeros(pos.shape)
    vals = np.take_along_axis(w, safe, axis=-1) if w.ndim == 2 else w[safe]
    return np.where(pos, vals, 0.0)


def _check_unit_shapes(w: tuple, idx: tuple, pos: tuple) -> None:
    if len(w) not in (1, 2):
        raise ValueError(f"object_weights: expected shape (G,) or (B, G), got {tuple(w)}")
    if len(idx) != len(w):
        raise ValueError(f"assigned_gt: expected shape {'(U,)' if len(w) == 1 else '(B, U)'} to match object_weights "
                         f"{tuple(w)}, got {tuple(idx)}")
    if len(w) == 2 and idx[0] != w[0]:
        raise ValueError(f"assigned_gt: expected shape ({w[0]}, U) (batch of object_weights {tuple(w)}), got {tuple(idx)}")
    if tuple(pos) != tuple(idx):
        raise ValueError(f"positive: expected shape {tuple(idx)} like assigned_gt, got {tuple(pos)}")
