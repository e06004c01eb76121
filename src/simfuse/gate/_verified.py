"""The verified gate over a whole scan (private; :mod:`simfuse.gate._verify` has the model and the
geometry, :meth:`simfuse.gate.VerifiedGate.query` and :func:`simfuse.repair_scan` are the public
entries; :mod:`simfuse.gate._verified_naive` is the independent reference)."""

from __future__ import annotations

import math
import warnings
from typing import Any, NamedTuple, Optional

import numpy as np

from ..memory import SearchResult
from ..memory import _retrieval as _r
from ._gates import VerifiedGate, default_footprint
from ._logistic import BUILTIN_LOGISTIC, features as logistic_features
from ._register import footprint_dims, register_bev
from ._verify import BUILTIN_THRESHOLDS, VerifiedMatch, free_space, from_box_frame, overflow_share, to_box_frame
from ._verify_kernels import _pose_cover_kernel
from .._median import median
from ..boxes import _points_in_boxes_mask_checked

__all__ = ["resolve_thresholds", "resolve_logistic", "resolve_rule", "verified_query", "verified_query_naive"]


def resolve_thresholds(memory: Any, config: VerifiedGate, depth: int = 0) -> np.ndarray:
    """``(n_bins, 3)`` float64 ``(coverage, free_space, cosine)`` thresholds for ``config`` on ``memory``
    (rules in :attr:`VerifiedGate.thresholds`)."""
    t = config.thresholds
    if not isinstance(t, str):
        return np.asarray(t, np.float64)
    cal = getattr(memory, "calibration", None)
    if cal is not None:
        cal.check_compatible(memory, config)
        return np.asarray(cal.thresholds, np.float64)
    if t == "calibration":
        raise ValueError("memory: has no gate calibration, but config.thresholds='calibration' requires one; "
                         "call memory = simfuse.gate.calibrate(memory, source_frames) (and save it), pass explicit thresholds, "
                         "or use the paper's gate (gate=PaperGate())")
    if config.bins != VerifiedGate().bins:
        raise ValueError(f"memory: has no gate calibration and config.bins={config.bins} differ from the bins of "
                         f"the built-in thresholds {VerifiedGate().bins}; calibrate the memory or pass thresholds")
    warnings.warn("ObjectMemory has no gate calibration: the verified gate uses the built-in thresholds measured on "
                  "the synthetic world (simfuse.memory.BUILTIN_THRESHOLDS); call simfuse.gate.calibrate(memory, source_frames) "
                  "to fit them to your source data", UserWarning, stacklevel=4 + depth)
    return np.asarray(BUILTIN_THRESHOLDS, np.float64)


def resolve_logistic(memory: Any, config: VerifiedGate, depth: int = 0) -> np.ndarray:
    """``(n_bins, 7)`` float64 per-bin logistic models ``(b, w_1 .. w_5, t)`` for ``rule="logistic"``
    (:mod:`simfuse.gate._logistic`): the memory's calibration; without one, the same rules as
    :func:`resolve_thresholds` (``"calibration"`` raises, ``"auto"`` warns and uses
    :data:`BUILTIN_LOGISTIC`); a calibration stored before the model existed raises."""
    cal = getattr(memory, "calibration", None)
    if cal is not None:
        cal.check_compatible(memory, config)
        if not cal.logistic:
            raise ValueError("calibration: holds no logistic model (it was fitted by a simfuse without "
                             "rule='logistic'); recalibrate the memory (simfuse.gate.calibrate(memory, source_frames)) or use "
                             "rule='thresholds'")
        return np.asarray(cal.logistic, np.float64)
    if config.thresholds == "calibration":
        raise ValueError("memory: has no gate calibration, but config.thresholds='calibration' requires one; "
                         "call memory = simfuse.gate.calibrate(memory, source_frames) (and save it), or use the paper's gate "
                         "(gate=PaperGate())")
    if config.bins != VerifiedGate().bins:
        raise ValueError(f"memory: has no gate calibration and config.bins={config.bins} differ from the bins of "
                         f"the built-in logistic model {VerifiedGate().bins}; calibrate the memory")
    warnings.warn("ObjectMemory has no gate calibration: the verified gate's logistic rule uses the built-in model "
                  "fitted on the synthetic world (simfuse.memory.BUILTIN_LOGISTIC); call "
                  "simfuse.gate.calibrate(memory, source_frames) to fit it to your source data", UserWarning, stacklevel=4 + depth)
    return np.asarray(BUILTIN_LOGISTIC, np.float64)


def resolve_rule(memory: Any, config: VerifiedGate, depth: int = 0):
    """``(thresholds, model)`` of :func:`verified_query` for ``config`` on ``memory``, resolved once
    (:func:`resolve_logistic` for ``rule="logistic"``, else :func:`resolve_thresholds`; the other is
    None), so that a caller repairing many scans (:func:`simfuse.repair_frames`, its worker threads)
    warns or raises once, from its own thread. Call it from the function whose caller the fallback
    warning should name (its stacklevel counts this helper)."""
    if config.rule == "logistic":
        return None, resolve_logistic(memory, config, depth)
    return resolve_thresholds(memory, config, depth), None


def _rule(memory: Any, config: VerifiedGate, thresholds: Optional[np.ndarray], resolved: Any):
    """``(thresholds, model)`` of one :func:`verified_query` call: ``resolved`` when given, else the
    explicit ``thresholds`` (threshold rule), else :func:`resolve_rule`. Public entry points resolve
    first (``resolved``), so that a fallback warning names their caller."""
    if resolved is not None:
        return resolved
    if thresholds is not None and config.rule != "logistic":
        return np.asarray(thresholds, np.float64), None
    return resolve_rule(memory, config)


def _entry_xyz(memory: Any, entries: np.ndarray, cache: dict):
    """``(xyz (S, 3) float64, offsets (C+1,) int64)``: the stored points of memory ``entries``,
    one after another (the same points :meth:`ObjectMemory.instance` returns, as float64)."""
    arrays = getattr(memory, "_a", None)
    flat = arrays is not None and getattr(memory, "_book", 1) is None and "points" in arrays
    parts = []
    for j in entries:
        j = int(j)
        xyz = cache.get(j)
        if xyz is None:
            if flat:  # exact storage: the stored rows themselves (instance() without its record)
                a, b = int(arrays["offsets"][j]), int(arrays["offsets"][j + 1])
                xyz = np.asarray(arrays["points"][a:b, :3], np.float64)
            else:
                xyz = np.asarray(memory.instance(j).points, np.float64)[:, :3]
            cache[j] = xyz
        parts.append(xyz)
    off = np.zeros(len(parts) + 1, np.int64)
    off[1:] = np.cumsum([q.shape[0] for q in parts])
    return np.ascontiguousarray(np.concatenate(parts)), off


def _accept(model, thr, bins, index, cov, fs, chosen_sim, top1, support, voted) -> np.ndarray:
    """(Q,) bool: step 5 of :mod:`simfuse.gate._verify` (thresholds) or the logistic rule, on a
    verified candidate (one was posed, its coverage is > 0 and the vote found a class)."""
    valid = (index >= 0) & (cov > 0) & (voted > 0)
    if model is not None:
        x = logistic_features(cov, fs, chosen_sim, top1, support)
        score = model[bins, 0] + np.einsum("qd,qd->q", x, model[bins, 1:-1])
        return valid & (score >= model[bins, -1])
    return valid & (cov >= thr[bins, 0]) & (fs <= thr[bins, 1]) & (chosen_sim >= thr[bins, 2])


def _vote(cons_idx: np.ndarray, cons_sim: np.ndarray, labels: np.ndarray, k: int, delta_n: float):
    g = _r.gate(cons_idx, cons_sim, labels, k, -np.inf, delta_n)
    return np.asarray(g.label, np.int64), np.asarray(g.neighbours, np.int64)


class _Setup(NamedTuple):
    """What :func:`verified_query` starts from."""
    idx: np.ndarray  # (Q, pool) int64 re-ranked entries, -1 padded
    sim: np.ndarray  # (Q, pool) float64 their cosines
    k: int
    labels: np.ndarray  # (N,) entry labels
    mboxes: np.ndarray  # (N, 7) entry boxes
    region_mask: Optional[np.ndarray]  # (Q, N_points) bool — points near each grown box
    state: tuple  # accepted, index, chosen_sim, top1, cov, fs, support, shift, cons_idx, cons_sim
    empty: Optional[VerifiedMatch]  # the answer when there is nothing to match


def _setup(memory: Any, points: np.ndarray, boxes: np.ndarray, origin: np.ndarray, config: VerifiedGate,
           search: Optional[SearchResult]) -> _Setup:
    nq = boxes.shape[0]
    if search is None:
        from ..descriptor import encode_crops

        enc = encode_crops(points, boxes, origin=origin, config=memory.config.descriptor)
        search = memory.search(enc.descriptors, k=config.pool, valid=enc.valid)
    idx = np.asarray(search.index, np.int64)
    sim = np.asarray(search.similarity, np.float64)
    if idx.shape[0] != nq:
        raise ValueError(f"search: expected results for {nq} boxes, got {idx.shape[0]}")
    k = memory.config.k
    labels = np.asarray(memory.labels)
    mboxes = np.asarray(memory.boxes)
    accepted = np.zeros(nq, bool)
    index = np.full(nq, -1, np.int64)
    if idx.shape[1]:
        chosen_sim = np.where(idx[:, 0] >= 0, sim[:, 0], -1.0).astype(np.float32)
    else:
        chosen_sim = np.full(nq, -1.0, np.float32)
    top1 = chosen_sim.copy()
    cov = np.zeros(nq, np.float32)
    fs = np.ones(nq, np.float32)
    support = np.zeros(nq, np.int64)
    shift = np.zeros((nq, 2), np.float64)
    cons_idx = np.full((nq, max(idx.shape[1], 1)), -1, np.int64)
    cons_sim = np.full(cons_idx.shape, -np.inf)
    state = (accepted, index, chosen_sim, top1, cov, fs, support, shift, cons_idx, cons_sim)
    if nq == 0 or len(memory) == 0:  # nothing to match: every query is "no match"
        empty = VerifiedMatch(accepted, index, np.full(nq, -1.0, np.float32), np.zeros(nq, np.int64),
                              np.full((nq, k), -1, np.int64), cov, fs, support, shift, np.full(nq, -1.0, np.float32))
        return _Setup(idx, sim, k, labels, mboxes, None, state, empty)
    grown = boxes.copy()
    grown[:, 3:5] += 2.0 * (config.search + 0.5)
    return _Setup(idx, sim, k, labels, mboxes, _points_in_boxes_mask_checked(points, grown), state, None)


def _observe(i: int, st: _Setup, points: np.ndarray, b: np.ndarray, config: VerifiedGate):
    """Box ``i``'s evidence: the grown region's points in
    the box frame, which of them stand above the ground margin, the observed in-box non-ground
    points, the in-box median (the box centre when empty) and the size-consistent candidate
    columns. Fills ``support[i]``, ``cons_idx[i]`` and ``cons_sim[i]`` of ``st.state``."""
    support, cons_idx, cons_sim = st.state[6], st.state[8], st.state[9]
    area = points[st.region_mask[i]]
    loc = to_box_frame(area, b)
    inb = (np.abs(loc[:, 0]) <= b[3] / 2) & (np.abs(loc[:, 1]) <= b[4] / 2) & (np.abs(loc[:, 2]) <= b[5] / 2)
    support[i] = int(inb.sum())
    above = (loc[:, 2] > -b[5] / 2 + config.ground_margin) & (loc[:, 2] <= b[5] / 2)
    obs = loc[inb & above]
    tmed = median(area[inb, :3].astype(np.float64), axis=0) if support[i] else b[:3]
    idx, sim = st.idx[i], st.sim[i]
    ratio = np.abs(np.log(st.mboxes[np.maximum(idx, 0), 3:6] / b[3:6])).max(axis=1)
    cons = np.nonzero((idx >= 0) & (ratio <= config.size_tol))[0]
    cons_idx[i, :cons.size] = idx[cons]
    cons_sim[i, :cons.size] = sim[cons]
    return loc, above, obs, tmed, cons


def verified_query(memory: Any, points: np.ndarray, boxes: np.ndarray, origin: np.ndarray, config: VerifiedGate,
                   search: Optional[SearchResult] = None, thresholds: Optional[np.ndarray] = None,
                   rays: Any = None, resolved: Any = None) -> VerifiedMatch:
    """The verified gate (module docstring of :mod:`simfuse.gate._verify`) for Q boxes of one scan.

    points: (N, 3+C) float32 — the scan (validated); boxes: (Q, 7) float64 (validated);
    origin: (3,) float64; search: optional precomputed :meth:`ObjectMemory.search` result with at
    least ``config.pool`` columns (else the boxes are encoded and searched here);
    thresholds: optional resolved ``(n_bins, 3)`` thresholds (else :func:`resolve_thresholds`;
    ignored with ``config.rule="logistic"``, whose model comes from :func:`resolve_logistic`);
    rays: optional :func:`simfuse._rays.scan_rays` of ``points`` (computed here when needed);
    resolved: optional :func:`resolve_rule` result for ``memory`` and ``config`` (then neither
    ``thresholds`` nor the memory's calibration is looked at again).
    """
    nq = boxes.shape[0]
    thr, model = _rule(memory, config, thresholds, resolved)
    st = _setup(memory, points, boxes, origin, config, search)
    if st.empty is not None:
        return st.empty
    idx, sim, k, labels, mboxes = st.idx, st.sim, st.k, st.labels, st.mboxes
    accepted, index, chosen_sim, top1, cov, fs, support, shift, cons_idx, cons_sim = st.state
    morigins = np.asarray(memory.origins, np.float64)
    xyz_cache: dict = {}
    posed_best = [None] * nq
    for i in range(nq):
        b = boxes[i]
        loc, above, obs, tmed, cons = _observe(i, st, points, b, config)
        if cons.size == 0:
            continue
        ents = idx[i, cons[:config.candidates]]
        src, off = _entry_xyz(memory, ents, xyz_cache)
        at = math.atan2(float(tmed[1] - origin[1]), float(tmed[0] - origin[0]))
        cnt, flips, posed_all, done = _pose_cover_kernel(src, off, mboxes[ents], morigins[ents], at, b,
                                                          np.ascontiguousarray(obs), float(config.radius))
        scores = cnt[:done] / obs.shape[0] if obs.shape[0] else np.zeros(done)
        c_best = int(np.argmax(scores))  # the first of the best: ties keep the earlier candidate
        cov[i] = scores[c_best]
        chosen_sim[i] = np.float32(sim[i, cons[c_best]])
        index[i] = ents[c_best]
        posed = posed_all[off[c_best]:off[c_best + 1]]
        posed_best[i] = (loc[above], posed)
        if cov[i] > 0:
            if rays is None:
                from .._rays import scan_rays

                rays = scan_rays(points, origin)
            src_box = mboxes[index[i]]
            rep = np.array([b[0], b[1], b[2] - b[5] / 2 + src_box[5] / 2, src_box[3], src_box[4], src_box[5], b[6]])
            fs[i] = free_space(from_box_frame(posed, b), rep, rays)[0]
    voted, neighbours = _vote(cons_idx, cons_sim, labels, k, memory.config.delta_n)
    bins = config.bin_of(support)
    accepted = _accept(model, thr, bins, index, cov, fs, chosen_sim, top1, support, voted)
    if config.max_overflow is not None and accepted.any():  # D-25.10: a vehicle's body above the box
        rows = np.nonzero(accepted)[0]
        accepted[rows] = overflow_share(points, boxes[rows], config.ground_margin,
                                        gap=config.overflow_gap) <= config.max_overflow
    if config.register:
        footprint = default_footprint() if config.footprint is None else config.footprint
        for i in np.nonzero(accepted)[0]:
            region, posed = posed_best[i]
            dims = footprint_dims(mboxes[index[i], 3:6], boxes[i, 3:6], footprint)
            shift[i] = register_bev(region, posed, dims, config.search)
    index = np.where(accepted, index, -1)
    return VerifiedMatch(accepted, index, chosen_sim.astype(np.float32), np.where(accepted, voted, 0).astype(np.int64),
                         neighbours, cov, fs, support, shift, top1.astype(np.float32))


from ._verified_naive import verified_query_naive  # noqa: E402  (the independent reference, its own module)
