"""Candidate search, exact re-ranking and the retrieval gate of docs/method.md §2.4 (private).

The pieces, in the order a query meets them:

1. candidates: ``K' = max(4K, 32)`` entry indices per query, from an approximate index
   (:class:`HnswIndex`, optionally on a PCA projection of the descriptors, :func:`fit_projection`)
   or from the exact reference :func:`exact_candidates` (blocked float32 numpy matmul);
2. :func:`rerank` (numba kernel; :func:`rerank_naive` numpy reference): exact cosine ``a = q . z``
   in the full dimension, float32 inputs with float64 accumulation, sorted by decreasing ``a``,
   ties to the smaller entry index;
3. :func:`gate` (vectorised numpy) / :func:`gate_naive` (plain Python reference): ``N_i`` = the top
   ``K`` re-ranked entries with ``a >= delta_n``; accept iff ``a_top1 >= delta_1`` and ``N_i`` is not
   empty; the class is the majority label of ``N_i``, ties to the larger summed similarity, then
   to the smaller label.

Because exact mode and index mode share steps 2 and 3, their answers are identical whenever the
index's ``K'`` candidates contain the exact top ``K``.

Also here: :func:`structured_unit_vectors`, the clustered, low-intrinsic-dimension synthetic
descriptors used by the tests and the benchmarks.
"""

from __future__ import annotations

from typing import NamedTuple, Optional, Tuple

import numba
import numpy as np

from ._hnsw import HnswIndex, shard_count, shard_rows

__all__ = [
    "candidate_count",
    "fit_projection",
    "HnswIndex",
    "shard_count",
    "shard_rows",
    "exact_candidates",
    "exact_candidates_naive",
    "rerank",
    "rerank_naive",
    "GateResult",
    "gate",
    "gate_naive",
    "NO_MATCH_SIMILARITY",
    "structured_unit_vectors",
]

#: ``similarity`` reported for a query that has no candidate at all (unencodable crop, empty memory).
NO_MATCH_SIMILARITY = -1.0

_RERANK_BLOCK = 64  # queries per re-rank block: 64 * 32 * 2304 * 8 B = 38 MB of float64
_EXACT_BUDGET = 1 << 23  # float32 scores per brute-force block (32 MB)


def candidate_count(k: int) -> int:
    """``K' = max(4K, 32)`` candidates per query (docs/method.md §2.4)."""
    return max(4 * int(k), 32)


# --------------------------------------------------------------------------------------------- PCA
def fit_projection(descriptors: np.ndarray, dim: int, *, sample: int, seed: int) -> np.ndarray:
    """An orthonormal projection ``(D, dim) float32`` onto the top ``dim`` right singular vectors of
    a seeded sample of ``descriptors: (N, D) float32``.

    Uncentred on purpose: for an orthonormal ``P``, ``(P^T q) . (P^T z)`` is the inner product of
    the projections, ``q . z`` minus the part in the discarded subspace, so the index ranks by an
    approximation of the very score the re-ranking computes. Computed as the eigenvectors of the
    float64 Gram matrix ``X^T X`` of the sample; signs fixed (largest-magnitude component positive)
    so the result depends only on the data and the seed. A sample smaller than D uses the
    eigenvectors of the small ``X X^T`` instead (same subspace), completed with a seeded random
    orthonormal basis when the sample has rank below ``dim``.
    """
    import scipy.linalg

    n, d = descriptors.shape
    rng = np.random.default_rng(seed)
    if n > sample:
        rows = np.sort(rng.choice(n, size=sample, replace=False))
    else:
        rows = np.arange(n)
    if rows.size < d:  # few rows: eigenvectors of the small Gram matrix X X^T give the same subspace
        x = np.asarray(descriptors[rows], dtype=np.float64)
        w, u = scipy.linalg.eigh(x @ x.T)
        order = np.argsort(-w, kind="stable")[:dim]
        w, u = np.maximum(w[order], 0.0), u[:, order]
        v = x.T @ u
        v /= np.maximum(np.sqrt(w), 1e-300)
        if dim > v.shape[1] or np.any(w <= 1e-12 * max(w[0], 1e-300)):
            # rank-deficient sample: complete with an orthonormal basis of the remainder
            keep = w > 1e-12 * max(w[0], 1e-300)
            v = v[:, keep]
            extra = np.linalg.qr(np.concatenate([v, rng.standard_normal((d, dim - v.shape[1]))], axis=1))[0]
            v = np.concatenate([v, extra[:, v.shape[1]:dim]], axis=1)
    else:
        gram = np.zeros((d, d), dtype=np.float64)
        for s in range(0, rows.size, 4096):
            x = np.asarray(descriptors[rows[s:s + 4096]], dtype=np.float64)
            gram += x.T @ x
        w, v = scipy.linalg.eigh(gram, subset_by_index=[d - dim, d - 1])
        v = v[:, ::-1]
    flip = np.sign(v[np.argmax(np.abs(v), axis=0), np.arange(dim)])
    flip[flip == 0] = 1.0
    return np.ascontiguousarray((v * flip).astype(np.float32))


def project(x: np.ndarray, projection: Optional[np.ndarray], block: int = 16384) -> np.ndarray:
    """``x @ projection`` in blocks (or a float32 copy of ``x`` when ``projection`` is None)."""
    if projection is None:
        return np.ascontiguousarray(x, dtype=np.float32)
    out = np.empty((x.shape[0], projection.shape[1]), dtype=np.float32)
    for s in range(0, x.shape[0], block):
        out[s:s + block] = np.asarray(x[s:s + block], dtype=np.float32) @ projection
    return out


# HNSW: simfuse.memory._hnsw (re-exported above for the callers of this step)


def exact_candidates(descriptors: np.ndarray, queries: np.ndarray, kc: int,
                     exclude: Optional[Tuple[np.ndarray, np.ndarray]] = None) -> np.ndarray:
    """The exact top ``kc`` entries per query by float32 dot product (blocked numpy brute force).

    descriptors: (N, D) float32 — unit rows (may be a read-only memory map; read block by block)
    queries: (Q, D) float32 — unit rows
    exclude: optional ``(query_group (Q,), entry_group (N,))`` int arrays; entries in the query's
      group are never returned (leave-one-out studies); missing candidates are ``-1``.
    Returns ``(Q, min(kc, N)) int64``, in no particular order (the caller re-ranks).
    """
    n = descriptors.shape[0]
    nq = queries.shape[0]
    kc = min(int(kc), n)
    if nq == 0 or kc == 0:
        return np.zeros((nq, kc), dtype=np.int64)
    q = np.ascontiguousarray(queries, dtype=np.float32)
    qblock = max(1, min(nq, _EXACT_BUDGET // 1024))
    out = np.empty((nq, kc), dtype=np.int64)
    for qs in range(0, nq, qblock):
        qb = q[qs:qs + qblock]
        rows = max(kc, min(n, _EXACT_BUDGET // qb.shape[0]))
        best_s = np.full((qb.shape[0], 0), -np.inf, dtype=np.float32)
        best_i = np.zeros((qb.shape[0], 0), dtype=np.int64)
        for s in range(0, n, rows):
            zb = np.asarray(descriptors[s:s + rows], dtype=np.float32)
            sc = qb @ zb.T
            if exclude is not None:
                qg = exclude[0][qs:qs + qblock]
                sc[qg[:, None] == exclude[1][None, s:s + zb.shape[0]]] = -np.inf
            ids = np.broadcast_to(np.arange(s, s + zb.shape[0], dtype=np.int64), sc.shape)
            sc = np.concatenate([best_s, sc], axis=1)
            ids = np.concatenate([best_i, ids], axis=1)
            if sc.shape[1] > kc:
                part = np.argpartition(-sc, kc - 1, axis=1)[:, :kc]
                sc = np.take_along_axis(sc, part, axis=1)
                ids = np.take_along_axis(ids, part, axis=1)
            best_s, best_i = sc, ids
        out[qs:qs + qb.shape[0]] = np.where(np.isfinite(best_s), best_i, -1) if exclude is not None else best_i
    return out


def exact_candidates_naive(descriptors: np.ndarray, queries: np.ndarray, kc: int) -> np.ndarray:
    """Reference for :func:`exact_candidates`: one full float64 score matrix, stable sort."""
    s = np.asarray(queries, np.float64) @ np.asarray(descriptors, np.float64).T
    order = np.argsort(-s, axis=1, kind="stable")
    return order[:, :min(int(kc), s.shape[1])].astype(np.int64)


@numba.njit(cache=True)
def _rerank_kernel(descriptors, queries, candidates, out):  # pragma: no cover - numba
    """``out[i, c] = q_i . z_cand[i, c]``: float32 values, float64 products and sums, ``-inf``
    where ``cand < 0``. The sum runs in 8 fixed lanes (lane l takes d = l mod 8), which are then
    added in order, so the result is the same on every machine while the loop vectorises.
    Pure; reads only the candidate rows (fine on a memory map)."""
    nq, nc = candidates.shape
    dim = queries.shape[1]
    main = dim - dim % 8
    acc = np.zeros(8, dtype=np.float64)
    qd = np.empty(dim, dtype=np.float64)
    for i in range(nq):
        for d in range(dim):
            qd[d] = queries[i, d]
        for c in range(nc):
            j = candidates[i, c]
            if j < 0:
                out[i, c] = -np.inf
                continue
            for lane in range(8):
                acc[lane] = 0.0
            for d0 in range(0, main, 8):
                for lane in range(8):
                    acc[lane] += np.float64(descriptors[j, d0 + lane]) * qd[d0 + lane]
            for d in range(main, dim):
                acc[d - main] += np.float64(descriptors[j, d]) * qd[d]
            total = 0.0
            for lane in range(8):
                total += acc[lane]
            out[i, c] = total


def _sort_ranked(candidates: np.ndarray, sims: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    order = np.lexsort((np.where(candidates >= 0, candidates, np.iinfo(np.int64).max), -sims), axis=-1)
    return np.take_along_axis(candidates, order, axis=1), np.take_along_axis(sims, order, axis=1)


def _check_rerank(descriptors, queries, candidates):
    n = descriptors.shape[0]
    if candidates.size and (candidates.max() >= n or candidates.min() < -1):
        raise ValueError(f"candidates: expected entry indices in [-1, {n}), got range "
                         f"[{candidates.min()}, {candidates.max()}]")
    if queries.shape[0] != candidates.shape[0] or queries.shape[1] != descriptors.shape[1]:
        raise ValueError(f"queries: expected shape ({candidates.shape[0]}, {descriptors.shape[1]}), "
                         f"got {tuple(queries.shape)}")


def rerank(descriptors: np.ndarray, queries: np.ndarray, candidates: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """Exact cosine re-ranking in the full dimension (numba kernel; :func:`rerank_naive` is the
    reference).

    descriptors: (N, D) float32 — unit rows (a read-only memory map is fine)
    queries: (Q, D) float32 — unit rows
    candidates: (Q, C) int64 — entry indices, ``-1`` = no candidate
    Returns ``(index (Q, C) int64, similarity (Q, C) float64)`` sorted by decreasing similarity,
    ties to the smaller entry index, ``-1`` / ``-inf`` last. Similarities are float32 values
    multiplied and summed in float64 in a fixed order, so the value of a pair does not depend on
    how the candidates were found (index or brute force) nor on the batch.
    """
    q = np.ascontiguousarray(queries, dtype=np.float32)
    cand = np.ascontiguousarray(candidates, dtype=np.int64)
    _check_rerank(descriptors, q, cand)
    z = descriptors if (isinstance(descriptors, np.ndarray) and descriptors.dtype == np.float32
                        and descriptors.flags.c_contiguous) else np.ascontiguousarray(descriptors, np.float32)
    sims = np.empty(cand.shape, dtype=np.float64)
    if cand.size:
        _rerank_kernel(z, q, cand, sims)
    return _sort_ranked(cand, sims)


def rerank_naive(descriptors: np.ndarray, queries: np.ndarray, candidates: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """Reference for :func:`rerank`: gather, float64 matmul, sort (agrees to ~1e-15)."""
    nq, c = candidates.shape
    sims = np.full((nq, c), -np.inf, dtype=np.float64)
    for s in range(0, nq, _RERANK_BLOCK):
        cb = candidates[s:s + _RERANK_BLOCK]
        ok = cb >= 0
        zc = np.asarray(descriptors[np.where(ok, cb, 0).ravel()], dtype=np.float64)
        zc = zc.reshape(cb.shape[0], c, -1)
        qb = np.asarray(queries[s:s + _RERANK_BLOCK], dtype=np.float64)
        a = np.matmul(zc, qb[:, :, None])[:, :, 0]
        sims[s:s + _RERANK_BLOCK] = np.where(ok, a, -np.inf)
    return _sort_ranked(candidates, sims)


# -------------------------------------------------------------------------------------------- gate
class GateResult(NamedTuple):
    accepted: np.ndarray    # (Q,) bool
    index: np.ndarray       # (Q,) int64, top-1 entry when accepted, else -1
    similarity: np.ndarray  # (Q,) float32, a_top1, NO_MATCH_SIMILARITY without candidates
    label: np.ndarray       # (Q,) int64, voted class when accepted, else 0
    neighbours: np.ndarray  # (Q, K) int64, N_i padded with -1


def gate(index: np.ndarray, similarity: np.ndarray, entry_labels: np.ndarray, k: int,
         delta_1: float, delta_n: float) -> GateResult:
    """The gate of docs/method.md §2.4 on re-ranked candidates (vectorised).

    index: (Q, C) int64 — re-ranked entries, best first, ``-1`` padding last
    similarity: (Q, C) float64 — their exact cosines (``-inf`` for padding)
    entry_labels: (N,) int64 — class of every memory entry (>= 1)
    """
    nq = index.shape[0]
    kk = min(int(k), index.shape[1])
    top = index[:, :kk]
    s = similarity[:, :kk]
    in_n = (top >= 0) & (s >= delta_n)
    lab = np.where(in_n, entry_labels[np.where(in_n, top, 0)], 0) if kk else np.zeros((nq, 0), np.int64)
    same = (lab[:, :, None] == lab[:, None, :]) & in_n[:, None, :] & in_n[:, :, None]
    count = np.where(in_n, same.sum(axis=2), -1)
    summed = np.where(same, s[:, None, :], 0.0).sum(axis=2)
    c1 = in_n & (count == count.max(axis=1, initial=-1, keepdims=True))
    ss = np.where(c1, summed, -np.inf)
    c2 = c1 & (ss == ss.max(axis=1, initial=-np.inf, keepdims=True))
    big = np.iinfo(np.int64).max
    voted = np.where(c2, lab, big).min(axis=1, initial=big)
    has_n = in_n.any(axis=1)
    voted = np.where(has_n, voted, 0)
    top1_idx = index[:, 0] if index.shape[1] else np.full(nq, -1, np.int64)
    top1_sim = similarity[:, 0] if index.shape[1] else np.full(nq, -np.inf)
    has_cand = top1_idx >= 0
    accepted = has_n & has_cand & (top1_sim >= delta_1)
    neighbours = np.full((nq, int(k)), -1, dtype=np.int64)
    neighbours[:, :kk] = np.where(in_n, top, -1)
    return GateResult(
        accepted=accepted,
        index=np.where(accepted, top1_idx, -1).astype(np.int64),
        similarity=np.where(has_cand, top1_sim, NO_MATCH_SIMILARITY).astype(np.float32),
        label=np.where(accepted, voted, 0).astype(np.int64),
        neighbours=neighbours,
    )


def gate_naive(index: np.ndarray, similarity: np.ndarray, entry_labels: np.ndarray, k: int,
               delta_1: float, delta_n: float) -> GateResult:
    """Plain-Python reference for :func:`gate`, one query at a time."""
    nq = index.shape[0]
    acc = np.zeros(nq, bool)
    idx = np.full(nq, -1, np.int64)
    sim = np.full(nq, NO_MATCH_SIMILARITY, np.float32)
    lab = np.zeros(nq, np.int64)
    nb = np.full((nq, int(k)), -1, np.int64)
    for i in range(nq):
        row = [(int(j), float(a)) for j, a in zip(index[i], similarity[i]) if j >= 0]
        if not row:
            continue
        sim[i] = np.float32(row[0][1])
        members = [(j, a) for j, a in row[:int(k)] if a >= delta_n]
        for p, (j, _) in enumerate(members):
            nb[i, p] = j
        if not members:
            continue
        votes = {}
        for j, a in members:
            c, t = votes.get(int(entry_labels[j]), (0, 0.0))
            votes[int(entry_labels[j])] = (c + 1, t + a)
        best = sorted(votes.items(), key=lambda kv: (-kv[1][0], -kv[1][1], kv[0]))[0][0]
        if row[0][1] >= delta_1:
            acc[i] = True
            idx[i] = row[0][0]
            lab[i] = best
    return GateResult(acc, idx, sim, lab, nb)


# ------------------------------------------------------------------------- synthetic descriptors
def structured_unit_vectors(n: int, dim: int = 2304, *, latent: int = 512, power: float = 1.2,
                            n_clusters: int = 1000, cluster_scale: float = 1.0, spread: float = 0.7,
                            noise: float = 0.0, mean_energy: float = 0.955,
                            seed: int = 0) -> Tuple[np.ndarray, np.ndarray]:
    """Clustered unit vectors of low intrinsic dimension, a stand-in for real descriptors.

    ``x = w m + B (c_a + spread * s * e) + noise * eps``, then L2-normalised, where m is a common
    unit direction, B an orthonormal ``(D, latent)`` basis orthogonal to m, ``s_i = (i+1)^(-power/2)``
    a power-law spectrum, ``c_a = cluster_scale * s * g_a`` the centre of cluster a (uniform over
    ``n_clusters``), ``g_a, e ~ N(0, I_latent)``, ``eps ~ N(0, I_D)``, and w set so that m carries
    ``mean_energy`` of the expected squared norm.

    The defaults were calibrated on real Point-NN descriptors of synthetic-world cars (3,542 vehicle
    entries, 1,036 drone queries): there the mean direction holds 95.5% of the energy, the median
    pairwise cosine is 0.97, the top-1/top-5/top-32 cosines are 0.992/0.991/0.990, and brute-force
    search on a PCA projection + exact re-ranking finds 0.91/0.98/0.999 of the exact top 5 at
    32/64/128 dimensions; these vectors at the same size give 0.89/0.96/0.996 (a little harder).
    Returns ``(vectors (n, dim) float32, cluster (n,) int64)``.
    """
    rng = np.random.default_rng(seed)
    basis = np.linalg.qr(rng.standard_normal((dim, latent + 1)))[0].T.astype(np.float32)
    mean_dir, sub = basis[0], basis[1:]
    sd = ((np.arange(latent) + 1.0) ** (-power / 2.0)).astype(np.float32)
    centres = rng.standard_normal((n_clusters, latent)).astype(np.float32) * sd * np.float32(cluster_scale)
    var = float((sd.astype(np.float64) ** 2).sum() * (cluster_scale ** 2 + spread ** 2) + dim * noise ** 2)
    w = np.float32(np.sqrt(mean_energy / (1.0 - mean_energy) * var))
    assign = rng.integers(0, n_clusters, n).astype(np.int64)
    out = np.empty((n, dim), np.float32)
    for s in range(0, n, 8192):
        e = min(n, s + 8192)
        lat = centres[assign[s:e]] + np.float32(spread) * sd * rng.standard_normal((e - s, latent)).astype(np.float32)
        x = w * mean_dir[None] + lat @ sub
        if noise:
            x += np.float32(noise) * rng.standard_normal((e - s, dim)).astype(np.float32)
        x /= np.linalg.norm(x, axis=1, keepdims=True)
        out[s:e] = x
    return out, assign
