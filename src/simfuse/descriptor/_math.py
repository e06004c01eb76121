"""Vectorisable float32 transcendentals for the descriptor kernel (docs/method.md §2.2); private.

numba here has no SVML, so ``np.sin`` / ``math.erf`` in a loop are libm calls that block
vectorisation (~6-9 ns per sin+cos pair). These are branch-free polynomials instead:

- sin/cos of a float64 argument: reduction by pi/2 in float64 (``q = round(a 2/pi)``,
  ``r = a - q pi/2``; error <= ``|a| 2**-52``), then odd degree-7 / even degree-8 float32
  polynomials on ``[-pi/4, pi/4]`` and the quadrant's swap and signs. The coefficients were fitted
  for this module (Lawson-weighted least squares on Chebyshev nodes, i.e. near-minimax; model
  error 4e-9 relative for sin, 5e-11 for cos); measured error ~1e-7 against float64 sin/cos.
- erf for the exact GELU: ``erf(z) = z P(z^2) / Q(z^2)`` on ``|z| <= 4`` (clamped beyond, where
  erf rounds to +-1 in float32), degrees 6/5, fitted the same way (model error 2e-9; 4e-7 when
  evaluated in float32).

Functions marked ``inline="always"`` are inlined by numba into their callers and take the
callers' fastmath flags; callers use only ``contract`` (fused multiply-add), never reassociation.
"""

from __future__ import annotations

import numba
import numpy as np

__all__: list = []

_f32 = np.float32
_CONTRACT = {"contract"}  # fused multiply-add only

_TWO_OVER_PI = 0.6366197723675814
_PIO2 = 1.5707963267948966
_ROUND_MAGIC = 6755399441055744.0  # 1.5 * 2**52: (x + M) - M rounds x to an integer, |x| < 2**51
# sin(r) = r + r^3 (S0 + S1 r^2 + S2 r^4); cos(r) = 1 + r^2 (C0 + C1 r^2 + C2 r^4 + C3 r^6)
_S0 = _f32(-0.16666655)
_S1 = _f32(0.00833216)
_S2 = _f32(-0.00019515)
_C0 = _f32(-4.99999997e-01)
_C1 = _f32(4.16666233e-02)
_C2 = _f32(-1.38867638e-03)
_C3 = _f32(2.43904506e-05)
# erf(z) = z * (P0 + P1 t + ... + P6 t^6) / (1 + Q1 t + ... + Q5 t^5), t = z^2, |z| <= 4
_EP0 = _f32(1.12837918e+00)
_EP1 = _f32(1.84568832e-01)
_EP2 = _f32(5.43803137e-02)
_EP3 = _f32(3.84257194e-03)
_EP4 = _f32(3.85489998e-04)
_EP5 = _f32(4.85737925e-06)
_EP6 = _f32(-1.40491836e-08)
_EQ1 = _f32(4.96903430e-01)
_EQ2 = _f32(1.13826707e-01)
_EQ3 = _f32(1.54690821e-02)
_EQ4 = _f32(1.31399611e-03)
_EQ5 = _f32(6.47420457e-05)
_ERF_CLAMP = _f32(4.0)
_INV_SQRT2 = _f32(0.7071067811865476)
_HALF = _f32(0.5)
_ONE = _f32(1.0)
_EPS = _f32(1e-5)
_INV_BN = _f32(1.0 / np.sqrt(1.0 + 1e-5))  # eval-mode BatchNorm with default statistics
_NEG_INF = _f32(-np.inf)


@numba.njit(cache=True, inline="always")
def _sincos(a):
    """(sin(a), cos(a)) as float32 for a float64 ``a``, branch-free (module docstring)."""
    q = (a * _TWO_OVER_PI + _ROUND_MAGIC) - _ROUND_MAGIC
    r = np.float32(a - q * _PIO2)
    qi = np.int64(q)
    r2 = r * r
    s = r + r * r2 * (_S0 + r2 * (_S1 + r2 * _S2))
    c = _ONE + r2 * (_C0 + r2 * (_C1 + r2 * (_C2 + r2 * _C3)))
    odd = (qi & 1) != 0
    ss = c if odd else s
    cc = s if odd else c
    ss = ss * _f32(1 - (qi & 2))
    cc = cc * _f32(1 - ((qi + 1) & 2))
    return ss, cc


@numba.njit(cache=True, fastmath=_CONTRACT, error_model="numpy")
def _sincos_table(xs, ys, zs, kappa, s_tab, c_tab):
    """``s_tab[p, c*F + i], c_tab[p, c*F + i] = sin, cos(kappa[i] * coord_c[p])``.

    xs, ys, zs: (n,) float32; kappa: (F,) float64; s_tab, c_tab: (n, 3F) float32 outputs.
    """
    nf = kappa.shape[0]
    for p in range(xs.shape[0]):
        srow = s_tab[p]
        crow = c_tab[p]
        for c in range(3):
            u = np.float64(xs[p] if c == 0 else (ys[p] if c == 1 else zs[p]))
            so = srow[c * nf:(c + 1) * nf]
            co = crow[c * nf:(c + 1) * nf]
            for i in range(nf):
                s, cs = _sincos(u * kappa[i])
                so[i] = s
                co[i] = cs


@numba.njit(cache=True, inline="always")
def _gelu(x):
    """Exact-erf GELU of a float32, via the rational erf of the module docstring."""
    z = x * _INV_SQRT2
    z = z if z > -_ERF_CLAMP else -_ERF_CLAMP
    z = z if z < _ERF_CLAMP else _ERF_CLAMP
    t = z * z
    p = _EP0 + t * (_EP1 + t * (_EP2 + t * (_EP3 + t * (_EP4 + t * (_EP5 + t * _EP6)))))
    q = _ONE + t * (_EQ1 + t * (_EQ2 + t * (_EQ3 + t * (_EQ4 + t * _EQ5))))
    return _HALF * x * (_ONE + z * p / q)
