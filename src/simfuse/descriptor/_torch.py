"""Chunked torch implementation of the Point-NN descriptor (docs/method.md §2.2); private.

Runs on the input tensor's device (CUDA included), a chunk of objects at a time, so that the
``(chunk, G, K, C)`` intermediates stay bounded. Same arithmetic choices as the numpy reference
(:mod:`simfuse.descriptor._naive`): float32; FPS and kNN on the float32 input coordinates with
``(dx*dx + dy*dy) + dz*dz`` (FPS: first maximum; kNN: stable sort, ties to the lowest index);
per-object unbiased std's; exact-erf GELU. ``concat(f^, f_ctr)`` and the interleaved PosE are never
built: features use the kernel's even/odd channel layout and the four (parity, half) blocks of
``w = (e + P) * P`` are weighed and pooled separately.

torch is imported lazily (only when this module is imported).
"""

from __future__ import annotations

import math

import torch

__all__ = ["encode_torch", "default_chunk"]


def default_chunk(device: "torch.device") -> int:
    """Objects per chunk: 32 on CPU (bandwidth-bound; chosen with benchmarks/bench_descriptor.py),
    256 on CUDA (about 1 GB of intermediates)."""
    return 256 if device.type == "cuda" else 32


def _pose_split(u: torch.Tensor, nf: int, alpha: float, beta: float):
    """PosE(u, 6F) split into its sin and cos channels: ``(..., 3) -> ((..., 3F), (..., 3F))``;
    entry ``m = c*F + i`` of each is spec channel ``2m`` (sin) / ``2m + 1`` (cos) (docs/method.md §2.2)."""
    i = torch.arange(nf, dtype=torch.float32, device=u.device)
    dim = torch.tensor(alpha, dtype=torch.float32, device=u.device) ** (i / nf)
    a = ((beta * u).unsqueeze(-1) / dim).reshape(u.shape[:-1] + (3 * nf,))  # (..., 3F)
    return torch.sin(a), torch.cos(a)


def _fps(x: torch.Tensor, n_samples: int) -> torch.Tensor:
    """Batched FPS, ``(B, n, 3) -> (B, n_samples) int64``: start 0, first maximum of the running
    float32 minimum of ``(dx*dx + dy*dy) + dz*dz`` (as :mod:`simfuse.sampling`)."""
    b, n, _ = x.shape
    out = torch.zeros((b, n_samples), dtype=torch.int64, device=x.device)
    xs, ys, zs = x[..., 0], x[..., 1], x[..., 2]
    min_d = torch.full((b, n), float("inf"), dtype=torch.float32, device=x.device)
    rows = torch.arange(b, device=x.device)
    last = torch.zeros(b, dtype=torch.int64, device=x.device)
    for s in range(1, n_samples):
        dx = xs - xs[rows, last].unsqueeze(1)
        dy = ys - ys[rows, last].unsqueeze(1)
        dz = zs - zs[rows, last].unsqueeze(1)
        d = dx * dx + dy * dy + dz * dz
        min_d = torch.minimum(min_d, d)
        last = torch.argmax(min_d, dim=1)  # first maximum
        out[:, s] = last
    return out


def _rows(t: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """``t: (B, n, C)``, ``idx: (B, ...)`` local row indices -> ``(B, ..., C)`` (index_select on
    the flattened rows, much faster than an expanded ``gather``)."""
    b, n, c = t.shape
    flat = (idx.reshape(b, -1) + n * torch.arange(b, device=idx.device).unsqueeze(1)).reshape(-1)
    return torch.index_select(t.reshape(b * n, c), 0, flat).reshape(idx.shape + (c,))


def _per_object_std(v: torch.Tensor) -> torch.Tensor:
    """Unbiased std over all entries of each object: ``(B, ...) -> (B, 1, 1, 1)``; float32
    sums (torch's cascade summation), combined in float64."""
    flat = v.reshape(v.shape[0], -1)
    cnt = flat.shape[1]
    s1 = flat.sum(dim=1, dtype=torch.float64) if v.device.type == "cuda" else flat.sum(dim=1).double()
    s2 = torch.linalg.vector_norm(flat, dim=1).double() ** 2
    var = ((s2 - s1 * s1 / cnt) / (cnt - 1)).clamp_min(0.0)
    return var.sqrt().to(torch.float32).reshape(-1, 1, 1, 1)


def _pool(w: torch.Tensor) -> torch.Tensor:
    """max + mean over neighbours (dim 2)."""
    return w.amax(dim=2) + w.mean(dim=2)


def _encode_chunk(x: torch.Tensor, embed_dim: int, n_stages: int, k: int, alpha: float,
                  beta: float) -> torch.Tensor:
    """Features are kept in the even/odd channel layout of :mod:`simfuse.descriptor._kernels`
    (spec channels 0, 2, 4, ... then 1, 3, 5, ...), so PosE never needs interleaving; the result
    is put back in the spec's layout."""
    f = torch.cat(_pose_split(x, embed_dim // 6, alpha, beta), dim=-1)  # (B, n, C), even/odd
    inv_bn = 1.0 / math.sqrt(1.0 + 1e-5)
    for _ in range(n_stages):
        b, n, c = f.shape
        h = c // 2
        g = n // 2
        kk = min(k, n)
        ctr = _fps(x, g)  # (B, G)
        x_ctr = _rows(x, ctr)  # (B, G, 3)
        dx = x_ctr[:, :, None, 0] - x[:, None, :, 0]
        dy = x_ctr[:, :, None, 1] - x[:, None, :, 1]
        dz = x_ctr[:, :, None, 2] - x[:, None, :, 2]
        d = dx * dx + dy * dy + dz * dz  # (B, G, n)
        nb = torch.sort(d, dim=2, stable=True).indices[:, :, :kk]  # (B, G, K), ties: lowest index
        del dx, dy, dz, d
        f_ctr = _rows(f, ctr)  # (B, G, C)
        x_hat = _rows(x, nb) - x_ctr.unsqueeze(2)  # (B, G, K, 3)
        x_hat = x_hat / (_per_object_std(x_hat) + 1e-5)
        ps, pc = _pose_split(x_hat, c // 3, alpha, beta)  # (B, G, K, C) each: PosE(x^, 2C)
        f_hat = _rows(f, nb).sub_(f_ctr.unsqueeze(2))  # f_nb - f_ctr
        f_hat = f_hat.div_(_per_object_std(f_hat) + 1e-5)
        fc = f_ctr.unsqueeze(2)
        # w = (e + P) * P with e = concat(f^, f_ctr), by spec channel parity (see _pool in the kernel)
        parts = [
            _pool((f_hat[..., :h] + ps[..., :h]).mul_(ps[..., :h])),  # sin m < h: f^ (even)
            _pool((fc[..., :h] + ps[..., h:]).mul_(ps[..., h:])),  # sin m >= h: f_ctr (even)
            _pool((f_hat[..., h:] + pc[..., :h]).mul_(pc[..., :h])),  # cos m < h: f^ (odd)
            _pool((fc[..., h:] + pc[..., h:]).mul_(pc[..., h:])),  # cos m >= h: f_ctr (odd)
        ]
        del ps, pc, f_hat
        f = torch.nn.functional.gelu(torch.cat(parts, dim=2) * inv_bn, approximate="none")
        x = x_ctr
    z = f.amax(dim=1) + f.mean(dim=1)  # (B, D), even/odd
    nrm = torch.linalg.vector_norm(z, dim=1, keepdim=True)
    z = torch.where(nrm > 0, z / torch.where(nrm > 0, nrm, torch.ones_like(nrm)), z)
    half = z.shape[1] // 2
    return torch.stack((z[:, :half], z[:, half:]), dim=2).reshape(z.shape)  # spec layout


def encode_torch(x: torch.Tensor, embed_dim: int, n_stages: int, k: int, alpha: float, beta: float,
                 chunk: int) -> torch.Tensor:
    """``x: (B, n, 3) float32`` (centred, validated) -> ``(B, embed_dim * 2**n_stages)`` float32
    unit rows on ``x.device``, ``chunk`` objects at a time."""
    d = embed_dim << n_stages
    with torch.no_grad():
        if x.shape[0] == 0:
            return torch.zeros((0, d), dtype=torch.float32, device=x.device)
        parts = [_encode_chunk(x[i:i + chunk], embed_dim, n_stages, k, alpha, beta)
                 for i in range(0, x.shape[0], chunk)]
        return torch.cat(parts, dim=0)
