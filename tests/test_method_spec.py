"""docs/method.md is the spec the docstrings cite: every section they cite exists in it.

Docstrings cite it as ``method.md §2.4`` (or, after the lead's rewrite, ``docs/method.md §2.4``),
also in lists and ranges (``method.md §2.1, §2.2``, ``method.md §2-§4``, ``§2.1–2.2``)."""

from __future__ import annotations

import os
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SPEC = ROOT / "docs" / "method.md"
# a citation: "method.md" (any prefix, e.g. "docs/method.md"), then one or more "§x.y" joined by
# commas, slashes, "and", hyphens or en dashes; a range end may omit its "§" ("§2.1–2.2")
CITATION = re.compile(r"method\.md['’]?s?\s*(§\s*\d+(?:\.\d+)*(?:\s*(?:,|/|and|-|–)\s*§?\s*\d+(?:\.\d+)*)*)")
NUMBER = re.compile(r"\d+(?:\.\d+)*")
HEADING = re.compile(r"^#{2,4}\s+(\d+(?:\.\d+)*)\.?\s", re.M)


def spec_sections(text: str) -> set:
    """Section numbers of the markdown headings ``## 2. ...`` / ``### 2.4 ...`` in ``text``."""
    return set(HEADING.findall(text))


def cited_sections(text: str) -> set:
    """Section numbers cited as ``method.md §...`` in ``text`` (every number of a list or range)."""
    out = set()
    for m in CITATION.finditer(text):
        out.update(n.rstrip(".") for n in NUMBER.findall(m.group(1)))
    return out


def test_citation_parser_reads_both_spellings_lists_and_ranges():
    text = ("see method.md §2.4, §3 and docs/method.md §2.1–2.2; method.md §2-§4. method.md's §1: "
            "docs/method.md §3.2.")
    assert cited_sections(text) == {"2.4", "3", "2.1", "2.2", "2", "4", "1", "3.2"}
    assert cited_sections("integration notes §1.3; the §2.4 re-rank") == set()


def test_heading_parser():
    assert spec_sections("## 1. Conventions\n### 2.1 Crop\n#### 3.2.1 x\n## Not a section\n") == {"1", "2.1", "3.2.1"}


def test_every_section_cited_in_src_exists_in_docs_method_md():
    sections = spec_sections(SPEC.read_text(encoding="utf-8"))
    assert {"1", "2", "2.1", "2.2", "2.3", "2.4", "3", "4", "5"} <= sections
    missing = {}
    n_citations = 0
    for path in sorted((ROOT / "src").rglob("*.py")):
        text = path.read_text(encoding="utf-8")
        cited = cited_sections(text)
        n_citations += len(CITATION.findall(text))
        for s in sorted(cited - sections):
            missing.setdefault(s, []).append(str(path.relative_to(ROOT)))
    assert n_citations > 50, f"expected the docstrings' method.md citations, found {n_citations}"
    assert not missing, f"sections cited in src/ but absent from docs/method.md: {missing}"


def test_sections_cited_by_readme_docs_and_examples_exist():
    sections = spec_sections(SPEC.read_text(encoding="utf-8"))
    for path in [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md")), *sorted((ROOT / "examples").glob("*/README.md"))]:
        if path.name == "decisions.md":  # its older entries cite the team spec (../shared/method.md)
            continue
        missing = cited_sections(path.read_text(encoding="utf-8")) - sections
        assert not missing, f"{path.name} cites sections absent from docs/method.md: {sorted(missing)}"


def _shared() -> Path:
    env = os.environ.get("SIMFUSE_SHARED")
    return Path(env) if env else ROOT.parent / "shared"


@pytest.mark.skipif(not (_shared() / "method.md").is_file(),
                    reason="the team's method.md (SIMFUSE_SHARED or ../shared) is not present")
def test_docs_method_md_keeps_every_section_number_of_the_team_spec():
    """The issues and decisions.md cite the team spec's numbers; the repo's spec keeps them all."""
    team = spec_sections((_shared() / "method.md").read_text(encoding="utf-8"))
    assert team, "no numbered headings found in the team spec"
    assert team <= spec_sections(SPEC.read_text(encoding="utf-8"))


def _verified_gate_settings():
    """The default repair's verified-gate settings: ``RepairConfig().gate`` when it is a gate object
    (issue 26's gate/), else ``RepairConfig().verify`` (the string-gate spelling before it)."""
    from simfuse import RepairConfig

    cfg = RepairConfig()
    return cfg.gate if not isinstance(cfg.gate, str) else cfg.verify


def test_the_defaults_docs_method_md_states_are_the_codes():
    """Each default docs/method.md writes as ``name = value`` is the code's value: a changed
    default fails here until the spec says so."""
    import math

    from simfuse import CMLRConfig, DescriptorConfig, MemoryConfig, RepairConfig, SimulationConfig
    from simfuse.simulation import Resample

    text = SPEC.read_text(encoding="utf-8")
    d, m, s, r, c = DescriptorConfig(), MemoryConfig(), SimulationConfig(), Resample(), CMLRConfig()
    g = _verified_gate_settings()
    rep = RepairConfig().simulation
    expected = [
        f"`sparse_threshold = {d.sparse_threshold}`", f"`sparse_margin = {d.sparse_margin:g}` m",
        f"`n_points = {d.n_points}`", f"`embed_dim = {d.embed_dim}`", f"`n_stages = {d.n_stages}`",
        f"`k = {d.k}`", f"`alpha = {d.alpha:g}`", f"`beta = {d.beta:g}`", f'frame="{d.frame}"',
        f"`K = {m.k}`", f"`delta_1 = {m.delta_1:g}`", f"`delta_n = {m.delta_n:g}`",
        f"`pool = {g.pool}`", f"`candidates = {g.candidates}`", f"`size_tol = {g.size_tol:g}`",
        f"`ground_margin = {g.ground_margin:g}` m", f"`radius = {g.radius:g}` m", f"`bins = {tuple(g.bins)}`",
        f"search = {g.search:g}` m",
        f"`tau_az = tau_el = {math.degrees(s.tau_az):g}°`", f"`n_min = {s.n_min}`", f"`phi_max = {s.phi_max:g}` (default)",
        f'`SimulationConfig(heading="{rep.heading}", cone="{rep.cone}", box_dims="{rep.box_dims}")`',
        f"`neighbours = {r.neighbours}`", f"`[{r.tol_min:g}, {r.tol_max:g}]` m", f"`depth_margin = {r.depth_margin:g}` m",
        f"`gamma = {c.gamma}`", f"`omega_min = {c.omega_min}`", f"`beta = {c.beta}`",
    ]
    assert math.isclose(s.tau_az, s.tau_el)
    assert RepairConfig().resample == Resample() and rep.fit == "scale"
    assert g.register and g.rule == "thresholds"
    missing = [e for e in expected if e not in text]
    assert not missing, f"docs/method.md does not state these code defaults: {missing}"
