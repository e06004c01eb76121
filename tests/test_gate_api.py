"""The gate as an object (issue 26, docs/decisions.md D-26.1 - D-26.3): ``RepairConfig(gate=...)``,
the 0.1 spellings that keep working until 0.3 with a ``DeprecationWarning`` and the same behaviour,
fingerprints equal to 0.1's (its edit stores resume), and the registration footprint defined once."""

from __future__ import annotations

import dataclasses
import warnings

import numpy as np
import pytest

import simfuse
from simfuse.gate import PaperGate, VerifiedGate, VerifyTuning, calibrate
from simfuse.memory import MemoryConfig, ObjectMemory, SourceInstance
from simfuse.repair import RepairConfig, repair_scan
from simfuse.simulation import SimulationConfig

from .helpers import OPEN, TINY
from .helpers import surface_frames as _frames
from .helpers import surface_memory as _memory
from .helpers import surface_scan as _scan

#: fingerprints of simfuse 0.1 (commit 98c8bfe, before issue 26) for the same settings
FINGERPRINTS_0_1 = {
    "default": "0bcd004846ca9193",          # RepairConfig()
    "paper": "a4e24ef978695f45",            # RepairConfig.paper() (tests/test_repair_defaults.py)
    "paper_gate_on_default": "d2f86e82be2f12e2",  # RepairConfig(gate="paper")
    "calibration_only": "381d0b969385ea8c",  # RepairConfig.verified(verify=VerifyConfig(thresholds="calibration", footprint="mean"))
}


def _deprecated(fn, *match):
    with pytest.warns(DeprecationWarning) as rec:
        out = fn()
    text = " ".join(str(w.message) for w in rec if issubclass(w.category, DeprecationWarning))
    assert "removed in 0.3" in text, text
    for m in match:
        assert m in text, (m, text)
    return out


def test_fingerprints_are_the_0_1_fingerprints():
    assert RepairConfig().fingerprint() == FINGERPRINTS_0_1["default"]
    assert RepairConfig.paper().fingerprint() == FINGERPRINTS_0_1["paper"]
    assert RepairConfig(gate=PaperGate()).fingerprint() == FINGERPRINTS_0_1["paper_gate_on_default"]
    assert (RepairConfig.verified(gate=VerifiedGate(thresholds="calibration")).fingerprint()
            == FINGERPRINTS_0_1["calibration_only"])
    # an explicit footprint equal to box_dims is the same repair, the same config and fingerprint
    same = RepairConfig(gate=VerifiedGate(footprint="mean"))
    assert same == RepairConfig() and same.fingerprint() == FINGERPRINTS_0_1["default"]
    # and a setting that changes the repair changes the fingerprint
    assert RepairConfig(gate=VerifiedGate(tuning=VerifyTuning(radius=0.3))).fingerprint() != FINGERPRINTS_0_1["default"]
    assert RepairConfig(gate=VerifiedGate(register=False)).fingerprint() != FINGERPRINTS_0_1["default"]


def test_old_gate_strings_warn_and_give_the_same_config():
    verified = _deprecated(lambda: RepairConfig(gate="verified"), "VerifiedGate")
    assert verified == RepairConfig() and verified.fingerprint() == FINGERPRINTS_0_1["default"]
    paper = _deprecated(lambda: RepairConfig.paper(gate="paper"), "PaperGate()")
    assert paper == RepairConfig.paper() and paper.fingerprint() == FINGERPRINTS_0_1["paper"]
    with pytest.raises(ValueError, match="config.gate"):
        RepairConfig(gate="strict")
    with pytest.raises(TypeError, match="config.gate"):
        RepairConfig(gate=SimulationConfig())


def test_old_verify_field_warns_and_repairs_the_same():
    from simfuse.gate import VerifyConfig

    old = _deprecated(lambda: RepairConfig(verify=VerifyConfig(thresholds=OPEN, footprint="mean")), "VerifiedGate")
    new = RepairConfig(gate=VerifiedGate(thresholds=OPEN))
    assert old == new and old.fingerprint() == new.fingerprint() and old.verify is None
    # VerifyConfig's old default footprint "source" beside box_dims "mean" now follows box_dims (D-26.3)
    with pytest.warns(DeprecationWarning):
        assert RepairConfig(verify=VerifyConfig(thresholds=OPEN)) == new
    # with the paper gate the verify settings were unused; they still are
    with pytest.warns(DeprecationWarning):
        assert RepairConfig.paper(verify=VerifyConfig(radius=0.3)) == RepairConfig.paper()
    rng = np.random.default_rng(3)
    memory = _memory(rng, [(4.2, 1.8, 1.5)])
    car = np.array([12.0, 2.0, -0.9, 4.2, 1.8, 1.5, 0.4])
    pts = _scan(rng, [car])
    pseudo = car + [0.3, -0.2, 0, 0, 0, 0, 0.05]
    a = repair_scan(pts, pseudo[None], [1], [0.4], memory, config=old)
    b = repair_scan(pts, pseudo[None], [1], [0.4], memory, config=new)
    assert a.simulated.tolist() == [True]
    np.testing.assert_array_equal(a.boxes, b.boxes)
    np.testing.assert_array_equal(a.points, b.points)


def test_old_memory_methods_and_names_warn_and_answer_the_same():
    rng = np.random.default_rng(4)
    frames = _frames(rng, 6)
    inst = [SourceInstance(f.points[np.all(np.abs(simfuse.boxes.points_to_box_frame(f.points.astype(np.float64), b)
                                                    [:, :3]) <= b[3:6] / 2, axis=1)], b, 1, np.zeros(3), f.frame_id, k)
            for f in frames for k, b in enumerate(f.boxes)]
    memory = ObjectMemory.build(inst, MemoryConfig(descriptor=TINY, index="exact", delta_n=0.5), progress=False)
    new = calibrate(memory, frames, progress=False, min_positives=3, seed=0)
    old = _deprecated(lambda: memory.calibrate(frames, progress=False, min_positives=3, seed=0), "simfuse.gate.calibrate")
    assert old.calibration == new.calibration and old.calibration is not None
    f = frames[0]
    want = VerifiedGate(rule="logistic").query(new, f.points, f.boxes, origin=[0.5, -0.2, 0.1])
    got = _deprecated(lambda: new.query_verified(f.points, f.boxes, origin=[0.5, -0.2, 0.1],
                                                 config=VerifiedGate(rule="logistic")), ".query(memory")
    for x, y in zip(got, want):
        np.testing.assert_array_equal(x, y)
    for name in ("VerifyConfig", "VerifiedMatch", "BUILTIN_THRESHOLDS", "BUILTIN_LOGISTIC"):
        moved = _deprecated(lambda: getattr(simfuse.memory, name), f"simfuse.gate.{name}")
        assert moved is getattr(simfuse.gate, name)
    with pytest.raises(AttributeError):
        simfuse.memory.NoSuchName  # noqa: B018


def test_a_new_spelling_raises_no_deprecation_warning():
    with warnings.catch_warnings():
        warnings.simplefilter("error", DeprecationWarning)
        RepairConfig(gate=VerifiedGate(thresholds=OPEN))
        RepairConfig.paper()
        RepairConfig.verified(gate=VerifiedGate(rule="logistic"))
        dataclasses.replace(RepairConfig(), simulation=SimulationConfig())


def test_the_footprint_follows_box_dims_and_a_disagreeing_one_is_an_error():
    for dims in ("source", "mean", "pseudo"):
        cfg = RepairConfig(simulation=SimulationConfig(heading="pseudo", cone="box", box_dims=dims))
        assert cfg.gate.footprint is None and cfg.active_gate.footprint == dims
        assert RepairConfig(simulation=cfg.simulation, gate=VerifiedGate(footprint=dims)) == cfg
        for other in {"source", "mean", "pseudo"} - {dims}:
            with pytest.raises(ValueError, match=f"config.gate.footprint.*box_dims={dims!r}.*got {other!r}"):
                RepairConfig(simulation=cfg.simulation, gate=VerifiedGate(footprint=other))
    # replacing the simulation of a default config re-binds the footprint (no stale "mean")
    moved = dataclasses.replace(RepairConfig(), simulation=SimulationConfig())
    assert moved.active_gate.footprint == "source"
    # queried alone, the gate uses SimulationConfig()'s box_dims, the one default (D-26.3)
    assert simfuse.gate.default_footprint() == SimulationConfig().box_dims
    # the paper gate ignores box_dims
    assert RepairConfig(gate=PaperGate()).active_gate == PaperGate()


def test_the_gate_object_decides_how_the_repair_queries():
    rng = np.random.default_rng(6)
    memory = _memory(rng, [(4.2, 1.8, 1.5)])
    car = np.array([12.0, 2.0, -0.9, 4.2, 1.8, 1.5, 0.0])
    pts = _scan(rng, [car])
    z = simfuse.encode_crops(pts, car[None], config=TINY)
    paper, ver = PaperGate(), VerifiedGate(thresholds=OPEN)
    q_p = paper.chunk_query(memory, z.descriptors, z.valid)
    q_v = ver.chunk_query(memory, z.descriptors, z.valid)
    assert isinstance(q_p, simfuse.memory.QueryResult) and isinstance(q_v, simfuse.memory.SearchResult)
    assert q_v.index.shape == (1, ver.pool)  # padded with -1 past the memory's entries
    assert not paper.poses(q_p) and ver.poses(q_v) and ver.poses(None)
    m = ver.match(memory, pts, car[None], np.zeros(3), q_v)
    assert isinstance(m, simfuse.gate.VerifiedMatch) and ver.match(memory, pts, car[None], np.zeros(3), m) is m
    with pytest.raises(TypeError, match="paper gate expects a QueryResult"):
        paper.match(memory, pts, car[None], np.zeros(3), q_v)
    with pytest.raises(TypeError, match="verified gate expects a SearchResult or VerifiedMatch"):
        ver.match(memory, pts, car[None], np.zeros(3), q_p)
