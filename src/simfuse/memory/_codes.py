"""Compact storage of an Object Memory (private; ``MemoryConfig(storage="compact")``,
docs/decisions.md D-15.1 and D-15.2).

Descriptors become PCA codes: ``z ~ mean + basis @ c`` with a centred PCA basis fitted on a seeded
sample; the first ``HI = 128`` coefficients are kept as int16 with a per-coefficient step of
``2 max|c| / 32767`` over the sample (finer than float16 for all but tiny values, and numba
reads it), the rest of the ``code_dim`` as int8 with a step of ``4 sigma / 127`` (sigma measured on
the sample, values clipped): 1,152 bytes at ``code_dim = 1024`` (why this layout: D-15.1).

The similarity of a query ``q`` (a full-precision unit row) to entry j is then
``q . mean + ((basis^T q)[:HI] * step_hi) . hi_j + ((basis^T q)[HI:] * step) . lo_j``, summed in
float64 in a fixed order (:func:`code_rerank`; :func:`code_rerank_naive` is the numpy reference).

Points become fixed point: xyz offsets from the box centre as int16 with one float32 step per entry
and axis (``max |offset| / 32767``: error <= step / 2, 0.04 mm for a 5 m car), features as float16.
"""

from __future__ import annotations

from typing import NamedTuple, Optional, Tuple

import numba
import numpy as np

__all__ = ["HI", "CLIP_SIGMA", "CodeBook", "fit_codebook", "encode_codes", "code_queries", "code_rows",
           "code_rerank", "code_rerank_naive", "code_block", "pack_points", "unpack_points", "FLOAT16_MAX",
           "CodeMatrix", "ReconstructedRows"]

HI = 128
"""Leading PCA coefficients stored as int16 with a per-coefficient step (the rest of ``code_dim`` as int8; D-15.1)."""
CLIP_SIGMA = 4.0
"""int8 range of a coefficient, in standard deviations of the fitting sample."""
FLOAT16_MAX = 65504.0
_Q = 32767


class CodeBook(NamedTuple):
    """What turns descriptors into codes and back (stored as ``code_mean/basis/step.npy``)."""

    mean: np.ndarray     # (D,) float64 — mean descriptor of the fitting sample
    basis: np.ndarray    # (D, r) float64 holding float32 values (stored as float32) — orthonormal columns
    step_hi: np.ndarray  # (h,) float64 — int16 step of the first h coefficients
    step: np.ndarray     # (r - h,) float64 — int8 step of the others

    @property
    def hi(self) -> int:
        return int(self.step_hi.shape[0])


def fit_codebook(descriptors: np.ndarray, code_dim: int, *, sample: int, seed: int) -> CodeBook:
    """Centred PCA of a seeded sample of ``descriptors: (N, D) float32`` (a memory map is fine):
    the top ``code_dim`` eigenvectors of the float64 covariance (signs fixed: largest-magnitude
    component positive) and the int8 steps of coefficients ``HI...``."""
    import scipy.linalg

    n, d = descriptors.shape
    r = int(code_dim)
    rng = np.random.default_rng(seed)
    rows = np.sort(rng.choice(n, size=sample, replace=False)) if n > sample else np.arange(n)
    total = np.zeros(d)
    gram = np.zeros((d, d))
    for s in range(0, rows.size, 4096):
        x = np.asarray(descriptors[rows[s:s + 4096]], dtype=np.float64)
        total += x.sum(axis=0)
        gram += x.T @ x
    m = max(rows.size, 1)
    mean = total / m
    cov = gram / m - np.outer(mean, mean)
    _, v = scipy.linalg.eigh(cov, subset_by_index=[d - r, d - 1])
    v = v[:, ::-1]
    flip = np.sign(v[np.argmax(np.abs(v), axis=0), np.arange(r)])
    flip[flip == 0] = 1.0
    basis = np.ascontiguousarray((v * flip).astype(np.float32).astype(np.float64))
    h = min(HI, r)
    sq = np.zeros(r - h)
    amax = np.zeros(h)
    for s in range(0, rows.size, 4096):
        c = (np.asarray(descriptors[rows[s:s + 4096]], dtype=np.float64) - mean) @ basis
        sq += (c[:, h:] ** 2).sum(axis=0)
        amax = np.maximum(amax, np.abs(c[:, :h]).max(axis=0, initial=0.0))
    step = np.maximum(CLIP_SIGMA * np.sqrt(sq / m) / 127.0, 1e-12)
    step_hi = np.maximum(2.0 * amax / 32767.0, 1e-12)  # entries beyond twice the sample's range clip
    return CodeBook(mean, basis, step_hi, step)


def encode_codes(z: np.ndarray, book: CodeBook) -> Tuple[np.ndarray, np.ndarray]:
    """``z: (M, D) float32`` -> ``(hi (M, h) int16, lo (M, r - h) int8)``."""
    c = ((np.asarray(z, np.float32) - book.mean.astype(np.float32)) @ book.basis.astype(np.float32)).astype(np.float64)
    h = book.hi
    hi = np.clip(np.rint(c[:, :h] / book.step_hi), -_Q, _Q).astype(np.int16)
    lo = np.clip(np.rint(c[:, h:] / book.step), -127, 127).astype(np.int8)
    return hi, lo


def code_rows(hi: np.ndarray, lo: np.ndarray, book: CodeBook) -> np.ndarray:
    """Reconstructed descriptors ``(M, D) float32`` of code rows (not unit-norm in general)."""
    c = np.concatenate([np.asarray(hi, np.float64) * book.step_hi, np.asarray(lo, np.float64) * book.step], axis=1)
    return (book.mean + c @ book.basis.T).astype(np.float32)


def code_queries(q: np.ndarray, book: CodeBook) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-query terms of the code similarity: ``(q . mean (Q,), (basis^T q)[:h] * step_hi (Q, h),
    (basis^T q)[h:] * step (Q, r - h))``, float64."""
    q64 = np.asarray(q, np.float64)
    p = q64 @ book.basis
    h = book.hi
    return (q64 @ book.mean, np.ascontiguousarray(p[:, :h] * book.step_hi),
            np.ascontiguousarray(p[:, h:] * book.step))


def code_block(hi: np.ndarray, lo: np.ndarray, book: CodeBook) -> np.ndarray:
    """Rows ``[hi * step_hi, lo * step]`` as float32, the matrix brute force multiplies (M, r)."""
    out = np.empty((hi.shape[0], book.basis.shape[1]), np.float32)
    h = book.hi
    out[:, :h] = np.asarray(hi, np.float32) * book.step_hi.astype(np.float32)
    out[:, h:] = np.asarray(lo, np.float32) * book.step.astype(np.float32)
    return out


@numba.njit(cache=True)
def _code_rerank_kernel(hi, lo, a0, qh, ql, candidates, out):  # pragma: no cover - numba
    """``out[i, c] = a0[i] + qh[i] . hi[j] + ql[i] . lo[j]`` with ``j = candidates[i, c]``,
    float64, sums in index order; ``-inf`` where ``j < 0``. Pure; reads only candidate rows."""
    nq, nc = candidates.shape
    h = hi.shape[1]
    r = lo.shape[1]
    for i in range(nq):
        for c in range(nc):
            j = candidates[i, c]
            if j < 0:
                out[i, c] = -np.inf
                continue
            s = 0.0
            for d in range(h):
                s += qh[i, d] * np.float64(hi[j, d])
            t = 0.0
            for d in range(r):
                t += ql[i, d] * np.float64(lo[j, d])
            out[i, c] = a0[i] + s + t


def code_rerank(hi: np.ndarray, lo: np.ndarray, terms, candidates: np.ndarray) -> np.ndarray:
    """Code similarities ``(Q, C) float64`` of the candidates (``terms`` from :func:`code_queries`)."""
    a0, qh, ql = terms
    cand = np.ascontiguousarray(candidates, dtype=np.int64)
    out = np.empty(cand.shape, np.float64)
    if cand.size:
        _code_rerank_kernel(hi, lo, a0, qh, ql, cand, out)
    return out


def code_rerank_naive(hi: np.ndarray, lo: np.ndarray, terms, candidates: np.ndarray) -> np.ndarray:
    """Reference for :func:`code_rerank`: gather and float64 matmul (agrees to ~1e-15)."""
    a0, qh, ql = terms
    ok = candidates >= 0
    j = np.where(ok, candidates, 0)
    s = (np.einsum("qd,qcd->qc", qh, np.asarray(hi, np.float64)[j])
         + np.einsum("qd,qcd->qc", ql, np.asarray(lo, np.float64)[j]) + a0[:, None])
    return np.where(ok, s, -np.inf)


# --------------------------------------------------------------------------------------- points
def pack_points(points: np.ndarray, offsets: np.ndarray, centres: np.ndarray,
                where: str = "points") -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Fixed-point form of packed entry points.

    points: (P, 3+C) float32 — entry j is ``points[offsets[j]:offsets[j+1]]``
    offsets: (M+1,) int64
    centres: (M, 3) float64 — box centres
    Returns ``(xyz (P, 3) int16, scale (M, 3) float32, features (P, C) float16)``; raises
    ``ValueError`` for a feature that float16 cannot hold (|x| > 65504).
    """
    m = centres.shape[0]
    counts = np.diff(offsets)
    seg = np.repeat(np.arange(m), counts)
    off = points[:, :3].astype(np.float64) - centres[seg]
    amax = np.zeros((m, 3))
    nz = counts > 0
    if points.shape[0]:
        amax[nz] = np.maximum.reduceat(np.abs(off), offsets[:-1][nz], axis=0)
    scale = (amax / _Q).astype(np.float32)
    scale[scale == 0] = np.float32(1.0)  # all offsets zero on that axis: any step codes them as 0
    xyz = np.clip(np.rint(off / scale.astype(np.float64)[seg]), -_Q, _Q).astype(np.int16)
    feat = points[:, 3:]
    if feat.size and not np.all(np.abs(feat) <= FLOAT16_MAX):
        bad = int(np.argmax(~(np.abs(feat) <= FLOAT16_MAX)) // feat.shape[1])
        raise ValueError(f"{where}: storage='compact' keeps point features as float16 (|x| <= 65504), got "
                         f"{points[bad, 3:].tolist()} in point {bad}; use storage='exact'")
    return xyz, scale, feat.astype(np.float16)


def unpack_points(xyz: np.ndarray, scale: np.ndarray, features: np.ndarray, centre: np.ndarray,
                  out: Optional[np.ndarray] = None) -> np.ndarray:
    """One entry back to ``(P, 3+C) float32``: ``centre + xyz * scale`` in float64, then rounded."""
    p = xyz.shape[0]
    res = np.empty((p, 3 + features.shape[1]), np.float32) if out is None else out
    res[:, :3] = (np.asarray(centre, np.float64) + np.asarray(xyz, np.float64) * np.asarray(scale, np.float64))
    res[:, 3:] = features
    return res


class CodeMatrix:
    """``(N, r)`` rows ``[hi * step_hi, lo * step]`` (float32) on demand, for the blocked brute force
    (:func:`~simfuse.memory._retrieval.exact_candidates` reads it slice by slice)."""

    def __init__(self, hi: np.ndarray, lo: np.ndarray, book: CodeBook) -> None:
        self.hi, self.lo, self.book = hi, lo, book
        self.shape = (int(hi.shape[0]), int(book.basis.shape[1]))

    def __getitem__(self, key: slice) -> np.ndarray:
        return code_block(np.asarray(self.hi[key]), np.asarray(self.lo[key]), self.book)


class ReconstructedRows:
    """Read-only, array-like ``(N, D) float32`` view of the descriptors a compact memory's codes
    stand for (:func:`code_rows`; reconstructed on access, e.g. ``view[::100]``; not unit-norm)."""

    dtype = np.dtype(np.float32)
    ndim = 2

    def __init__(self, hi: np.ndarray, lo: np.ndarray, book: CodeBook) -> None:
        self.hi, self.lo, self.book = hi, lo, book
        self.shape = (int(hi.shape[0]), int(book.basis.shape[0]))

    def __len__(self) -> int:
        return self.shape[0]

    def __getitem__(self, key):
        if isinstance(key, tuple):
            rows, rest = key[0], key[1:]
            return self[rows][(slice(None),) + rest] if not np.isscalar(rows) else self[rows][rest]
        if isinstance(key, (int, np.integer)):
            return code_rows(self.hi[key][None], self.lo[key][None], self.book)[0]
        idx = np.arange(self.shape[0])[key]
        return code_rows(np.asarray(self.hi)[idx], np.asarray(self.lo)[idx], self.book)

    def __array__(self, dtype=None, copy=None):
        out = np.empty(self.shape, np.float32)
        for s in range(0, self.shape[0], 8192):
            out[s:s + 8192] = code_rows(self.hi[s:s + 8192], self.lo[s:s + 8192], self.book)
        return out if dtype is None else out.astype(dtype)
