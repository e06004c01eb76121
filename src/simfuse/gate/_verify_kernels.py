"""numba kernels behind the verified gate (private, pure; :mod:`simfuse.gate._verify` holds the
public functions and their references, :mod:`simfuse.gate._verified` the loop over boxes).

Each kernel repeats its reference's floating-point operations in the same order (box-frame
rotations, cKDTree's x, y, z squared-distance sum, numpy's pairwise summation of a row), so the
fast gate gives the same answers as the numpy one it replaced (docs/decisions.md D-11.10).
"""

from __future__ import annotations

import math

import numba
import numpy as np

from .._rays_kernels import _cell_of, _grid_build, _sq3

__all__ = []  # private kernels only

_PI = math.pi
_TWO_PI = 2.0 * math.pi


@numba.njit(cache=True, nogil=True)
def _wrap(a):  # pragma: no cover - numba
    """``simfuse._angles.wrap_angle1``: numba's float ``%`` follows Python's (the sign of the
    divisor; tested against it), then -pi -> pi."""
    w = (a + _PI) % _TWO_PI - _PI
    return _PI if w == -_PI else w


@numba.njit(cache=True, nogil=True)
def _coverage_count(obs, posed, radius):  # pragma: no cover - numba
    """Rows of ``obs`` (O, 3) within ``radius`` of a row of ``posed`` (P, 3): the posed points are
    gridded (cell >= radius), each observed point looks in its 27 neighbouring cells and stops at
    the first posed point close enough (the reference queries cKDTree(posed) with ``obs``)."""
    o = obs.shape[0]
    if o == 0 or posed.shape[0] == 0:
        return 0
    lo, h, nx, ny, nz, start, order = _grid_build(posed, radius * (1.0 + 1e-6))
    n = 0
    for i in range(o):
        ox, oy, oz = obs[i, 0], obs[i, 1], obs[i, 2]
        cx = _cell_of(ox, lo[0], h, nx)
        cy = _cell_of(oy, lo[1], h, ny)
        cz = _cell_of(oz, lo[2], h, nz)
        hit = False
        for gx in range(max(cx - 1, 0), min(cx + 1, nx - 1) + 1):
            for gy in range(max(cy - 1, 0), min(cy + 1, ny - 1) + 1):
                for gz in range(max(cz - 1, 0), min(cz + 1, nz - 1) + 1):
                    c = (gx * ny + gy) * nz + gz
                    for t in range(start[c], start[c + 1]):
                        j = order[t]
                        if math.sqrt(_sq3(ox, oy, oz, posed[j, 0], posed[j, 1], posed[j, 2])) <= radius:
                            hit = True
                            break
                    if hit:
                        break
                if hit:
                    break
            if hit:
                break
        if hit:
            n += 1
    return n


@numba.njit(cache=True, nogil=True)
def _coverage_kernel(obs, posed, radius):  # pragma: no cover - numba
    """Number of rows of ``obs`` (O, 3) within ``radius`` of a row of ``posed`` (P, 3)."""
    return _coverage_count(obs, posed, radius)


@numba.njit(cache=True, nogil=True)
def _pose_cover_kernel(src, off, sbox, sorig, at, box, obs, radius):  # pragma: no cover - numba
    """Pose candidates ``c`` (source xyz ``src[off[c]:off[c + 1]]``, boxes ``sbox``, origins
    ``sorig``) at ``box`` as :func:`~simfuse.gate._verify.view_flip` and
    :func:`~simfuse.gate._verify.pose_in_box_frame` do, and count the observed points
    (``obs``, box frame) each explains. ``at``: azimuth of the target median from the target
    origin. Candidates after one that explains every observed point are skipped (a later one
    cannot beat it: ties keep the first). Returns ``(count (C,), flip (C,), posed (S, 3), done)``;
    only the first ``done`` candidates were scored."""
    nc = off.shape[0] - 1
    cnt = np.zeros(nc, np.int64)
    flips = np.zeros(nc, np.bool_)
    posed = np.empty((src.shape[0], 3))
    o = obs.shape[0]
    done = nc
    for ci in range(nc):
        a, b = off[ci], off[ci + 1]
        mu0 = np.median(src[a:b, 0])
        mu1 = np.median(src[a:b, 1])
        d_yaw = _wrap(at - math.atan2(mu1 - sorig[ci, 1], mu0 - sorig[ci, 0]))
        turn = _wrap(box[6] - sbox[ci, 6])
        flip = _wrap(turn + _PI)
        fl = abs(_wrap(turn - d_yaw)) > abs(_wrap(flip - d_yaw))
        flips[ci] = fl
        cs = math.cos(sbox[ci, 6])
        sn = math.sin(sbox[ci, 6])
        lift = (sbox[ci, 5] - box[5]) / 2.0
        for i in range(a, b):
            d0 = src[i, 0] - sbox[ci, 0]
            d1 = src[i, 1] - sbox[ci, 1]
            l0 = cs * d0 + sn * d1
            l1 = -sn * d0 + cs * d1
            if fl:
                l0 = l0 * -1.0
                l1 = l1 * -1.0
            posed[i, 0] = l0
            posed[i, 1] = l1
            posed[i, 2] = (src[i, 2] - sbox[ci, 2]) + lift
        if o > 0:
            cnt[ci] = _coverage_count(obs, posed[a:b], radius)
            if cnt[ci] == o:
                done = ci + 1
                break
    return cnt, flips, posed, done


@numba.njit(cache=True, nogil=True)
def _pairwise_block(a, lo, n):  # pragma: no cover - numba
    """numpy's pairwise summation of a block of ``n <= 128`` values (8 running sums)."""
    if n < 8:
        res = 0.0
        for i in range(n):
            res += a[lo + i]
        return res
    r0, r1, r2, r3 = a[lo], a[lo + 1], a[lo + 2], a[lo + 3]
    r4, r5, r6, r7 = a[lo + 4], a[lo + 5], a[lo + 6], a[lo + 7]
    i = 8
    while i < n - (n % 8):
        r0 += a[lo + i]
        r1 += a[lo + i + 1]
        r2 += a[lo + i + 2]
        r3 += a[lo + i + 3]
        r4 += a[lo + i + 4]
        r5 += a[lo + i + 5]
        r6 += a[lo + i + 6]
        r7 += a[lo + i + 7]
        i += 8
    res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
    while i < n:
        res += a[lo + i]
        i += 1
    return res


@numba.njit(cache=True, nogil=True)
def _hand_down(st_left, st_state, top, v):  # pragma: no cover - numba
    """Give a finished half's sum ``v`` to its parent frame ``top``: the left half is kept, the
    right one added to it (``left + right``, numpy's order)."""
    if st_state[top] == 0:
        st_left[top] = v
        st_state[top] = 1
    else:
        st_left[top] = st_left[top] + v
        st_state[top] = 2


@numba.njit(cache=True, nogil=True)
def _pairwise_sum(a, lo, n):  # pragma: no cover - numba
    """numpy's pairwise summation of ``a[lo:lo + n]`` (what ``ndarray.sum`` does along a contiguous
    row: blocks of <= 128 values with 8 running sums, halved above that, the halves a multiple of
    8 long), so sums equal numpy's bit for bit. Iterative (numba's cache mishandles recursion):
    the split tree is walked depth first with an explicit stack, each node's value combined as
    ``left + right`` once both are known."""
    if n <= 128:
        return _pairwise_block(a, lo, n)
    # depth <= log2(n / 128) + 1; 64 levels is far beyond any array
    st_lo = np.empty(128, np.int64)
    st_n = np.empty(128, np.int64)
    st_state = np.empty(128, np.int64)  # 0: left pending, 1: right pending, 2: both done
    st_left = np.empty(128)
    top = 0
    st_lo[0], st_n[0], st_state[0] = lo, n, 0
    result = 0.0
    while top >= 0:
        nn = st_n[top]
        if nn <= 128:
            v = _pairwise_block(a, st_lo[top], nn)
            top -= 1
            if top < 0:
                result = v
                break
            _hand_down(st_left, st_state, top, v)
            continue
        n2 = nn // 2
        n2 -= n2 % 8
        if st_state[top] == 0:
            st_lo[top + 1], st_n[top + 1], st_state[top + 1] = st_lo[top], n2, 0
            top += 1
        elif st_state[top] == 1:
            st_lo[top + 1], st_n[top + 1], st_state[top + 1] = st_lo[top] + n2, nn - n2, 0
            top += 1
        else:
            v = st_left[top]
            top -= 1
            if top < 0:
                result = v
                break
            _hand_down(st_left, st_state, top, v)
    return result


@numba.njit(cache=True, nogil=True)
def _register_scores_kernel(rx, ry, occ, half, n0, n1, dims, shifts, step, cap, lam, dist):  # pragma: no cover
    """Score of each BEV shift (:func:`~simfuse.gate._verify.register_bev`): ``rx, ry`` the
    region points, ``occ`` the (n0, n1) occupancy grid of the posed points, ``dist`` a (n0, n1)
    cache of capped grid distances (negative = not computed yet; filled as needed)."""
    r_n = rx.shape[0]
    s_n = shifts.shape[0]
    out = np.empty(s_n)
    vals = np.empty(r_n)
    w = int(math.ceil(cap / step))  # cells: an occupied cell farther than this is beyond the cap
    hx, hy = dims[0] / 2, dims[1] / 2
    for si in range(s_n):
        cnt = 0
        for p in range(r_n):
            qx = rx[p] - shifts[si, 0]
            qy = ry[p] - shifts[si, 1]
            if abs(qx) <= hx and abs(qy) <= hy:
                cnt += 1
                jx = min(max(np.rint((qx + half[0]) / step), 0.0), n0 - 1.0)
                jy = min(max(np.rint((qy + half[1]) / step), 0.0), n1 - 1.0)
                ix, iy = int(jx), int(jy)
                d = dist[ix, iy]
                if d < 0:
                    best = -1
                    for gx in range(max(ix - w, 0), min(ix + w, n0 - 1) + 1):
                        for gy in range(max(iy - w, 0), min(iy + w, n1 - 1) + 1):
                            if occ[gx, gy]:
                                e = (gx - ix) * (gx - ix) + (gy - iy) * (gy - iy)
                                if best < 0 or e < best:
                                    best = e
                    # scipy's exact EDT: sqrt of the integer squared cell distance, times the step
                    d = cap if best < 0 else min(math.sqrt(float(best)) * step, cap)
                    dist[ix, iy] = d
                vals[p] = d
            else:
                vals[p] = 0.0
        if cnt > 0:
            mean = _pairwise_sum(vals, 0, r_n) / cnt
        else:
            mean = np.inf
        out[si] = mean - lam * cnt / max(r_n, 1)
    return out
