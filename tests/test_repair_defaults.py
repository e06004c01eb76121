"""The library's repair defaults (docs/decisions.md D-11.18): ``RepairConfig()`` is the verified
configuration, ``RepairConfig.paper()`` the paper's repair (the default before D-11.18)."""

from __future__ import annotations

import dataclasses
import warnings

import numpy as np
import pytest

from simfuse.gate import PaperGate, VerifiedGate
from simfuse.repair import RepairConfig, repair_scan
from simfuse.simulation import Resample, SimulationConfig, simulation_preset

from .helpers import WIDE
from .helpers import car_scan as _scan
from .helpers import open_memory as _memory

# the paper's default as it stood before D-11.18, field by field (fingerprint a4e24ef978695f45)
OLD_DEFAULT = dict(simulation=SimulationConfig(), feature_scale=None, beam_pattern=None, visibility=None,
                   gate=PaperGate(), verify=None, resample=None, clear_replacement=None)


def test_default_is_the_verified_configuration():
    cfg = RepairConfig()
    assert cfg == RepairConfig.verified()
    assert cfg.gate.name == "verified" and cfg.resample == Resample() and cfg.gate == VerifiedGate()
    assert cfg.active_gate == VerifiedGate(footprint="mean")  # the registration fits the replacement box (D-26.3)
    assert cfg.simulation == SimulationConfig(heading="pseudo", cone="box", box_dims="mean")
    assert cfg.clear_replacement is None and cfg.beam_pattern is None and cfg.visibility is None
    # verified(**changes) still equals the default with the same changes
    assert RepairConfig.verified(feature_scale=(0.5,)) == RepairConfig(feature_scale=(0.5,))


def test_paper_is_the_old_default_field_by_field():
    paper = RepairConfig.paper()
    assert {f.name for f in dataclasses.fields(RepairConfig)} == set(OLD_DEFAULT)   # no field left unpinned
    for name, want in OLD_DEFAULT.items():
        assert getattr(paper, name) == want, name
    assert paper == RepairConfig(**OLD_DEFAULT) != RepairConfig()
    # edit stores written under the old default still match it (load_edit_store(config=...))
    assert paper.fingerprint() == "a4e24ef978695f45" != RepairConfig().fingerprint()


def test_paper_takes_changes_and_keeps_the_rest():
    preset = simulation_preset("vehicle", "drone")
    cfg = RepairConfig.paper(simulation=preset, feature_scale=(1 / 255,))
    assert cfg.simulation == preset and cfg.gate.name == "paper" and cfg.resample is None
    assert cfg.feature_scale == (1 / 255,)
    # a single field on the default keeps the *verified* rest (documented in the class docstring)
    mixed = RepairConfig(gate=PaperGate())
    assert mixed.resample == Resample() and mixed.simulation.cone == "box" and mixed != RepairConfig.paper()
    with pytest.raises(ValueError, match="config.gate"):
        RepairConfig.paper(gate="strict")


def test_method_md_gate_tests_run_on_the_paper_config():
    # test_repair's §2.4 / Eq. 6 tests (and test_refresh, test_view_filters that import WIDE) use WIDE
    assert WIDE.gate.name == "paper" and WIDE.resample is None
    assert dataclasses.replace(WIDE, simulation=SimulationConfig()) == RepairConfig.paper()


def test_default_on_an_uncalibrated_memory_warns_and_paper_does_not():
    memory = _memory()
    scan, boxes, labels, scores = _scan(6)
    with pytest.warns(UserWarning, match="built-in thresholds"):
        repair_scan(scan, boxes, labels, scores, memory)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        out = repair_scan(scan, boxes, labels, scores, memory, config=RepairConfig.paper())
    assert out.simulated.shape == (boxes.shape[0],) and np.all(out.simulated)   # the open paper gate accepts all
