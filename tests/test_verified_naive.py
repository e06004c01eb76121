"""The fast verified gate against its independent reference (issue 26): seeded random scenes and hand
cases, with non-zero yaws, sensors away from the origin and entries off on one axis only."""

from __future__ import annotations

import numpy as np
import pytest

from simfuse.gate import VerifiedGate, VerifyTuning
from simfuse.gate._verified import verified_query
from simfuse.gate._verified_naive import verified_query_naive
from simfuse.memory import MemoryConfig, ObjectMemory, SourceInstance

from .helpers import OPEN, TINY
from .helpers import car_surface as _car

FIELDS = ("accepted", "index", "label", "neighbours", "support")


def _memory(rng, sizes, origins, yaws, label_of=lambda k: 1):
    inst = []
    for k, (size, org, yaw) in enumerate(zip(sizes, origins, yaws)):
        c = np.array([org[0] + 10 + 2 * k, org[1] + 3 * (-1) ** k, org[2] - 1.2])
        pts = _car(rng, c, yaw, size=size, n=250).astype(np.float32)
        inst.append(SourceInstance(pts, np.r_[c, size, yaw], label_of(k), np.asarray(org, float), f"s{k}", 0))
    return ObjectMemory.build(inst, MemoryConfig(descriptor=TINY, index="exact", delta_n=0.5), progress=False)


def _scene(rng, boxes, origin):
    parts = [_car(rng, b[:3], b[6], size=tuple(b[3:6]), n=300) for b in boxes]
    ground = np.c_[rng.uniform(-30, 30, (2000, 2)) + origin[:2], np.full(2000, boxes[0][2] - boxes[0][5] / 2)]
    return np.vstack(parts + [ground]).astype(np.float32)


def _same(a, b):
    for f in FIELDS:
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f), err_msg=f)
    for f in ("similarity", "top1_similarity", "coverage", "free_space"):
        np.testing.assert_allclose(getattr(a, f), getattr(b, f), rtol=0, atol=1e-6, err_msg=f)
    np.testing.assert_allclose(a.shift, b.shift, rtol=0, atol=1e-9)


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("rule", ["thresholds", "logistic"])
def test_fast_equals_naive_on_seeded_scenes(seed, rule):
    rng = np.random.default_rng(seed)
    origin = rng.uniform(-3, 3, 3) * [1, 1, 0.5]  # a sensor away from the origin, also in height
    base = np.array([4.2, 1.8, 1.5])
    sizes = [base * np.exp(rng.uniform(-0.35, 0.35, 3)) for _ in range(8)]
    for j in range(0, 8, 3):  # some entries off on one axis only, just outside and just inside the tolerance
        sizes[j] = base.copy()
        sizes[j][j % 3] *= np.exp(0.3 if j % 2 else 0.2)
    src_org = [rng.uniform(-2, 2, 3) for _ in sizes]
    memory = _memory(rng, sizes, src_org, rng.uniform(-np.pi, np.pi, len(sizes)), lambda k: 1 + k % 2)
    boxes = np.array([np.r_[origin[:2] + rng.uniform(-15, 15, 2) + [18, 0], origin[2] - 1.0, base * np.exp(
        rng.normal(0, 0.05, 3)), rng.uniform(-np.pi, np.pi)] for _ in range(4)])
    pts = _scene(rng, boxes, origin)
    pseudo = boxes.copy()
    pseudo[:, :2] += rng.normal(0, 0.3, (4, 2))
    pseudo[:, 6] += rng.normal(0, 0.1, 4)
    cfg = VerifiedGate(thresholds="auto", rule=rule) if rule == "logistic" else VerifiedGate(thresholds=(
        (0.0, 1.0, -1.0), (0.05, 1.0, -1.0), (0.1, 1.0, 0.9), (0.2, 0.95, 0.9)))
    with pytest.warns(UserWarning) if rule == "logistic" else _nothing():
        fast = verified_query(memory, pts, pseudo, origin, cfg)
    with pytest.warns(UserWarning) if rule == "logistic" else _nothing():
        naive = verified_query_naive(memory, pts, pseudo, origin, cfg)
    _same(fast, naive)
    assert (fast.coverage > 0).sum() >= 3  # candidates were posed and scored, not skipped


class _nothing:
    def __enter__(self):
        return self

    def __exit__(self, *a):
        return False


def test_one_axis_off_entry_is_no_candidate_in_either():
    # one entry right in size, one 35 % long but right in width and height: only the first may be used
    rng = np.random.default_rng(11)
    origin = np.array([1.5, -2.0, 1.7])
    right, long_ = np.array([4.2, 1.8, 1.5]), np.array([4.2 * np.exp(0.3), 1.8, 1.5])
    memory = _memory(rng, [long_, right], [origin, origin], [0.7, -2.0])
    car = np.array([origin[0] + 14.0, origin[1] + 3.0, origin[2] - 1.0, *right, 0.9])
    pts = _scene(rng, [car], origin)
    for impl in (verified_query, verified_query_naive):
        m = impl(memory, pts, car[None], origin, VerifiedGate(thresholds=OPEN))
        assert m.accepted.tolist() == [True] and m.index.tolist() == [1], impl.__name__
        assert set(m.neighbours[0].tolist()) <= {1, -1}, impl.__name__
    # with the tolerance opened past 0.3 the long entry becomes a voter in both
    for impl in (verified_query, verified_query_naive):
        m = impl(memory, pts, car[None], origin, VerifiedGate(thresholds=OPEN, tuning=VerifyTuning(size_tol=0.31)))
        assert 0 in m.neighbours[0].tolist(), impl.__name__


def test_hand_case_registration_and_flip_with_yaw_and_origin():
    # a car seen from a sensor at (5, -3, 1.8); the pseudo box is 0.4 m off along a 2.2 rad heading
    rng = np.random.default_rng(12)
    origin = np.array([5.0, -3.0, 1.8])
    size = np.array([4.2, 1.8, 1.5])
    memory = _memory(rng, [size] * 3, [origin + [0, 0, 0.2]] * 3, [2.5, -0.6, 1.0])
    car = np.array([origin[0] - 9.0, origin[1] + 11.0, origin[2] - 2.0, *size, 2.2])
    pts = _scene(rng, [car], origin)
    pseudo = car + [0.4 * np.cos(2.2), 0.4 * np.sin(2.2), 0, 0, 0, 0, 0]
    fast = verified_query(memory, pts, pseudo[None], origin, VerifiedGate(thresholds=OPEN, footprint="source"))
    naive = verified_query_naive(memory, pts, pseudo[None], origin, VerifiedGate(thresholds=OPEN, footprint="source"))
    _same(fast, naive)
    assert fast.accepted.tolist() == [True]
    assert fast.shift[0, 0] < -0.2  # registered back toward the car, along the box's own heading


def test_empty_inputs_agree():
    rng = np.random.default_rng(13)
    memory = _memory(rng, [np.array([4.2, 1.8, 1.5])], [np.zeros(3)], [0.0])
    pts = _scene(rng, [np.array([12.0, 2.0, -0.9, 4.2, 1.8, 1.5, 0.0])], np.zeros(3))
    for bx in (np.zeros((0, 7)), np.array([[40.0, 40.0, -0.9, 4.2, 1.8, 1.5, 0.3]])):  # none, and one on nothing
        _same(verified_query(memory, pts, bx, np.zeros(3), VerifiedGate(thresholds=OPEN)),
              verified_query_naive(memory, pts, bx, np.zeros(3), VerifiedGate(thresholds=OPEN)))
