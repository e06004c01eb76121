"""Reference for the verified gate (private): :func:`verified_query_naive`, one box and one candidate
at a time, written from the gate's specification (the module docstring of
:mod:`simfuse.gate._verify`, docs/decisions.md D-11.2, D-11.3, D-11.13, D-11.16) and not from the
fast path's body (issue 26: the two shared their set-up, observation, vote and acceptance code, so
the reference could not catch a slip there).

Independent of :func:`simfuse.gate._verified.verified_query` in everything that decides an answer:
the in-box and ground tests in its own box frame (a rotation matrix), the size test per axis, the
pose as Target Simulation writes it (Eq. 5 in the scan frame, :func:`simfuse.simulation.viewpoint_angles`
and :func:`simfuse.simulation.pseudo_heading_turn`) and only then expressed in the box frame, the
§2.4 vote of :func:`simfuse.memory._retrieval.gate_naive`, the acceptance rule per query. It reuses
the signals' own references (coverage with scipy's cKDTree, free space and registration on their
numpy/scipy references) and the rule resolution (which thresholds or model apply).
"""

from __future__ import annotations

import math
from typing import Any, Optional

import numpy as np

from ..memory import SearchResult
from ..memory._retrieval import gate_naive
from ..simulation import pseudo_heading_turn, viewpoint_angles
from ._gates import VerifiedGate, default_footprint
from ._register import _register_bev_numpy, footprint_dims
from ._verify import OVERFLOW_BAND, VerifiedMatch, _coverage_kdtree, _free_space

__all__ = ["verified_query_naive"]

_GROW = 0.5  # metres beyond ``search`` around the box: the registration's region (D-11.2)


def _local(xyz: np.ndarray, box: np.ndarray) -> np.ndarray:
    """(P, 3) float64 — xyz (P, 3+) in the frame of ``box``: ``Rz(-yaw) (p - centre)``."""
    c, s = math.cos(float(box[6])), math.sin(float(box[6]))
    rot = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])
    return (np.asarray(xyz, np.float64)[:, :3] - box[:3]) @ rot.T


def _pose_world(src: Any, box: np.ndarray, tgt: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """(P, 3) float64 — the source entry posed at ``box`` by ``heading="pseudo"`` Target Simulation
    with the source's size (docs/method.md §3 steps 1-6, Eq. 5 with pitch 0): rotated about its box centre
    by the pseudo heading turn, its box's bottom face on the pseudo box's."""
    pts = np.asarray(src.points, np.float64)[:, :3]
    sbox = np.asarray(src.box, np.float64)
    d_yaw, _ = viewpoint_angles(pts, np.asarray(src.origin, np.float64), tgt if tgt.shape[0] else None, box,
                                origin, 0.0)
    turn, _ = pseudo_heading_turn(float(box[6]), float(sbox[6]), d_yaw)
    c, s = math.cos(turn), math.sin(turn)
    rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    centre = np.array([box[0], box[1], box[2] - box[5] / 2 + sbox[5] / 2])
    return (pts - sbox[:3]) @ rz.T + centre


def _accepts(g: VerifiedGate, thr: Optional[np.ndarray], model: Optional[np.ndarray], b: int, cov: np.float32,
             fs: np.float32, cos: np.float32, top1: np.float32, support: int) -> bool:
    """The acceptance rule of support bin ``b`` on one verified candidate (``_verify`` step 5, D-11.13)."""
    if model is None:
        t_cov, t_fs, t_cos = thr[b]
        return bool(cov >= t_cov and fs <= t_fs and cos >= t_cos)
    f = (float(cov), float(fs), 20.0 * (float(cos) - 0.97), 20.0 * (float(top1) - 0.97),
         math.log1p(max(float(support), 0.0)) / 5.0)
    score = model[b, 0] + sum(w * x for w, x in zip(model[b, 1:-1], f))
    return bool(score >= model[b, -1])


def verified_query_naive(memory: Any, points: np.ndarray, boxes: np.ndarray, origin: np.ndarray, config: VerifiedGate,
                         search: Optional[SearchResult] = None, thresholds: Optional[np.ndarray] = None,
                         rays: Any = None, resolved: Any = None) -> VerifiedMatch:
    """Reference for :func:`simfuse.gate._verified.verified_query` (same arguments, same answer up to
    floating-point ties; tests/test_verified_naive.py compares them).

    points: (N, 3+C) float32 — the scan; boxes: (Q, 7) float64; origin: (3,) float64 — the sensor.
    """
    from ._verified import _rule

    nq, k = boxes.shape[0], memory.config.k
    thr, model = _rule(memory, config, thresholds, resolved)
    out = dict(accepted=np.zeros(nq, bool), index=np.full(nq, -1, np.int64),
               similarity=np.full(nq, -1.0, np.float32), label=np.zeros(nq, np.int64),
               neighbours=np.full((nq, k), -1, np.int64), coverage=np.zeros(nq, np.float32),
               free_space=np.ones(nq, np.float32), support=np.zeros(nq, np.int64), shift=np.zeros((nq, 2)),
               top1_similarity=np.full(nq, -1.0, np.float32))
    if nq == 0 or len(memory) == 0:
        return VerifiedMatch(**out)
    if search is None:
        from ..descriptor import encode_crops

        enc = encode_crops(points, boxes, origin=origin, config=memory.config.descriptor)
        search = memory.search(enc.descriptors, k=config.pool, valid=enc.valid)
    labels = np.asarray(memory.labels)
    footprint = default_footprint() if config.footprint is None else config.footprint
    for i in range(nq):
        b = np.asarray(boxes[i], np.float64)
        half = b[3:6] / 2
        cand = [(int(j), float(a)) for j, a in zip(search.index[i], search.similarity[i]) if j >= 0]
        if cand:
            out["similarity"][i] = out["top1_similarity"][i] = np.float32(cand[0][1])
        loc = _local(points, b)
        inside = np.all(np.abs(loc) <= half, axis=1)
        out["support"][i] = int(inside.sum())
        ground_top = -half[2] + config.ground_margin
        observed = loc[inside & (loc[:, 2] > ground_top)]
        in_box = np.asarray(points, np.float64)[inside, :3]
        consistent = [(j, a) for j, a in cand
                      if all(abs(math.log(float(memory.boxes[j][3 + d]) / b[3 + d])) <= config.size_tol for d in range(3))]
        vote = gate_naive(np.array([[j for j, _ in consistent]], np.int64).reshape(1, -1),
                          np.array([[a for _, a in consistent]], np.float64).reshape(1, -1), labels, k,
                          -np.inf, memory.config.delta_n)
        out["neighbours"][i] = vote.neighbours[0]
        best = None  # (coverage, entry, cosine, posed points in the scan frame)
        for j, a in consistent[:config.candidates]:
            world = _pose_world(memory.instance(j), b, in_box, origin)
            cov = _coverage_kdtree(observed, _local(world, b), config.radius)
            if best is None or cov > best[0]:
                best = (cov, j, a, world)
        if best is None:
            continue
        cov, j, a, world = best
        out["coverage"][i], out["index"][i], out["similarity"][i] = cov, j, np.float32(a)
        if out["coverage"][i] > 0:
            if rays is None:
                from .._rays import scan_rays

                rays = scan_rays(points, origin)
            sbox = np.asarray(memory.boxes[j], np.float64)
            rep = np.r_[b[:2], b[2] - half[2] + sbox[5] / 2, sbox[3:6], b[6]]
            out["free_space"][i] = _free_space(world, rep, rays, 4, naive=True)[0]
        voted = int(vote.label[0])
        ok = out["coverage"][i] > 0 and voted > 0 and _accepts(
            config, thr, model, int(config.bin_of([out["support"][i]])[0]), out["coverage"][i],
            out["free_space"][i], out["similarity"][i], out["top1_similarity"][i], int(out["support"][i]))
        if not ok:
            out["index"][i] = -1
            continue
        if config.max_overflow is not None:  # D-25.10, in this reference's own box frame
            column = np.all(np.abs(loc[:, :2]) <= half[:2], axis=1)
            n_above = int(np.sum(column & (loc[:, 2] > half[2] + config.overflow_gap) & (loc[:, 2] <= half[2] + OVERFLOW_BAND)))
            n_body = len(observed)
            if n_above + n_body and n_above / (n_above + n_body) > config.max_overflow:
                out["index"][i] = -1
                continue
        out["accepted"][i], out["label"][i] = True, voted
        if config.register:
            grown = half + [config.search + _GROW, config.search + _GROW, 0.0]
            region = loc[np.all(np.abs(loc) <= grown, axis=1) & (loc[:, 2] > ground_top)]
            dims = footprint_dims(np.asarray(memory.boxes[j], np.float64)[3:6], b[3:6], footprint)
            out["shift"][i] = _register_bev_numpy(region, _local(world, b), dims, config.search)
    return VerifiedMatch(**out)
