"""Every field of the verified gate's :class:`~simfuse.gate.VerifyTuning` reaches the code it
configures (issue 26: "every field set by at least one test"; D-26.40), and the deprecated
``VerifyConfig`` still takes each 0.1 flat keyword into the new layout with the 0.1 fingerprint
and calibration signature (D-26.41). Each behaviour test fails if its field were ignored."""

from __future__ import annotations

import dataclasses
import warnings

import numpy as np
import pytest

from simfuse.gate import VerifiedGate, VerifyConfig, VerifyTuning
from simfuse.gate import _verified
from simfuse.repair import RepairConfig

from .helpers import OPEN
from .helpers import surface_memory as _memory
from .helpers import surface_scan as _scan

CAR = np.array([12.0, 2.0, -0.9, 4.2, 1.8, 1.5, 0.4])

# the 0.1 layout, every field off its default; fingerprint and signature computed on main before the
# regrouping (PYTHONPATH=src python -c "...RepairConfig(verify=VerifyConfig(**FLAT_0_1)).fingerprint()")
FLAT_0_1 = dict(candidates=3, pool=12, size_tol=0.3, radius=0.25, ground_margin=0.1, bins=(5, 50), register=False,
                search=0.4, footprint="mean", thresholds="calibration", rule="thresholds")
FINGERPRINT_0_1 = "1689ad80ff3e97c3"
SIGNATURE_0_1 = {"candidates": 3, "pool": 12, "size_tol": 0.3, "radius": 0.25, "ground_margin": 0.1, "bins": [5, 50]}
TUNED = VerifiedGate(register=False, footprint="mean", thresholds="calibration",
                     tuning=VerifyTuning(candidates=3, pool=12, size_tol=0.3, radius=0.25, ground_margin=0.1,
                                         bins=(5, 50), search=0.4))


@pytest.fixture(scope="module")
def world():
    rng = np.random.default_rng(11)
    memory = _memory(rng, [(4.2, 1.8, 1.5)], n_frames=8)
    return memory, _scan(rng, [CAR])


def _query(world, box=CAR, **tuning):
    memory, pts = world
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # uncalibrated memory: explicit thresholds anyway
        return VerifiedGate(thresholds=OPEN, tuning=VerifyTuning(**tuning)).query(memory, pts, box[None])


# ------------------------------------------------------------------------ each field reaches its code
def test_pool_is_the_search_depth(world, monkeypatch):
    ks = []
    search = type(world[0]).search

    def spy(self, z, k, **kw):
        ks.append(k)
        return search(self, z, k, **kw)

    monkeypatch.setattr(type(world[0]), "search", spy)
    _query(world, pool=7, candidates=2)
    _query(world)
    assert ks == [7, VerifyTuning().pool]


def test_candidates_is_how_many_entries_are_posed(world, monkeypatch):
    posed = []
    kernel = _verified._pose_cover_kernel

    def spy(src, off, mboxes, *args):
        posed.append(len(mboxes))
        return kernel(src, off, mboxes, *args)

    monkeypatch.setattr(_verified, "_pose_cover_kernel", spy)
    _query(world, candidates=1)
    _query(world, candidates=4)
    assert posed == [1, 4]  # 8 entries of the car's size are consistent: the field is the limit


def test_size_tol_decides_which_sizes_are_consistent(world):
    bigger = CAR * [1, 1, 1, 1.2, 1.2, 1.2, 1]  # |log 1.2| = 0.18 on every axis
    assert _query(world, bigger, size_tol=0.25).index[0] >= 0
    assert _query(world, bigger, size_tol=0.1).index[0] == -1


def test_radius_and_ground_margin_change_the_coverage(world):
    base = float(_query(world).coverage[0])
    assert float(_query(world, radius=0.02).coverage[0]) < base < float(_query(world, radius=0.6).coverage[0]) + 1e-6
    assert float(_query(world, ground_margin=1.0).coverage[0]) != base


def test_bins_choose_the_thresholds_row(world):
    closed = (1.0, 0.0, 1.0)  # coverage 1, no free-space violation and cosine 1: nothing passes
    memory, pts = world
    support = int(_query(world).support[0])
    assert 0 < support < 1000
    open_low = VerifiedGate(thresholds=(OPEN[0], closed), tuning=VerifyTuning(bins=(1000,)))
    open_high = VerifiedGate(thresholds=(closed, OPEN[0]), tuning=VerifyTuning(bins=(1000,)))
    assert open_low.query(memory, pts, CAR[None]).accepted.tolist() == [True]
    assert open_high.query(memory, pts, CAR[None]).accepted.tolist() == [False]


def test_search_bounds_the_registration_shift(world):
    ahead = CAR + [0.5 * np.cos(CAR[6]), 0.5 * np.sin(CAR[6]), 0, 0, 0, 0, 0]  # the teacher's box 0.5 m ahead
    wide, narrow = _query(world, ahead), _query(world, ahead, search=0.1)
    assert wide.accepted[0] and narrow.accepted[0]
    assert np.abs(narrow.shift[0]).max() <= 0.1 + 1e-9 < np.abs(wide.shift[0]).max()


# ------------------------------------------------------------------------------ the grouped surface
def test_flat_tuning_keywords_are_a_clear_error_and_tuning_is_validated():
    with pytest.raises(TypeError, match=r"VerifiedGate\(tuning=VerifyTuning\(radius=\.\.\.\)\)"):
        VerifiedGate(radius=0.3)
    with pytest.raises(TypeError, match="config.tuning: expected a VerifyTuning"):
        VerifiedGate(tuning={"radius": 0.3})
    for bad, name in ((dict(candidates=0), "candidates"), (dict(pool=0), "pool"), (dict(radius=-1), "radius"),
                      (dict(ground_margin=-0.1), "ground_margin"), (dict(search=0), "search"),
                      (dict(size_tol=0), "size_tol"), (dict(bins="x"), "bins")):
        with pytest.raises((TypeError, ValueError), match=f"config.tuning.{name}"):
            VerifyTuning(**bad)
    with pytest.raises(ValueError, match="config.thresholds"):  # thresholds follow the tuning's bins
        VerifiedGate(thresholds=OPEN, tuning=VerifyTuning(bins=(5, 50)))
    g = VerifiedGate(tuning=VerifyTuning(pool=40))
    assert g.pool == 40 and dataclasses.replace(g, register=False).tuning == g.tuning
    with pytest.raises(AttributeError):
        g.pool = 3  # read-through, not a field


def test_verify_config_takes_every_0_1_keyword_into_the_new_layout():
    with pytest.warns(DeprecationWarning, match="VerifyConfig is deprecated"):
        by_name = VerifyConfig(**FLAT_0_1)
    with pytest.warns(DeprecationWarning):
        by_position = VerifyConfig(*FLAT_0_1.values())
    for old in (by_name, by_position):
        assert list(old.flat())[:len(FLAT_0_1)] == list(FLAT_0_1) and old.tuning == TUNED.tuning
        assert {k: old.flat()[k] for k in FLAT_0_1} == FLAT_0_1
        assert old.signature() == TUNED.signature() == SIGNATURE_0_1
    with pytest.warns(DeprecationWarning):
        assert VerifyConfig().footprint == "source" and VerifyConfig().tuning == VerifyTuning()
    with pytest.warns(DeprecationWarning):  # a flat keyword beside tuning= lands in it
        assert VerifyConfig(radius=0.4, tuning=VerifyTuning(pool=40)).tuning == VerifyTuning(pool=40, radius=0.4)
    with pytest.warns(DeprecationWarning):
        cfg = RepairConfig(verify=by_name)
    assert cfg == RepairConfig(gate=TUNED) and cfg.fingerprint() == FINGERPRINT_0_1
    assert RepairConfig(gate=TUNED).fingerprint() == FINGERPRINT_0_1
