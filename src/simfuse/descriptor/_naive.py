"""The literal, slow reference of the Point-NN descriptor (docs/method.md §2.2), one object at a time.

Plain numpy, written to be read next to docs/method.md §2.2, line by line. It is the yardstick the
fast paths (:mod:`simfuse.descriptor._kernels`, :mod:`simfuse.descriptor._torch`) are tested
against (cosine >= 0.99999), so it favours the obvious over the fast:

- Arithmetic is float32 (docs/method.md §2.2 "float32 throughout"), except the two standard
  deviations, whose sums run in float64 (``np.std(..., dtype=np.float64)``) before the result is
  rounded to float32, and the GELU's ``erf``, taken from :func:`math.erf` (float64) on the float32
  value and rounded back. ``dtype=np.float64`` runs every step in float64 instead (the tests use it
  to show that float32 rounding does not move the descriptor).
- Discrete choices (FPS centres, kNN) depend on xyz only; xyz of every stage are the input's
  coordinates, and the squared distance ``(dx*dx + dy*dy) + dz*dz`` is evaluated in float32 in
  exactly the order :mod:`simfuse.sampling` uses, so every implementation picks the same points.
- kNN ties go to the lowest index (a stable sort of the squared distances).
"""

from __future__ import annotations

import math

import numpy as np

from ..sampling import farthest_point_sampling_naive

__all__ = ["pose_naive", "encode_one_naive"]

_ERF = np.vectorize(math.erf, otypes=[np.float64])


def pose_naive(u: np.ndarray, channels: int, alpha: float, beta: float, dtype=np.float32) -> np.ndarray:
    """PosE(u, C) of docs/method.md §2.2: ``(..., 3) -> (..., C)``.

    u: (..., 3) float — coordinates (raw xyz or normalised offsets x^).
    channels: C, a multiple of 6; ``F = C // 6`` frequencies per coordinate.
    Channel ``c*2F + 2i`` = sin(a), ``c*2F + 2i + 1`` = cos(a), ``a = beta * u_c / alpha**(i/F)``.
    """
    f = channels // 6
    i = np.arange(f, dtype=dtype)
    dim = dtype(alpha) ** (i / dtype(f))  # (F,)  alpha ** (i / F)
    a = (dtype(beta) * u.astype(dtype)[..., None]) / dim  # (..., 3, F)
    out = np.empty(u.shape[:-1] + (3, f, 2), dtype=dtype)
    out[..., 0] = np.sin(a)
    out[..., 1] = np.cos(a)
    return out.reshape(u.shape[:-1] + (6 * f,))


def _sq_dist_f32(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``(Q, 3), (N, 3) -> (Q, N)`` squared distances, float32, ``(dx*dx + dy*dy) + dz*dz``."""
    a = a.astype(np.float32)
    b = b.astype(np.float32)
    dx = a[:, None, 0] - b[None, :, 0]
    dy = a[:, None, 1] - b[None, :, 1]
    dz = a[:, None, 2] - b[None, :, 2]
    return dx * dx + dy * dy + dz * dz


def _std(v: np.ndarray, dtype) -> np.ndarray:
    """Unbiased std over all entries (float64 sums), as ``dtype``."""
    return dtype(np.std(v, ddof=1, dtype=np.float64))


def _gelu(x: np.ndarray, dtype) -> np.ndarray:
    """Exact (erf) GELU: ``0.5 * x * (1 + erf(x / sqrt(2)))``."""
    erf = _ERF(x.astype(np.float64) / math.sqrt(2.0)).astype(dtype)
    return dtype(0.5) * x * (dtype(1.0) + erf)


def encode_one_naive(xyz: np.ndarray, embed_dim: int, n_stages: int, k: int, alpha: float, beta: float,
                     dtype=np.float32) -> np.ndarray:
    """Descriptor of one object, literally docs/method.md §2.2.

    xyz: (n, 3) float32 — the object's points, already centred; n divisible by 2**n_stages.
    Returns (embed_dim * 2**n_stages,) ``dtype`` — the L2-normalised descriptor.
    """
    x = xyz.astype(np.float32)  # stage point set X0 (coordinates stay float32 for the choices)
    f = pose_naive(x, embed_dim, alpha, beta, dtype)  # raw embedding f = PosE(xyz, embed_dim)
    eps = dtype(1e-5)
    bn = dtype(math.sqrt(1.0 + 1e-5))
    for _ in range(n_stages):
        n, c = f.shape
        g = n // 2
        kk = min(k, n)
        # 1. centres: FPS of n/2 points (start 0, ties lowest index)
        ctr = farthest_point_sampling_naive(x, g)
        # 2. neighbours: the kk nearest points of X, ties to the lowest index
        d = _sq_dist_f32(x[ctr], x)
        nb = np.argsort(d, axis=1, kind="stable")[:, :kk]  # (G, K)
        # 3. per-object normalisation
        f_ctr = f[ctr]  # (G, C)
        x_ctr = x[ctr].astype(dtype)  # (G, 3)
        df = f[nb] - f_ctr[:, None, :]  # (G, K, C)
        dx = x[nb].astype(dtype) - x_ctr[:, None, :]  # (G, K, 3)
        sf = _std(df, dtype)
        sx = _std(dx, dtype)
        f_hat = df / (sf + eps)
        x_hat = dx / (sx + eps)
        # 4. expand: e = concat(f^, f_ctr) -> 2C
        e = np.concatenate([f_hat, np.broadcast_to(f_ctr[:, None, :], f_hat.shape)], axis=-1)
        # 5. weigh: w = (e + PosE(x^, 2C)) * PosE(x^, 2C)
        p = pose_naive(x_hat, 2 * c, alpha, beta, dtype)
        w = (e + p) * p
        # 6. pool over neighbours: max + mean; eval-mode BatchNorm (default stats); exact GELU
        pooled = w.max(axis=1) + w.mean(axis=1)  # (G, 2C)
        y = _gelu(pooled / bn, dtype)
        # 7. next point set
        x = x[ctr]
        f = y
    z = f.max(axis=0) + f.mean(axis=0)  # global max + mean
    norm = dtype(np.sqrt(np.sum(z.astype(np.float64) ** 2)))
    return z / norm if norm > 0 else z
