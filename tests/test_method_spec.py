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
