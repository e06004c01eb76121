"""Self-calibrated thresholds of the verified gate, from source data alone (private; public names
used by :func:`simfuse.gate.calibrate`; the paper's stated future work, adaptive thresholds).

:func:`calibrate` turns labelled source frames into three kinds of queries against the memory,
each with the frame's own entries excluded (the object is seen "from another viewpoint": only
other frames' entries can match it):

- **positives**: every GT box, jittered like a good teacher box (centre N(0, 0.25 m) per axis, yaw
  N(0, 0.05 rad), sizes log-normal 0.05), kept when its 3D IoU to the GT box is >= 0.5;
- **mis-localised negatives**: every GT box shifted by 0.15-0.6 of its length in a random
  direction, kept when its 3D IoU to every GT box is < 0.5;
- **background negatives**: boxes of the memory's median size on clutter — seeded at a point
  outside every GT box (enlarged by 1 m) that lies at least ``ground_margin + 0.1`` m above the
  lowest 5 % of the points under the box, resting on those points, holding at least 5 points above
  the ground margin, 3D IoU <= 0.05 to every GT box.

Every query goes through the verified gate (:func:`~simfuse.gate._verified.verified_query`,
thresholds off); per support bin the ``(coverage, free_space, cosine)`` triple maximising
``TPR - negative_weight * FPR`` over a grid is kept (ties to the first in grid order: lowest
coverage, loosest free space, lowest cosine — the most permissive of equally good triples; the
free-space grid is searched from 1.0 down). A bin with fewer
than ``min_positives`` positives takes the thresholds of the nearest bin that has enough (ties
to the denser side). The same queries fit the ``rule="logistic"`` model per bin
(:mod:`simfuse.gate._logistic`; same bins, same inheritance, the score threshold by the same
objective). The result, a :class:`~simfuse.memory.GateCalibration`, is stored in the memory's manifest.

A calibration that would check nothing is refused (``ValueError``, docs/decisions.md D-23.12), from
the objective's own arithmetic: giving up one of a bin's ``n_p`` positives costs ``1 / n_p`` of
TPR and rejecting a fraction ``f`` of its negatives gains ``negative_weight * f <= negative_weight``,
so with ``n_p <= 1 / negative_weight`` no threshold that loses a positive can ever win —
``min_positives`` must exceed ``1 / negative_weight``; and a fitted bin whose thresholds reject
fewer than :data:`RESOLUTION` of the negatives that pass the candidate filter (coverage > 0),
while at least :data:`RESOLUTION` of the bin's negatives get through, accepts (almost) everything
(a filter that already stops nine in ten negatives leaves the thresholds little to check). The message gives, per bin, the positives,
negatives and thresholds and the data that would fix it: ``ceil(1 / (negative_weight *
RESOLUTION))`` positives (20 at the default weight) let the fit give up one positive for a tenth
of the negatives; the frames that would take are estimated from the bin's positives per frame.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Iterable, Optional, Tuple

import numpy as np

from ..memory import GateCalibration, SearchResult
from ..memory import _retrieval as _r
from ._logistic import features as logistic_features, fit_bins
from .._validation import check_boxes, check_int, check_points, check_positive, check_vector, make_rng
from ..boxes import iou_3d, points_in_boxes_mask

__all__ = ["fit_calibration", "COVERAGE_GRID", "FREE_SPACE_GRID", "COSINE_GRID", "RESOLUTION",
           "positives_needed"]

# Query perturbations (module docstring); chosen to match a teacher's boxes, docs/decisions.md D-11.3.
_POS_SIGMA = 0.25
_MIS_LO, _MIS_HI = 0.15, 0.6
#: Coverage thresholds tried per bin (-1 = no coverage requirement beyond > 0).
COVERAGE_GRID = tuple([-1.0] + [round(0.05 * i, 2) for i in range(13)])
#: Free-space thresholds tried per bin (1 = none).
FREE_SPACE_GRID = tuple([round(0.1 * i, 1) for i in range(1, 11)])
#: Cosine thresholds tried per bin (-1 = none).
COSINE_GRID = (-1.0, 0.95, 0.96, 0.97, 0.975, 0.98, 0.985, 0.99)
#: A fitted bin's thresholds must reject at least this fraction of the negatives that pass the
#: candidate filter (coverage > 0): below it they accept (almost) everything (D-23.12).
RESOLUTION = 0.1


def _frame_fields(f: Any, i: int):
    for name in ("points", "boxes", "origin"):
        if not hasattr(f, name):
            raise TypeError(f"frames[{i}]: expected an object with points, boxes, origin and frame_id (a "
                            f"synthetic Scene or a simfuse.repair.Frame), got {type(f).__name__} without {name!r}")
    pts = check_points(f.points, f"frames[{i}].points")
    bx = check_boxes(f.boxes, f"frames[{i}].boxes")
    org = check_vector(f.origin, f"frames[{i}].origin")
    return pts, bx, org, str(getattr(f, "frame_id", f"frame{i}"))


def _iou_max(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    if a.shape[0] == 0:
        return np.zeros(0)
    if b.shape[0] == 0:
        return np.zeros(a.shape[0])
    return np.asarray(iou_3d(a, b), np.float64).max(axis=1)


def _queries(pts: np.ndarray, gt: np.ndarray, dims: np.ndarray, rng: np.random.Generator, ground_margin: float,
             per_kind: int):
    if gt.shape[0] > per_kind:  # a seeded subset of the frame's objects: calibration time ~ frames
        gt = gt[np.sort(rng.choice(gt.shape[0], per_kind, replace=False))]
    m = gt.shape[0]
    pos = gt.copy()
    pos[:, :2] += rng.normal(0.0, _POS_SIGMA, (m, 2))
    pos[:, 3:6] *= np.exp(rng.normal(0.0, 0.05, (m, 3)))
    pos[:, 6] += rng.normal(0.0, 0.05, m)
    pos = pos[_iou_max(pos, gt) >= 0.5] if m else pos
    mis = gt.copy()
    ang = rng.uniform(0.0, 2.0 * np.pi, m)
    r = rng.uniform(_MIS_LO, _MIS_HI, m) * gt[:, 3]
    mis[:, 0] += r * np.cos(ang)
    mis[:, 1] += r * np.sin(ang)
    mis = mis[_iou_max(mis, gt) < 0.5] if m else mis
    # background: clutter seeds outside every GT box
    n_bg = max(m, 1)
    outside = ~points_in_boxes_mask(pts, np.c_[gt[:, :3], gt[:, 3:6] + 2.0, gt[:, 6:7]]).any(axis=0) if m \
        else np.ones(pts.shape[0], bool)
    cand = np.nonzero(outside)[0]
    bg = np.zeros((0, 7))
    if cand.size:
        seeds = rng.choice(cand, size=min(cand.size, 20 * n_bg), replace=False)
        yaw = rng.uniform(-np.pi, np.pi, seeds.size)
        tall = np.c_[pts[seeds, :2], pts[seeds, 2], np.tile([dims[0], dims[1], 40.0], (seeds.size, 1)), yaw]
        foot = points_in_boxes_mask(pts, tall)
        out = []
        for s in range(seeds.size):
            z = pts[foot[s], 2]
            if z.size < 5:
                continue
            ground = float(np.quantile(z, 0.05))
            if pts[seeds[s], 2] < ground + ground_margin + 0.1 or np.count_nonzero(z > ground + ground_margin) < 5:
                continue
            out.append([pts[seeds[s], 0], pts[seeds[s], 1], ground + dims[2] / 2, dims[0], dims[1], dims[2], yaw[s]])
            if len(out) >= n_bg:
                break
        bg = np.asarray(out, np.float64).reshape(-1, 7)
        if m and bg.shape[0]:
            bg = bg[_iou_max(bg, gt) <= 0.05]
    return pos, mis, bg


def _excluded_search(memory: Any, z: np.ndarray, valid: np.ndarray, group: int, groups: np.ndarray,
                     pool: int) -> SearchResult:
    q = np.asarray(z, np.float32)
    n = len(memory)
    out_i = np.full((q.shape[0], pool), -1, np.int64)
    out_s = np.full((q.shape[0], pool), -np.inf, np.float32)
    rows = np.nonzero(valid)[0]
    if rows.size and n:
        qg = np.full(rows.size, group, np.int64)
        cand = _r.exact_candidates(memory.descriptors, q[rows], pool, exclude=(qg, groups))
        idx, sim = _r.rerank(memory.descriptors, q[rows], cand)
        w = min(pool, idx.shape[1])
        out_i[rows, :w], out_s[rows, :w] = idx[:, :w], sim[:, :w]
    return SearchResult(out_i, out_s)


def _accept(cov: np.ndarray, fs: np.ndarray, cos: np.ndarray, t) -> np.ndarray:
    return (cov > 0) & (cov >= t[0]) & (fs <= t[1]) & (cos >= t[2])


def _fit_bin(cov: np.ndarray, fs: np.ndarray, cos: np.ndarray, pos: np.ndarray, w: float):
    """The grid triple maximising ``TPR - w FPR``; ties to the first in grid order (coverage and
    cosine ascending, free space descending: the loosest of equally good triples)."""
    best = (-np.inf, (-1.0, 1.0, -1.0))
    n_p, n_n = int(pos.sum()), int((~pos).sum())
    for tc in COVERAGE_GRID:
        a_c = (cov > 0) & (cov >= tc)
        for tf in FREE_SPACE_GRID[::-1]:
            a_f = a_c & (fs <= tf)
            for ts in COSINE_GRID:
                a = a_f & (cos >= ts)
                tpr = a[pos].mean() if n_p else 0.0
                fpr = a[~pos].mean() if n_n else 0.0
                j = tpr - w * fpr
                if j > best[0] + 1e-12:
                    best = (j, (tc, tf, ts))
    return best[1]


def positives_needed(negative_weight: float) -> int:
    """Positives at which a bin's fit can give up one of them (``1 / n_p`` of TPR) for rejecting
    :data:`RESOLUTION` of its negatives (``negative_weight * RESOLUTION``), D-23.12.

    >>> positives_needed(0.5), positives_needed(1.0)
    (20, 10)
    """
    return int(np.ceil(1.0 / (negative_weight * RESOLUTION) - 1e-9))


def _bin_names(bins: Tuple[int, ...]) -> list:
    lo = [0] + list(bins)
    hi = [str(e - 1) for e in bins] + ["inf"]
    return [f"{a}-{b} pts" for a, b in zip(lo, hi)]


def _more(n_have: int, n_want: int, n_frames: int) -> str:
    """What it takes to get from ``n_have`` to ``n_want`` positives in a bin, in frames."""
    if n_have <= 0:
        return f"{n_want} positives: labelled source frames with such objects (none in the {n_frames} frames given)"
    frames = int(np.ceil((n_want - n_have) * n_frames / n_have))
    return (f"{n_want - n_have} more positives, about {frames} more labelled source frames at this bin's "
            f"{n_have / n_frames:.2g} objects per frame")


def _refusal(config: Any, counts, thr, inherited, rates, passing, rejected, fitted, n_frames: int,
             w: float, min_positives: int) -> Optional[str]:
    """The ValueError message for a degenerate calibration (module docstring), else None."""
    names = _bin_names(config.bins)
    want = max(min_positives, positives_needed(w))
    bad = []
    for b in sorted(fitted):
        # checks nothing: rejects < RESOLUTION of what the filter passes, and lets >= RESOLUTION
        # of the bin's negatives through (a filter that already stops 9 in 10 leaves little to check)
        if passing[b] and rejected[b] < RESOLUTION and rates[b][1] >= RESOLUTION:
            p = counts[b][0]
            fix = (_more(p, want, n_frames) if p < want else
                   "more frames will not change it: the gate's signals do not separate these positives from "
                   "negatives; use the paper's gate (RepairConfig.paper(), `--gate paper`) or explicit thresholds")
            bad.append(f"bin {names[b]}: thresholds {thr[b]} reject {rejected[b]:.0%} of the {passing[b]} negatives "
                       f"that pass the candidate filter and accept {rates[b][1]:.0%} of its {counts[b][1]} negatives "
                       f"(fitted on {p} positives); needs {fix}")
    if not bad:
        return None
    table = "; ".join(f"{names[b]}: {p} positives / {n} negatives, thresholds {t}" + (" (inherited)" if inh else "")
                      for b, ((p, n), t, inh) in enumerate(zip(counts, thr, inherited)))
    return (f"frames: refusing a calibration that accepts (almost) everything the candidate filter passes on "
            f"{n_frames} source frames: " + "; ".join(bad) + f" [per bin: {table}]")


def fit_calibration(memory: Any, frames: Iterable[Any], *, config: Any = None, seed: Any = 0,
                    negative_weight: float = 0.5, min_positives: int = 20, max_frames: Optional[int] = None,
                    per_frame: int = 8, progress: bool = True, strict: bool = True, depth: int = 0) -> GateCalibration:
    """Fit the verified gate's thresholds per support bin from labelled **source** frames (module
    docstring). No target labels are used.

    memory: the :class:`~simfuse.memory.ObjectMemory` to calibrate (not empty)
    frames: iterable of source frames with ``points (N, 3+C)``, ``boxes (M, 7)`` (GT), ``origin (3,)``
      and ``frame_id`` (e.g. synthetic ``Scene`` objects or :class:`simfuse.repair.Frame`); entries
      of a frame with the same ``frame_id`` are excluded from its queries
    negative_weight: w in ``TPR - w * FPR`` (0.5: measured on the synthetic transfers, D-11.3); > 0
    min_positives: positives a bin needs to fit its own thresholds; must exceed ``1 / negative_weight``
      (fewer cannot fit anything, D-23.12). A calibration that accepts (almost) everything is refused
      (``ValueError`` saying, per bin, what data would fix it; module docstring).
    strict: False returns such a calibration with that message as a ``UserWarning`` instead (for
      tests of the mechanism on a handful of frames; never for a training run)
    per_frame: at most this many GT objects of a frame are queried (each as a positive and a
      mis-localised negative, plus as many background boxes); a seeded subset when a frame has more
    """
    from tqdm.auto import tqdm

    from ..descriptor import encode_crops
    from ._gates import VerifiedGate
    from ._verified import verified_query

    config = VerifiedGate() if config is None else config
    if not isinstance(config, VerifiedGate):
        raise TypeError(f"config: expected a VerifiedGate, got {type(config).__name__}")
    if len(memory) == 0:
        raise ValueError("memory: cannot calibrate an empty memory (it rejects every query)")
    w = check_positive(negative_weight, "negative_weight")
    min_positives = check_int(min_positives, "min_positives", minimum=1)
    if min_positives <= 1.0 / w:
        raise ValueError(f"min_positives: expected more than 1 / negative_weight = {1.0 / w:g} (with {min_positives} "
                         f"positives in a bin, losing one costs {1.0 / min_positives:.2g} of TPR, more than rejecting "
                         f"every negative gains, {w:g}: the fit could only accept everything), got {min_positives}; "
                         f"{positives_needed(w)} positives per bin let it trade one for a tenth of the negatives")
    per_frame = check_int(per_frame, "per_frame", minimum=1)
    rng = make_rng(seed)
    # max_overflow is a post-filter outside the calibration (D-25.10): the signals are fitted without it
    open_cfg = dataclasses.replace(config, register=False, rule="thresholds", max_overflow=None,
                                   thresholds=tuple((-1.0, 1.0, -1.0) for _ in range(config.n_bins)))
    dims = np.median(np.asarray(memory.boxes)[:, 3:6], axis=0)
    fid_to_group = {}
    mem_fids = np.asarray(memory.frame_ids)
    uniq, groups = np.unique(mem_fids, return_inverse=True)
    groups = groups.astype(np.int64)
    fid_to_group = {str(u): g for g, u in enumerate(uniq)}
    cov, fsp, cos, sup, is_pos, top1, ok = [], [], [], [], [], [], []
    n_frames = 0
    for i, f in enumerate(tqdm(frames, desc="simfuse.gate.calibrate", unit="frame", disable=not progress)):
        if max_frames is not None and n_frames >= max_frames:
            break
        pts, gt, org, fid = _frame_fields(f, i)
        n_frames += 1
        pos, mis, bg = _queries(pts, gt, dims, rng, config.ground_margin, per_frame)
        q = np.concatenate([pos, mis, bg], axis=0)
        if q.shape[0] == 0:
            continue
        enc = encode_crops(pts, q, origin=org, config=memory.config.descriptor)
        sr = _excluded_search(memory, np.asarray(enc.descriptors), np.asarray(enc.valid, bool),
                              fid_to_group.get(fid, -1), groups, config.pool)
        res = verified_query(memory, pts, q, org, open_cfg, search=sr)
        cov.append(res.coverage)
        fsp.append(res.free_space)
        cos.append(np.where(res.index >= 0, res.similarity, -1.0))
        sup.append(res.support)
        top1.append(res.top1_similarity)
        ok.append((res.index >= 0) & (res.coverage > 0) & (res.label > 0))
        is_pos.append(np.r_[np.ones(pos.shape[0], bool), np.zeros(mis.shape[0] + bg.shape[0], bool)])
    if not cov:
        raise ValueError("frames: no usable source frame (none had GT boxes or clutter to query)")
    cov_a, cos_a = np.concatenate(cov).astype(np.float64), np.concatenate(cos).astype(np.float64)
    fs_a = np.concatenate(fsp).astype(np.float64)
    pos_a, bins = np.concatenate(is_pos), config.bin_of(np.concatenate(sup))
    nb = config.n_bins
    counts = [(int((pos_a & (bins == b)).sum()), int((~pos_a & (bins == b)).sum())) for b in range(nb)]
    fitted = {b: _fit_bin(cov_a[bins == b], fs_a[bins == b], cos_a[bins == b], pos_a[bins == b], w)
              for b in range(nb) if counts[b][0] >= min_positives}
    if not fitted:
        names = _bin_names(config.bins)
        need = "; ".join(f"{names[b]}: {_more(p, min_positives, n_frames)}" for b, (p, _) in enumerate(counts))
        raise ValueError(f"frames: no support bin got {min_positives} positive queries on {n_frames} source frames "
                         f"(positives / negatives per bin {counts}); at least one bin must get there — {need}")
    thr, inherited = [], []
    for b in range(nb):
        if b in fitted:
            thr.append(fitted[b])
            inherited.append(False)
        else:
            near = min(fitted, key=lambda c: (abs(c - b), -c))
            thr.append(fitted[near])
            inherited.append(True)
    rates, passing, rejected = [], [], []
    for b in range(nb):
        m = bins == b
        a = _accept(cov_a, fs_a, cos_a, thr[b])
        rates.append((float(a[m & pos_a].mean()) if (m & pos_a).any() else 0.0,
                      float(a[m & ~pos_a].mean()) if (m & ~pos_a).any() else 0.0))
        through = m & ~pos_a & (cov_a > 0)  # negatives the candidate filter lets through
        passing.append(int(through.sum()))
        rejected.append(float(1.0 - a[through].mean()) if through.any() else 1.0)
    refusal = _refusal(config, counts, thr, inherited, rates, passing, rejected, fitted, n_frames, w, min_positives)
    if refusal is not None:
        if strict:
            raise ValueError(refusal)
        import warnings

        warnings.warn(f"calibrate(strict=False): {refusal}", UserWarning, stacklevel=2 + depth)
    x = logistic_features(cov_a, fs_a, cos_a, np.concatenate(top1), np.concatenate(sup))
    lg, lg_rates = fit_bins(x, pos_a, np.concatenate(ok), bins, sorted(fitted), nb, w)
    return GateCalibration(thresholds=tuple(thr), verify=config.signature(),
                           descriptor=memory.config.descriptor.to_dict(), counts=tuple(counts), rates=tuple(rates),
                           inherited=tuple(inherited), n_frames=n_frames, negative_weight=w,
                           seed=int(seed) if isinstance(seed, (int, np.integer)) else 0,
                           logistic=tuple(lg), logistic_rates=tuple(lg_rates) if lg else ())
