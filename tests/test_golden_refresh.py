"""Behaviour unchanged, bit for bit (issue 26): seeded refreshes on the synthetic world give the
edit stores that the code before the restructuring gave. The digests in
``tests/data/golden_refresh.json`` were first written by ``tests/data/make_golden_refresh.py`` on
main 5bc014c and rewritten once since, for the in-box fix of D-25.2 (D-25.3: only ``default`` and
``default_clear_visibility`` changed); a change meant to alter the repair's output rewrites them and
says so in docs/decisions.md."""

from __future__ import annotations

import importlib.util
import json
import warnings
from pathlib import Path

import pytest

DATA = Path(__file__).parent / "data"


def _generator():
    spec = importlib.util.spec_from_file_location("make_golden_refresh", DATA / "make_golden_refresh.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def got():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)  # the generator keeps the old spellings
        return _generator().run_all()


WANT = json.loads((DATA / "golden_refresh.json").read_text())


@pytest.mark.parametrize("name", sorted(k for k in WANT if k != "calibration"))
def test_seeded_refresh_gives_the_same_edit_store(got, name):
    assert got[name]["simulated"] == WANT[name]["simulated"] > 0
    assert got[name]["sha256"] == WANT[name]["sha256"]


def test_seeded_calibration_fits_the_same_thresholds(got):
    assert got["calibration"] == WANT["calibration"]
