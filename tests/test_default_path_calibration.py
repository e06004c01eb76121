"""Hand cases of :meth:`ObjectMemory.calibrate`'s threshold fit (issue 27): the gate's signals are
set by hand per query (the verified gate and the query sampler are replaced for the test), so the
thresholds per support bin, the grid-order tie rule and the inheritance of a bin with too few
positives (ties to the denser side) are worked out from the ``_calibrate`` docstring by hand.

Private modules are imported in one place (below) so that a move only changes these lines.
"""

from __future__ import annotations

import numpy as np
import pytest

from simfuse.descriptor import DescriptorConfig
from simfuse.gate import VerifiedGate, VerifiedMatch, calibrate
from simfuse.memory import MemoryConfig, ObjectMemory, SourceInstance

# private modules: one import each (re-point here when they move)
from simfuse.gate import _calibrate as calibrate_mod
from simfuse.gate import _verified as gate_mod

from .helpers import fit_thresholds_literal

TINY = DescriptorConfig(n_points=16, embed_dim=12, n_stages=2, k=4)
SUPPORT = {0: 5, 1: 20, 2: 50, 3: 200}  # one point count in each of the default bins [0,10) [10,30) [30,100) [100,inf)


def _q(cov, fs, cos, support, n):
    """n query boxes carrying the gate's signals for the fake gate: x = coverage, y = support,
    z = free space, yaw = cosine (all float32-exact values)."""
    return np.tile([cov, support, fs, 1.0, 1.0, 1.0, cos], (n, 1)).astype(np.float64)


class _Frame:
    def __init__(self, i):
        rng = np.random.default_rng(i)
        self.points = rng.uniform(-5, 5, (200, 4)).astype(np.float32)
        self.boxes = np.array([[0.0, 0.0, 0.0, 4.0, 2.0, 1.5, 0.0]])
        self.origin = np.zeros(3)
        self.frame_id = f"t{i}"


def _calibrate(monkeypatch, per_bin, min_positives=3):
    """Calibrate a tiny memory on one frame whose queries are ``per_bin[b] = (positives,
    negatives)`` lists of ``(cov, fs, cos, n)``; the gate answers with those signals."""
    pos = [_q(*s, SUPPORT[b], n) for b, (p, _) in per_bin.items() for (*s, n) in p]
    neg = [_q(*s, SUPPORT[b], n) for b, (_, ng) in per_bin.items() for (*s, n) in ng]
    pos = np.concatenate(pos) if pos else np.zeros((0, 7))
    neg = np.concatenate(neg) if neg else np.zeros((0, 7))
    monkeypatch.setattr(calibrate_mod, "_queries", lambda *a, **k: (pos, neg, np.zeros((0, 7))))

    def gate(memory, pts, q, origin, config, search=None, **kw):
        nq = q.shape[0]
        f32 = lambda a: np.asarray(a, np.float32)  # noqa: E731
        return VerifiedMatch(np.zeros(nq, bool), np.zeros(nq, np.int64), f32(q[:, 6]), np.ones(nq, np.int64),
                             np.zeros((nq, 1), np.int64), f32(q[:, 0]), f32(q[:, 2]), q[:, 1].astype(np.int64),
                             np.zeros((nq, 2)), f32(q[:, 6]))

    monkeypatch.setattr(gate_mod, "verified_query", gate)
    rng = np.random.default_rng(0)
    inst = [SourceInstance((rng.uniform(-0.6, 0.6, (40, 4)) + [10.0 + 5 * j, 0, 0, 0]).astype(np.float32),
                           np.array([10.0 + 5 * j, 0, 0, 4, 2, 1.5, 0]), 1, np.zeros(3), f"s{j}", 0) for j in range(2)]
    memory = ObjectMemory.build(inst, MemoryConfig(descriptor=TINY, index="exact"), progress=False)
    return calibrate(memory, [_Frame(0)], progress=False, min_positives=min_positives).calibration


# per bin: positives, negatives as (coverage, free space, cosine, count); w = 0.5, min_positives = 3
BIN0 = ([(0.5, 0.0, 127 / 128, 3)],                                # separated by coverage AND cosine:
        [(0.125, 0.0, 127 / 128, 2), (0.5, 0.0, 31 / 32, 2)])      # first such triple (0.15, 1.0, 0.97)
BIN1 = ([(0.5, 0.25, 0.5, 2)], [(0.5, 0.875, 0.5, 2)])               # 2 < 3 positives: inherits
BIN2 = ([(0.5, 0.25, 0.5, 3)], [(0.5, 0.875, 0.5, 3)])               # exactly 3 positives; free space separates:
#                                                                    the loosest that does, 0.8
BIN3 = ([(0.5, 0.25, 0.5, 3)], [(0.0, 1.0, 0.99, 3)])                # negatives posed, covering nothing:
#                                                                    coverage > 0 alone rejects them: fully open


def test_thresholds_per_bin_tie_rules_and_inheritance_to_the_denser_side(monkeypatch):
    """_calibrate docstring: per bin the grid triple maximising TPR - 0.5 FPR, ties to the first in
    grid order (lowest coverage, loosest free space, lowest cosine); a bin with fewer than
    ``min_positives`` positives takes the nearest fitted bin's thresholds, ties to the denser side
    (bin 1, between fitted bins 0 and 2, takes bin 2's); exactly ``min_positives`` fit their own."""
    cal = _calibrate(monkeypatch, {0: BIN0, 1: BIN1, 2: BIN2, 3: BIN3})
    assert cal.counts == ((3, 4), (2, 2), (3, 3), (3, 3))
    assert cal.inherited == (False, True, False, False)
    assert cal.thresholds == ((0.15, 1.0, 0.97), (-1.0, 0.8, -1.0), (-1.0, 0.8, -1.0), (-1.0, 1.0, -1.0))
    assert cal.rates == ((1.0, 0.0), (1.0, 0.0), (1.0, 0.0), (1.0, 0.0))


def test_inheritance_takes_the_nearest_fitted_bin(monkeypatch):
    """Without bin 2's positives: bin 1 is nearer bin 0, bin 2 nearer bin 3 (no tie)."""
    cal = _calibrate(monkeypatch, {0: BIN0, 1: BIN1, 2: ([], BIN2[1]), 3: BIN3})
    assert cal.inherited == (False, True, True, False)
    assert cal.thresholds == ((0.15, 1.0, 0.97), (0.15, 1.0, 0.97), (-1.0, 1.0, -1.0), (-1.0, 1.0, -1.0))


def test_the_hand_values_are_the_documented_brute_force(monkeypatch):
    """The hand-worked triples above agree with the docstring's rule written as a brute force
    (tests/helpers.py), so the two hand derivations check each other."""
    g = (calibrate_mod.COVERAGE_GRID, calibrate_mod.FREE_SPACE_GRID, calibrate_mod.COSINE_GRID)
    for (p, n), want in ((BIN0, (0.15, 1.0, 0.97)), (BIN2, (-1.0, 0.8, -1.0)), (BIN3, (-1.0, 1.0, -1.0))):
        rows = [(c, f, s, True) for c, f, s, k in p for _ in range(k)] + [(c, f, s, False) for c, f, s, k in n
                                                                          for _ in range(k)]
        a = np.array(rows, dtype=object)
        cov, fs, cos = (np.asarray(a[:, i], np.float64) for i in range(3))
        assert fit_thresholds_literal(cov, fs, cos, np.asarray(a[:, 3], bool), 0.5, g) == want


@pytest.mark.parametrize("grid, values", [("COVERAGE_GRID", (-1.0, 0.0, 0.6)), ("FREE_SPACE_GRID", (0.1, 1.0)),
                                          ("COSINE_GRID", (-1.0, 0.95, 0.99))])
def test_grids_hold_the_documented_ends(grid, values):
    """The grids' ends the docstrings name (-1 = no requirement beyond coverage > 0; 1 = no free-space
    limit; -1 = no cosine floor) are in them."""
    assert set(values) <= set(getattr(calibrate_mod, grid))
