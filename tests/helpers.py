"""Small hand-made scenes shared by tests that must not depend on the ray-casting world."""

from __future__ import annotations

import math

import numpy as np

from simfuse._rays import slab
from simfuse.boxes import points_in_boxes_mask
from simfuse.descriptor import DescriptorConfig
from simfuse.memory import MemoryConfig, ObjectMemory, SourceInstance
from simfuse.gate._verify import from_box_frame
from simfuse.repair import RepairConfig
from simfuse.simulation import SimulationConfig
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


# ------------------------------------------------------------------ the repair tests' memory and scans
# (test_repair, test_refresh, test_repair_defaults, test_view_filters: uniform points in car boxes)

#: the paper repair (method.md §2.4 gate, §3 simulation) with a cone that keeps every point
WIDE = RepairConfig.paper(simulation=SimulationConfig(tau_az=np.pi, tau_el=np.pi, n_min=0))


def open_memory(n_features=1, n=12, seed=0, label=1):
    """An exact-index memory of ``n`` seeded cars (150 uniform points each, class ``label``) whose
    paper gate accepts every encodable crop (delta_1 = delta_n = -1): for tests about the
    replacement, not the gate."""
    rng = np.random.default_rng(seed)
    inst = []
    for j in range(n):
        box = np.r_[rng.uniform(5, 30), rng.uniform(-10, 10), -0.9, rng.uniform(3.9, 4.6), rng.uniform(1.7, 1.9),
                    rng.uniform(1.4, 1.7), rng.uniform(-np.pi, np.pi)]
        inst.append(SourceInstance(points=box_points(rng, box, 150, n_features), box=box, label=label,
                                   origin=np.zeros(3), frame_id=f"s{j}", box_index=0))
    mem = ObjectMemory.build(inst, config=MemoryConfig(index="exact"), progress=False)
    # accept every encodable crop: these tests are about the replacement, not the gate
    return mem.with_config(delta_1=-1.0, delta_n=-1.0)


def car_scan(seed, n_boxes=4, n_features=1, overlap=False):
    """``(scan, boxes, labels, scores)``: ``n_boxes`` seeded 4.3 x 1.8 x 1.5 m cars 6 m apart (8-80
    uniform points each; ``overlap`` moves box 1 onto box 0) over 800 ground points at z = -1.7."""
    rng = np.random.default_rng(seed)
    boxes = []
    for j in range(n_boxes):
        boxes.append(np.r_[6.0 + 6 * j, rng.uniform(-4, 4), -0.9, 4.3, 1.8, 1.5, rng.uniform(-np.pi, np.pi)])
    boxes = np.asarray(boxes)
    if overlap and n_boxes >= 2:
        boxes[1, :2] = boxes[0, :2] + [1.0, 0.5]
    pts = [box_points(rng, b, int(rng.integers(8, 80)), n_features) for b in boxes]
    ground = np.c_[rng.uniform(-30, 40, (800, 2)), np.full(800, -1.7), rng.uniform(0, 1, (800, n_features))]
    scan = np.vstack(pts + [ground.astype(np.float32)])
    return scan, boxes, np.ones(n_boxes, np.int64), rng.uniform(0.2, 0.9, n_boxes)


# ------------------------------------------------------------- the verified gate's car surfaces and frames
# (test_verified_gate, test_verified_logistic, test_calibrate_refusal, test_clear_replacement,
# test_simulation_box_dims: points on the sides and roof of a car, a ground grid a car shadows)

#: a tiny descriptor (48 dims) for fast gate tests
TINY = DescriptorConfig(n_points=16, embed_dim=12, n_stages=2, k=4)
#: verified-gate thresholds that accept anything with coverage > 0
OPEN = ((-1.0, 1.0, -1.0),) * 4


def car_surface(rng, centre, yaw, size=(4.2, 1.8, 1.5), n=300):
    """Points on the four sides and the roof of a box (a crude car surface)."""
    size = np.asarray(size, float)
    u = rng.uniform(-0.5, 0.5, (n, 3)) * size
    face = rng.integers(0, 5, n)
    u[face == 0, 0] = size[0] / 2
    u[face == 1, 0] = -size[0] / 2
    u[face == 2, 1] = size[1] / 2
    u[face == 3, 1] = -size[1] / 2
    u[face == 4, 2] = size[2] / 2
    return from_box_frame(u, np.r_[centre, size, yaw]).astype(np.float32)


def surface_memory(rng, sizes, n_frames=4, label=1):
    """A TINY-descriptor exact-index memory of ``n_frames`` x ``len(sizes)`` car surfaces drawn from ``rng``."""
    inst = []
    for f in range(n_frames):
        for k, size in enumerate(sizes):
            box = np.r_[rng.uniform(8, 20), rng.uniform(-6, 6), -0.9, size, rng.uniform(-np.pi, np.pi)]
            inst.append(SourceInstance(car_surface(rng, box[:3], box[6], size=size), box, label, np.zeros(3), f"f{f}", k))
    # the tiny test descriptor gives cosines ~0.93 between different cars: lower the voter floor
    return ObjectMemory.build(inst, MemoryConfig(descriptor=TINY, index="exact", delta_n=0.5), progress=False)


def surface_scan(rng, boxes, clutter=()):
    """Car surfaces, clutter and a ground grid without the ground a car hides from the origin (a
    real scan never sees through a car; the free-space check relies on it)."""
    parts = [car_surface(rng, b[:3], b[6], size=b[3:6]) for b in boxes]
    gx, gy = np.meshgrid(np.linspace(0, 30, 90), np.linspace(-12, 12, 70))
    ground = np.c_[gx.ravel(), gy.ravel(), np.full(gx.size, -1.65)]
    rng_g = np.linalg.norm(ground, axis=1)
    dirs = ground / rng_g[:, None]
    for b in boxes:
        hit, t_in = slab(dirs, np.zeros(3), np.asarray(b, float))
        ground, dirs, rng_g = ground[~(hit & (t_in < rng_g))], dirs[~(hit & (t_in < rng_g))], rng_g[~(hit & (t_in < rng_g))]
    return np.concatenate(parts + [ground.astype(np.float32)] + list(clutter)).astype(np.float32)


class SurfaceFrame:
    """A calibration frame (``points``, ``boxes``, ``origin`` at 0, ``frame_id``)."""

    def __init__(self, points, boxes, frame_id):
        self.points, self.boxes, self.origin, self.frame_id = points, boxes, np.zeros(3), frame_id


def surface_frames(rng, n, sizes=((4.2, 1.8, 1.5),)):
    """``n`` frames of four car surfaces each (sizes cycled) and a bush of clutter, drawn from ``rng``."""
    out = []
    for f in range(n):
        boxes = np.array([np.r_[8 + 5 * k, rng.uniform(-6, 6), -0.9, sizes[k % len(sizes)], rng.uniform(-3, 3)]
                          for k in range(4)])
        bush = (rng.normal(0, 0.4, (80, 3)) + [rng.uniform(5, 25), rng.choice([-10, 10]), -1.0]).astype(np.float32)
        out.append(SurfaceFrame(surface_scan(rng, boxes, [bush]), boxes, f"f{f}"))
    return out


# --------------------------------------------------------------- the mmdet3d adapter's world (no mmengine)
#: the target samples of the mmdet3d tests
MMDET3D_SAMPLES = [0, 1, 2, 3]


def mmdet3d_world(root):
    """``{"root", "memory_dir", "scans", "teacher"}`` under ``root``: a memory of six hand scenes
    (gate open: accepts every encodable box), four target scans as ``<i>.npy`` and, per sample,
    the teacher's ``(bottom-centre boxes, scores, 0-based labels)`` — one box of sample 3 scores 0.05."""
    from simfuse.boxes import boxes_to_bottom_center
    from simfuse.io import instances_from_scenes

    mem_dir = root / "memory"
    src = [hand_scene(s, n_boxes=4) for s in range(6)]
    mem = ObjectMemory.build(instances_from_scenes(src), config=MemoryConfig(index="exact"), progress=False)
    mem.with_config(delta_1=-1.0, delta_n=-1.0).save(mem_dir)   # accepts every encodable box
    scans, teacher = root / "scans", {}
    scans.mkdir()
    for i in MMDET3D_SAMPLES:
        scene = hand_scene(200 + i, n_boxes=3)
        np.save(scans / f"{i}.npy", scene.points)
        rng = np.random.default_rng(i)
        boxes = scene.boxes.copy()
        boxes[:, :2] += rng.normal(0, 0.1, (3, 2))
        boxes[:, 3:6] *= 1.1
        teacher[i] = (boxes_to_bottom_center(boxes).astype(np.float32),        # what mmdet3d predicts
                      rng.uniform(0.3, 0.9, 3).astype(np.float32), np.zeros(3, np.int64))
    # one low-score box, to be dropped by score_thr
    b, s, lab = teacher[3]
    teacher[3] = (b, np.r_[s[:2], np.float32(0.05)], lab)
    return {"root": root, "memory_dir": mem_dir, "scans": scans, "teacher": teacher}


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
