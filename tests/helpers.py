"""Small hand-made scenes shared by tests that must not depend on the ray-casting world."""

from __future__ import annotations

import math

import numpy as np

from simfuse.boxes import points_in_boxes_mask
from simfuse.synthetic import Scene


def box_points(rng, box, n, n_features=1):
    """(n, 3+n_features) float32 points uniform inside ``box`` (method.md §1 convention)."""
    size = np.asarray(box[3:6])
    local = rng.uniform(-0.49, 0.49, size=(n, 3)) * size
    c, s = np.cos(box[6]), np.sin(box[6])
    xyz = np.c_[local[:, 0] * c - local[:, 1] * s, local[:, 0] * s + local[:, 1] * c, local[:, 2]] + box[:3]
    return np.c_[xyz, rng.uniform(0, 1, size=(n, n_features))].astype(np.float32)


def hand_scene(seed: int, n_boxes: int = 3, n_clutter: int = 200) -> Scene:
    """A scene of ``n_boxes`` cars (points uniform in their boxes) and ground clutter."""
    rng = np.random.default_rng(seed)
    boxes, pts = [], []
    for j in range(n_boxes):
        c = np.array([8.0 + 7 * j, rng.uniform(-5, 5), -0.9])
        size = np.array([rng.uniform(3.8, 4.8), rng.uniform(1.6, 2.0), rng.uniform(1.4, 1.8)])
        box = np.r_[c, size, rng.uniform(-np.pi, np.pi)]
        boxes.append(box)
        pts.append(box_points(rng, box, int(rng.integers(5, 60))))
    clutter = np.c_[rng.uniform(-40, 40, (n_clutter, 2)), np.full(n_clutter, -1.75), rng.uniform(0, 1, n_clutter)]
    points = np.vstack(pts + [clutter]).astype(np.float32)
    boxes = np.asarray(boxes).reshape(-1, 7)
    return Scene(points=points, boxes=boxes,
                 labels=np.ones(n_boxes, np.int64), num_points=points_in_boxes_mask(points, boxes).sum(1),
                 origin=np.zeros(3), platform="hand", frame_id=f"{seed:06d}", sensor_height=1.8, roll=0.0,
                 pitch=0.0, seed=seed)


def in_box_literal(points, box):
    """(N,) bool — the closed in-box test of method.md §1 written out (no simfuse kernel), one box."""
    d = np.asarray(points)[:, :3].astype(np.float64) - np.asarray(box[:3], np.float64)
    c, s = np.cos(box[6]), np.sin(box[6])
    lx, ly = c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]
    return (np.abs(lx) <= box[3] / 2) & (np.abs(ly) <= box[4] / 2) & (np.abs(d[:, 2]) <= box[5] / 2)


def eq6_literal(scan, cleared_boxes, inserted):
    """Eq. 6, ``P~ = (P \\ O_t) U O~_t``, built without simfuse's replay: the raw rows outside every
    cleared box (literal in-box test), in scan order, then ``inserted``."""
    keep = np.ones(scan.shape[0], bool)
    for b in np.asarray(cleared_boxes).reshape(-1, 7):
        keep &= ~in_box_literal(scan, b)
    return np.concatenate([scan[keep], np.asarray(inserted, np.float32).reshape(-1, scan.shape[1])], axis=0)


def assert_same_ap(a, b):
    """Two :class:`simfuse.metrics.APResult` agree: same keys and counts, every AP within 1e-9
    (nan where the other is nan)."""
    assert a.ap.keys() == b.ap.keys() and a.n_gt == b.n_gt and a.n_pred == b.n_pred
    for k in a.ap:
        if math.isnan(b.ap[k]):
            assert math.isnan(a.ap[k]), k
        else:
            assert abs(a.ap[k] - b.ap[k]) <= 1e-9, (k, a.ap[k], b.ap[k])


def spy_process_pools(monkeypatch):
    """The ``processes`` of every worker pool :func:`simfuse.repair_frames` forks from now on (a
    list that grows): an entry point's ``processes=N`` test checks N reached the repair, not only
    that the result is unchanged (which it would be if the argument were dropped)."""
    import simfuse.repair.frames as fr

    seen = []
    real = fr._process_pool

    def spy(processes, memory):
        seen.append(processes)
        return real(processes, memory)

    monkeypatch.setattr(fr, "_process_pool", spy)
    return seen


def spy_calibration(monkeypatch):
    """Record what :meth:`ObjectMemory.calibrate` fits on: a list that gets, per queried source
    frame, ``(verified match, number of positive queries)`` (the positives come first in its
    queries; calibrate module docstring). The gate and the queries run unchanged."""
    import simfuse.gate._calibrate as cal_mod
    import simfuse.gate._verified as gate_mod

    seen, n_pos = [], []
    real_gate, real_queries = gate_mod.verified_query, cal_mod._queries

    def queries(*a, **k):
        pos, mis, bg = real_queries(*a, **k)
        n_pos.append(pos.shape[0])
        return pos, mis, bg

    def gate(*a, **k):
        res = real_gate(*a, **k)
        seen.append((res, n_pos[-1]))
        return res

    monkeypatch.setattr(cal_mod, "_queries", queries)
    monkeypatch.setattr(gate_mod, "verified_query", gate)
    return seen


def calibration_signals(seen):
    """``(coverage, free_space, cosine, support, positive)`` (Q,) arrays of :func:`spy_calibration`'s
    record, as the calibration reads them (cosine -1 where nothing was posed)."""
    cov = np.concatenate([r.coverage for r, _ in seen]).astype(np.float64)
    fs = np.concatenate([r.free_space for r, _ in seen]).astype(np.float64)
    cos = np.concatenate([np.where(r.index >= 0, r.similarity, -1.0) for r, _ in seen]).astype(np.float64)
    sup = np.concatenate([r.support for r, _ in seen])
    pos = np.concatenate([np.arange(r.coverage.shape[0]) < n for r, n in seen])
    return cov, fs, cos, sup, pos


def fit_thresholds_literal(cov, fs, cos, pos, w, grids):
    """The calibration's fit as its docstring states it, by brute force: the grid triple
    ``(t_cov, t_fs, t_cos)`` maximising ``TPR - w FPR`` over one bin's queries, a query accepted iff
    ``cov > 0``, ``cov >= t_cov``, ``fs <= t_fs`` and ``cos >= t_cos``; ties to the first of
    lowest coverage, then loosest free space, then lowest cosine. grids: the three grids."""
    best, arg = -math.inf, None
    for tc in sorted(grids[0]):
        for tf in sorted(grids[1], reverse=True):
            for ts in sorted(grids[2]):
                a = (cov > 0) & (cov >= tc) & (fs <= tf) & (cos >= ts)
                j = (a[pos].mean() if pos.any() else 0.0) - w * (a[~pos].mean() if (~pos).any() else 0.0)
                if j > best + 1e-12:
                    best, arg = j, (tc, tf, ts)
    return arg
