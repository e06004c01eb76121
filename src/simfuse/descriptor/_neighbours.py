"""Numba kernels of one Point-NN stage's grouping (private, pure; docs/method.md §2.2): :func:`_knn`,
the ``k`` nearest points of each centre (ties to the lowest index, squared distances without
fastmath, as in :mod:`simfuse.sampling` and the numpy reference), and :func:`_stds`, the
per-object standard deviations of a stage's relative coordinates and features. Called by the
fused encoder in :mod:`simfuse.descriptor._kernels`."""

from __future__ import annotations

import numba
import numpy as np

from ._math import _CONTRACT

__all__: list = []


@numba.njit(cache=True, error_model="numpy")
def _knn(xs, ys, zs, ctr, kk, nb, dist):
    """``nb[g, :kk]`` = the kk nearest points to point ``ctr[g]``, ties to the lowest index (the
    first kk of a stable sort by squared distance; order within the row is by index).

    Squared distances ``(dx*dx + dy*dy) + dz*dz`` in float32, as :mod:`simfuse.sampling` (no
    fastmath: no contraction), into ``dist: (>= n,)`` scratch. Non-negative float32 values order
    like their int32 bit patterns. The selection avoids data-dependent branches in its O(n)
    loops: an upper bound T0 of the kk-th smallest (the largest of the minima of kk residue
    classes: kk points lie at or below it); the candidates at or below T0 compacted in index order
    (typically a fifth of the points); the kk-th smallest among them by bisection over bit
    patterns with vectorised counts; then the points below it and the first ones equal to it.
    """
    n = xs.shape[0]
    d = dist[:n]
    bits = d.view(np.int32)
    gmin = np.empty(kk, dtype=np.int32)
    cand = np.empty(n + 1, dtype=np.int64)
    cbits = np.empty(n + 1, dtype=np.int32)
    big = np.int32(2147483647)
    for g in range(ctr.shape[0]):
        c = ctr[g]
        cx = xs[c]
        cy = ys[c]
        cz = zs[c]
        for i in range(n):
            dx = xs[i] - cx
            dy = ys[i] - cy
            dz = zs[i] - cz
            d[i] = dx * dx + dy * dy + dz * dz
        for r in range(kk):
            gmin[r] = big
        for b in range(0, n, kk):
            blk = bits[b:b + kk]
            for r in range(blk.shape[0]):
                gmin[r] = min(gmin[r], blk[r])
        hi = gmin[0]
        for r in range(kk):
            hi = max(hi, gmin[r])
        m = 0
        for i in range(n):
            bi = bits[i]
            cand[m] = i
            cbits[m] = bi
            m += bi <= hi
        cb = cbits[:m]
        lo = np.int32(-1)  # invariant: count(cb <= lo) < kk <= count(cb <= hi)
        while hi - lo > 1:
            mid = np.int32(lo + ((hi - lo) >> 1))
            cnt = np.int32(0)
            for i in range(m):
                cnt += np.int32(1) if cb[i] <= mid else np.int32(0)
            if cnt >= kk:
                hi = mid
            else:
                lo = mid
        row = nb[g]
        cnt = 0
        for i in range(m):  # strictly below the kk-th smallest: fewer than kk of them
            if cb[i] < hi:
                row[cnt] = cand[i]
                cnt += 1
        for i in range(m):  # then ties at the kk-th smallest, lowest index first
            if cnt < kk and cb[i] == hi:
                row[cnt] = cand[i]
                cnt += 1


@numba.njit(cache=True, fastmath=_CONTRACT, error_model="numpy")
def _stds(xs, ys, zs, f, ctr, nb):
    """Unbiased std's of ``x_nb - x_ctr`` and ``f_nb - f_ctr`` over all (centre, neighbour,
    channel) of the object (docs/method.md §2.2 step 3), float64 sums; returns (sx, sf) float32.

    Per centre the K neighbours are summed per channel in float32, then added in float64.
    """
    g_n, kk = nb.shape
    c_in = f.shape[1]
    sx1 = 0.0
    sx2 = 0.0
    acc1 = np.zeros(c_in, dtype=np.float64)
    acc2 = np.zeros(c_in, dtype=np.float64)
    t1 = np.empty(c_in, dtype=np.float32)
    t2 = np.empty(c_in, dtype=np.float32)
    for g in range(g_n):
        c = ctr[g]
        fc = f[c]
        t1[:] = 0.0
        t2[:] = 0.0
        for j in range(kk):
            p = nb[g, j]
            dx = np.float64(xs[p] - xs[c])
            dy = np.float64(ys[p] - ys[c])
            dz = np.float64(zs[p] - zs[c])
            sx1 += dx + dy + dz
            sx2 += dx * dx + dy * dy + dz * dz
        j = 0
        while j + 4 <= kk:  # four neighbours per sweep over the channels
            fp = f[nb[g, j]]
            fq = f[nb[g, j + 1]]
            fr = f[nb[g, j + 2]]
            fs = f[nb[g, j + 3]]
            for ch in range(c_in):
                v = fc[ch]
                a = fp[ch] - v
                b = fq[ch] - v
                e = fr[ch] - v
                u = fs[ch] - v
                t1[ch] += (a + b) + (e + u)
                t2[ch] += (a * a + b * b) + (e * e + u * u)
            j += 4
        while j < kk:
            fp = f[nb[g, j]]
            for ch in range(c_in):
                a = fp[ch] - fc[ch]
                t1[ch] += a
                t2[ch] += a * a
            j += 1
        for ch in range(c_in):
            acc1[ch] += t1[ch]
            acc2[ch] += t2[ch]
    n_x = 3.0 * g_n * kk
    var_x = max((sx2 - sx1 * sx1 / n_x) / (n_x - 1.0), 0.0)
    s1 = 0.0
    s2 = 0.0
    for ch in range(c_in):
        s1 += acc1[ch]
        s2 += acc2[ch]
    n_f = 1.0 * g_n * kk * c_in
    var_f = max((s2 - s1 * s1 / n_f) / (n_f - 1.0), 0.0)
    return np.float32(np.sqrt(var_x)), np.float32(np.sqrt(var_f))
