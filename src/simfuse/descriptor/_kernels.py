"""Fused numba kernel of the Point-NN descriptor (docs/method.md §2.2); private, pure.

One object is encoded by one thread, start to finish; the ``(G, K, C)`` tensors of a stage are
never written to memory. Three ideas make it fast:

1. **Angle subtraction.** A stage's PosE argument is ``a = beta * (x_nb - x_ctr) / s / d_i``
   (``s = sx + 1e-5``, ``d_i = alpha**(i/F)``), i.e. ``a = A(nb) - A(ctr)`` with
   ``A(p) = kappa_i * x_p``, ``kappa_i = beta / (s d_i)``. So sin/cos are evaluated once per
   *point* and frequency (n values, not G*K = 12 n), into tables ``S, C: (n, 3F)``, and each
   (centre, neighbour) pair takes ``sin(a) = S_nb C_ctr - C_nb S_ctr``,
   ``cos(a) = C_nb C_ctr + S_nb S_ctr``. ``A`` and its range reduction are float64 (``|A|`` is
   ``|x_p| / s`` times larger than ``|a|``); the products add an error of a few float32 ulps of 1,
   below the float32 rounding of ``a`` in the reference for any ``|a| > 1``.
2. **Fused pooling.** For each centre the running ``max`` and ``sum`` over its neighbours are kept
   per output channel (``2C`` each, L1-resident); ``w = (e + P) * P`` is formed and folded at once.
3. **Even/odd channel layout.** Internally, features with ``C`` channels are stored evens first
   (``[f_0, f_2, ..., f_{C-2}, f_1, f_3, ...]``). With that layout, PosE channel ``2m`` (sin of
   frequency m) and ``2m+1`` (cos) of every stage, the feature channels they weigh and the output
   channels they pool into are all contiguous ranges, so every loop is unit-stride and vectorises.
   The final descriptor is put back in docs/method.md's layout.

Transcendentals (sin/cos, the exact GELU's erf) are the vectorisable float32 polynomials of
:mod:`simfuse.descriptor._math`.

fastmath is limited to ``contract`` (fused multiply-add) in the arithmetic that only feeds
values; the squared distances that decide FPS / kNN are computed without it, exactly as in
:mod:`simfuse.sampling` and the numpy reference, so all implementations pick the same points.
"""

from __future__ import annotations

import numba
import numpy as np

from ._math import _CONTRACT, _EPS, _INV_BN, _NEG_INF, _ONE, _gelu, _sincos_table
from ._neighbours import _knn, _stds
from ..sampling import _fps_kernel

__all__: list = []


@numba.njit(cache=True, fastmath=_CONTRACT, error_model="numpy")
def _pool(f, ctr, nb, s_tab, c_tab, inv_sf, y):
    """Weigh and pool (docs/method.md §2.2 steps 4-6) into ``y: (G, 2C)``, even/odd layout.

    f: (n, C) float32, even/odd layout (h = C/2: ``f[:, :h]`` spec channels 0, 2, ...,
    ``f[:, h:]`` channels 1, 3, ...). Spec output channel 2m (sin of PosE frequency m, m < C)
    weighs e_{2m} = f^[m] for m < h, f_ctr[m - h] otherwise; channel 2m + 1 (cos) weighs
    f^[h + m] for m < h, f_ctr[m] otherwise; they pool into ``y[:, m]`` and ``y[:, C + m]``.
    ``sin(a) = S_nb C_ctr - C_nb S_ctr``, ``cos(a) = C_nb C_ctr + S_nb S_ctr`` from the tables.
    Neighbours are folded four at a time (fewer accumulator loads/stores), the rest one by one.
    """
    g_n, kk = nb.shape
    c_in = f.shape[1]
    h = c_in // 2
    mx = np.empty(2 * c_in, dtype=np.float32)
    sm = np.empty(2 * c_in, dtype=np.float32)
    mx_s = mx[:c_in]
    mx_c = mx[c_in:]
    sm_s = sm[:c_in]
    sm_c = sm[c_in:]
    mx_s2 = mx_s[h:]
    mx_c2 = mx_c[h:]
    sm_s2 = sm_s[h:]
    sm_c2 = sm_c[h:]
    kf = np.float32(kk)
    for g in range(g_n):
        c = ctr[g]
        fc = f[c]
        fc_lo = fc[:h]
        fc_hi = fc[h:]
        sc = s_tab[c]
        cc = c_tab[c]
        sc_hi = sc[h:]
        cc_hi = cc[h:]
        for ch in range(2 * c_in):
            mx[ch] = _NEG_INF
            sm[ch] = 0.0
        j = 0
        while j + 4 <= kk:
            q0 = nb[g, j + 0]
            fr0 = f[q0]
            sr0 = s_tab[q0]
            cr0 = c_tab[q0]
            q1 = nb[g, j + 1]
            fr1 = f[q1]
            sr1 = s_tab[q1]
            cr1 = c_tab[q1]
            q2 = nb[g, j + 2]
            fr2 = f[q2]
            sr2 = s_tab[q2]
            cr2 = c_tab[q2]
            q3 = nb[g, j + 3]
            fr3 = f[q3]
            sr3 = s_tab[q3]
            cr3 = c_tab[q3]
            for m in range(h):
                a = cc[m]
                b = sc[m]
                fl = fc_lo[m]
                fh = fc_hi[m]
                s0 = sr0[m]
                c0 = cr0[m]
                ps0 = s0 * a - c0 * b
                pc0 = c0 * a + s0 * b
                s1 = sr1[m]
                c1 = cr1[m]
                ps1 = s1 * a - c1 * b
                pc1 = c1 * a + s1 * b
                s2 = sr2[m]
                c2 = cr2[m]
                ps2 = s2 * a - c2 * b
                pc2 = c2 * a + s2 * b
                s3 = sr3[m]
                c3 = cr3[m]
                ps3 = s3 * a - c3 * b
                pc3 = c3 * a + s3 * b
                u0 = ((fr0[m] - fl) * inv_sf + ps0) * ps0
                u1 = ((fr1[m] - fl) * inv_sf + ps1) * ps1
                u2 = ((fr2[m] - fl) * inv_sf + ps2) * ps2
                u3 = ((fr3[m] - fl) * inv_sf + ps3) * ps3
                t = mx_s[m]
                t = u0 if u0 > t else t
                t = u1 if u1 > t else t
                t = u2 if u2 > t else t
                mx_s[m] = u3 if u3 > t else t
                sm_s[m] += (u0 + u1) + (u2 + u3)
                u0 = ((fr0[h + m] - fh) * inv_sf + pc0) * pc0
                u1 = ((fr1[h + m] - fh) * inv_sf + pc1) * pc1
                u2 = ((fr2[h + m] - fh) * inv_sf + pc2) * pc2
                u3 = ((fr3[h + m] - fh) * inv_sf + pc3) * pc3
                t = mx_c[m]
                t = u0 if u0 > t else t
                t = u1 if u1 > t else t
                t = u2 if u2 > t else t
                mx_c[m] = u3 if u3 > t else t
                sm_c[m] += (u0 + u1) + (u2 + u3)
            for m in range(c_in - h):
                a = cc_hi[m]
                b = sc_hi[m]
                fl = fc_lo[m]
                fh = fc_hi[m]
                s0 = sr0[h + m]
                c0 = cr0[h + m]
                ps0 = s0 * a - c0 * b
                pc0 = c0 * a + s0 * b
                s1 = sr1[h + m]
                c1 = cr1[h + m]
                ps1 = s1 * a - c1 * b
                pc1 = c1 * a + s1 * b
                s2 = sr2[h + m]
                c2 = cr2[h + m]
                ps2 = s2 * a - c2 * b
                pc2 = c2 * a + s2 * b
                s3 = sr3[h + m]
                c3 = cr3[h + m]
                ps3 = s3 * a - c3 * b
                pc3 = c3 * a + s3 * b
                u0 = (fl + ps0) * ps0
                u1 = (fl + ps1) * ps1
                u2 = (fl + ps2) * ps2
                u3 = (fl + ps3) * ps3
                t = mx_s2[m]
                t = u0 if u0 > t else t
                t = u1 if u1 > t else t
                t = u2 if u2 > t else t
                mx_s2[m] = u3 if u3 > t else t
                sm_s2[m] += (u0 + u1) + (u2 + u3)
                u0 = (fh + pc0) * pc0
                u1 = (fh + pc1) * pc1
                u2 = (fh + pc2) * pc2
                u3 = (fh + pc3) * pc3
                t = mx_c2[m]
                t = u0 if u0 > t else t
                t = u1 if u1 > t else t
                t = u2 if u2 > t else t
                mx_c2[m] = u3 if u3 > t else t
                sm_c2[m] += (u0 + u1) + (u2 + u3)
            j += 4
        while j < kk:
            q0 = nb[g, j + 0]
            fr0 = f[q0]
            sr0 = s_tab[q0]
            cr0 = c_tab[q0]
            for m in range(h):
                a = cc[m]
                b = sc[m]
                fl = fc_lo[m]
                fh = fc_hi[m]
                s0 = sr0[m]
                c0 = cr0[m]
                ps0 = s0 * a - c0 * b
                pc0 = c0 * a + s0 * b
                u0 = ((fr0[m] - fl) * inv_sf + ps0) * ps0
                t = mx_s[m]
                mx_s[m] = u0 if u0 > t else t
                sm_s[m] += u0
                u0 = ((fr0[h + m] - fh) * inv_sf + pc0) * pc0
                t = mx_c[m]
                mx_c[m] = u0 if u0 > t else t
                sm_c[m] += u0
            for m in range(c_in - h):
                a = cc_hi[m]
                b = sc_hi[m]
                fl = fc_lo[m]
                fh = fc_hi[m]
                s0 = sr0[h + m]
                c0 = cr0[h + m]
                ps0 = s0 * a - c0 * b
                pc0 = c0 * a + s0 * b
                u0 = (fl + ps0) * ps0
                t = mx_s2[m]
                mx_s2[m] = u0 if u0 > t else t
                sm_s2[m] += u0
                u0 = (fh + pc0) * pc0
                t = mx_c2[m]
                mx_c2[m] = u0 if u0 > t else t
                sm_c2[m] += u0
            j += 1
        yg = y[g]
        for ch in range(2 * c_in):
            yg[ch] = _gelu((mx[ch] + sm[ch] / kf) * _INV_BN)


@numba.njit(cache=True, error_model="numpy")
def _encode_one(xyz, embed_dim, n_stages, k, beta, dims, out):
    """Descriptor of one object into ``out: (embed_dim * 2**n_stages,) float32`` (spec layout).

    xyz: (n, 3) float32 — centred points. dims: (n_stages + 1, F_max) float32 — row 0 the raw
    embedding's ``alpha**(i/F_0)``, row s stage s's (only the first ``F_s`` entries are used).
    """
    n = xyz.shape[0]
    xs = np.ascontiguousarray(xyz[:, 0])
    ys = np.ascontiguousarray(xyz[:, 1])
    zs = np.ascontiguousarray(xyz[:, 2])
    c = embed_dim
    h = c // 2
    # raw embedding PosE(xyz, embed_dim): sin -> channels [0, h), cos -> [h, c) (even/odd layout)
    f = np.empty((n, c), dtype=np.float32)
    kappa = np.float64(beta) / dims[0, :c // 6].astype(np.float64)
    _sincos_table(xs, ys, zs, kappa, f[:, :h], f[:, h:])
    min_d = np.empty(n, dtype=np.float32)
    for s in range(n_stages):
        g_n = n // 2
        kk = min(k, n)
        ctr = np.empty(g_n, dtype=np.int64)
        nb = np.empty((g_n, kk), dtype=np.int64)
        _fps_kernel(xs, ys, zs, g_n, ctr, min_d)
        _knn(xs, ys, zs, ctr, kk, nb, min_d)
        sx, sf = _stds(xs, ys, zs, f, ctr, nb)
        inv_sf = _ONE / (sf + _EPS)
        # A(p) = kappa_i * x_p with kappa_i = beta / ((sx + eps) * alpha**(i/F)), F = C/3
        kappa = np.float64(beta) / (np.float64(sx + _EPS) * dims[s + 1, :c // 3].astype(np.float64))
        s_tab = np.empty((n, c), dtype=np.float32)
        c_tab = np.empty((n, c), dtype=np.float32)
        _sincos_table(xs, ys, zs, kappa, s_tab, c_tab)
        y = np.empty((g_n, 2 * c), dtype=np.float32)
        _pool(f, ctr, nb, s_tab, c_tab, inv_sf, y)
        xs = xs[ctr]
        ys = ys[ctr]
        zs = zs[ctr]
        f = y
        n = g_n
        c = 2 * c
    # global max + mean, L2 normalisation, back to the spec's interleaved layout
    h = c // 2
    nrm = 0.0
    for ch in range(c):
        m = f[0, ch]
        t = np.float32(0.0)
        for p in range(n):
            v = f[p, ch]
            m = v if v > m else m
            t += v
        z = m + t / np.float32(n)
        out[2 * ch if ch < h else 2 * (ch - h) + 1] = z
        nrm += np.float64(z) * np.float64(z)
    if nrm > 0.0:
        inv = np.float32(1.0 / np.sqrt(nrm))
        for ch in range(c):
            out[ch] = out[ch] * inv


@numba.njit(cache=True, parallel=True, nogil=True, error_model="numpy")
def _encode_batch(points, embed_dim, n_stages, k, beta, dims, out):
    """``points: (B, n, 3) float32`` (centred) -> ``out: (B, D) float32``, parallel over objects."""
    for b in numba.prange(points.shape[0]):
        _encode_one(points[b], embed_dim, n_stages, k, beta, dims, out[b])


def dim_table(embed_dim: int, n_stages: int, alpha: float) -> np.ndarray:
    """``(n_stages + 1, F_max) float32``: row s holds ``alpha**(i / F_s)`` (float32, as the
    reference) for i < F_s, with ``F_0 = embed_dim // 6`` (raw) and ``F_s = embed_dim * 2**s // 6``."""
    fs = [embed_dim // 6] + [(embed_dim << s) // 6 for s in range(1, n_stages + 1)]
    tab = np.ones((n_stages + 1, max(fs)), dtype=np.float32)
    for s, nf in enumerate(fs):
        i = np.arange(nf, dtype=np.float32)
        tab[s, :nf] = np.float32(alpha) ** (i / np.float32(nf))
    return tab
