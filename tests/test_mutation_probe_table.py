"""tools/mutation_probe.py's table stays applicable (issue 27): every mutant's old text occurs exactly
once in its file and its test files exist. A failure here means a module moved or changed under a
mutant: re-point ``FILES`` or update the mutant's text (the probe itself is run by hand, not here)."""

from __future__ import annotations

import importlib.util
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _probe():
    spec = importlib.util.spec_from_file_location("simfuse_mutation_probe", ROOT / "tools" / "mutation_probe.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_every_mutant_applies_to_the_current_tree():
    probe = _probe()
    assert probe.check_table(ROOT) == []
    ids = {m.id for m in probe.MUTANTS}
    assert {f"M{i}" for i in range(1, 9)} <= ids  # the eight survivors of the issue-27 audit


def test_a_stale_mutant_is_reported(tmp_path):
    probe = _probe()
    m = probe.MUTANTS[0]
    rel = probe.FILES[m.file]
    (tmp_path / rel).parent.mkdir(parents=True)
    (tmp_path / rel).write_text("nothing to mutate here\n")
    bad = probe.check_table(tmp_path)
    assert any(b.startswith(f"{m.id}: old text found 0 times") for b in bad)
