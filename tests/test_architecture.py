"""The layer rules of docs/architecture.md, enforced on the source with ``ast``; and a memory
saved before the issue-10 move still loads and answers the same."""

from __future__ import annotations

import ast
import json
from pathlib import Path

import numpy as np
import pytest

import simfuse

PKG = Path(simfuse.__file__).parent
DATA = Path(__file__).parent / "data"

FOUNDATION = {"_validation", "_version", "_atomic", "_angles", "_iou", "_median", "_rays", "_rays_kernels", "boxes",
              "sampling", "cmlr"}
#: layer -> simfuse layers it may import besides the foundation (docs/architecture.md).
ALLOWED = {
    "foundation": set(),
    "descriptor": set(),
    "memory": {"descriptor"},
    "simulation": set(),
    "gate": {"descriptor", "memory", "simulation"},
    "repair": {"descriptor", "memory", "simulation", "gate"},
    "metrics": set(),
    "synthetic": set(),
    "io": {"descriptor", "memory", "synthetic"},
    "integrations": {"descriptor", "memory", "simulation", "gate", "repair", "metrics", "synthetic", "io"},
    "cli": {"descriptor", "memory", "simulation", "gate", "repair", "metrics", "synthetic", "io", "integrations"},
    "__init__": {"descriptor", "memory", "simulation", "gate", "repair", "metrics", "synthetic", "io"},
}
#: the deprecated forwards of names that moved from memory/ to gate/ (issue 26; removed in 0.3): the
#: only upward imports, function-level, each listed by file and target
DEPRECATED_UPWARD = {("memory/__init__.py", "simfuse.gate"), ("memory/_verified_api.py", "simfuse.gate")}
#: thin re-exports at the flat layout's old paths (tests/test_public_api.py pins them)
SHIMS = {"refresh", "edit_store", "distributed", "view_filters", "demo"}
FRAMEWORKS = {"pcdet", "mmdet3d", "mmengine", "mmcv", "mmdet"}


def layer_of(top: str) -> str:
    """Layer of a top-level name inside the package (``boxes``, ``memory``, ``__init__`` ...)."""
    name = top[:-3] if top.endswith(".py") else top
    return "foundation" if name in FOUNDATION else name


def source_modules():
    for path in sorted(PKG.rglob("*.py")):
        rel = path.relative_to(PKG)
        if rel.parts[0] in {f"{s}.py" for s in SHIMS} or rel.name == "__main__.py":
            continue
        yield rel, path


def simfuse_imports(rel: Path, tree: ast.AST):
    """(line, top-level simfuse name, full dotted target) of every import of a simfuse module."""
    pkg = ["simfuse", *rel.parts[:-1]]
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = pkg[: len(pkg) - (node.level - 1)]
                target = base + (node.module.split(".") if node.module else [])
            else:
                target = (node.module or "").split(".")
            if target[0] != "simfuse":
                continue
            if len(target) == 1:  # "from .. import x": each name is a module or a re-export
                for alias in node.names:
                    yield node.lineno, alias.name, "simfuse." + alias.name
            else:
                yield node.lineno, target[1], ".".join(target)
        elif isinstance(node, ast.Import):
            for alias in node.names:
                parts = alias.name.split(".")
                if parts[0] == "simfuse" and len(parts) > 1:
                    yield node.lineno, parts[1], alias.name


def violations():
    out = []
    top_names = {p.name[:-3] if p.suffix == ".py" else p.name for p in PKG.iterdir()}
    for rel, path in source_modules():
        own = layer_of(rel.parts[0]) if len(rel.parts) > 1 or rel.name != "__init__.py" else "__init__"
        tree = ast.parse(path.read_text(), str(path))
        for line, top, full in simfuse_imports(rel, tree):
            if top not in top_names:  # a re-exported name imported from the package root
                if own not in {"__init__", "cli", "integrations"}:
                    out.append(f"{rel}:{line} imports {full} from the package root")
                continue
            other = layer_of(top)
            if other in {"foundation", own}:
                continue
            if other in SHIMS:
                out.append(f"{rel}:{line} imports the deprecated path {full}")
            elif other not in ALLOWED[own] and (rel.as_posix(), full) not in DEPRECATED_UPWARD:
                out.append(f"{rel}:{line}: layer {own!r} may not import {full} (layer {other!r})")
        for node in ast.walk(tree):  # frameworks: only in integrations
            names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                     else [node.module or ""] if isinstance(node, ast.ImportFrom) and not node.level else [])
            for n in names:
                if n.split(".")[0] in FRAMEWORKS and own != "integrations":
                    out.append(f"{rel}:{node.lineno} imports the framework module {n}")
    return out


def test_every_layer_imports_only_what_docs_architecture_allows():
    assert not violations(), "\n".join(violations())


def test_the_rule_checker_sees_a_forbidden_import(tmp_path, monkeypatch):
    # the checker must fail on the very imports it exists for: plant one in a copy of the tree
    import shutil

    fake = tmp_path / "simfuse"
    shutil.copytree(PKG, fake, ignore=shutil.ignore_patterns("__pycache__"))
    bad = fake / "memory" / "_planted.py"
    bad.write_text("from ..cli import main\nfrom ..synthetic import Scene\n\ndef f():\n    import mmengine\n")
    import sys

    monkeypatch.setattr(sys.modules[__name__], "PKG", fake)
    found = violations()
    assert any("_planted.py:1" in v and "cli" in v for v in found), found
    assert any("_planted.py:2" in v and "synthetic" in v for v in found), found
    assert any("_planted.py:5" in v and "mmengine" in v for v in found), found


def test_demo_does_not_import_the_cli():
    tree = ast.parse((PKG / "cli" / "demo.py").read_text())
    rel = Path("cli") / "demo.py"
    targets = {full for _, _, full in simfuse_imports(rel, tree)}
    assert "simfuse.cli" not in targets and not any(t in {"simfuse.cli.main"} for t in targets), targets


def test_every_concept_has_its_folder():
    for concept in ("descriptor", "memory", "simulation", "gate", "repair", "metrics", "cli", "io", "integrations",
                    "synthetic"):
        assert (PKG / concept / "__init__.py").is_file(), concept
    flat_private = sorted(p.name for p in PKG.glob("_*.py") if not p.name.startswith("__"))
    assert flat_private == ["_angles.py", "_atomic.py", "_iou.py", "_median.py", "_rays.py", "_rays_kernels.py", "_validation.py",
                            "_version.py"], \
        flat_private


def test_a_memory_saved_by_release_0_1_loads_and_answers_the_same():
    store = DATA / "memory_v0_1"
    want = json.loads((DATA / "memory_v0_1.expected.json").read_text())
    assert want["simfuse_version"] == "0.1.0"
    for mmap in (True, False):
        memory = simfuse.ObjectMemory.load(store, mmap=mmap)
        assert len(memory) == want["n_entries"]
        q = memory.query_descriptors(np.asarray(memory.descriptors[want["query_rows"]]))
        assert q.accepted.tolist() == want["accepted"]
        assert q.index.tolist() == want["index"]
        assert q.label.tolist() == want["label"]
        inst = memory.instance(0)
        np.testing.assert_allclose(np.asarray(inst.box), want["boxes_0"], rtol=0, atol=1e-12)
        assert inst.points.shape[0] == want["n_points_0"]


@pytest.mark.parametrize("mmap", [True, False])
def test_the_old_store_answers_like_a_fresh_build_of_its_entries(mmap):
    # the descriptors in the 0.1 store are what today's encoder computes for the stored points
    memory = simfuse.ObjectMemory.load(DATA / "memory_v0_1", mmap=mmap)
    inst = [memory.instance(i) for i in range(len(memory))]
    rebuilt = simfuse.ObjectMemory.build(inst, memory.config, progress=False)
    assert len(rebuilt) == len(memory)
    cos = np.sum(np.asarray(rebuilt.descriptors) * np.asarray(memory.descriptors), axis=1)
    # sparse entries were encoded with their scan context at build time, which the store does not keep
    dense = np.array([i.points.shape[0] >= memory.config.descriptor.sparse_threshold for i in inst])
    assert dense.any()
    assert cos[dense].min() > 0.99999


#: packages whose __init__.py still holds implementation (issue 26 moves it out): the gate
#: engineer's simulation/ (drop it here when that branch lands)
INIT_WITH_CODE: set = set()


def _is_reexport(node: ast.stmt) -> bool:
    """Imports, the docstring, ``__all__`` and literal constants, and a module ``__getattr__`` (the
    hook that forwards deprecated names until 0.3) — nothing that implements the concept."""
    if isinstance(node, (ast.Import, ast.ImportFrom)):
        return True
    if isinstance(node, ast.Expr) and isinstance(node.value, ast.Constant) and isinstance(node.value.value, str):
        return True  # the docstring
    if isinstance(node, ast.FunctionDef) and node.name == "__getattr__":
        return True
    if isinstance(node, (ast.Assign, ast.AnnAssign)) and node.value is not None:
        try:
            ast.literal_eval(node.value)
            return True
        except ValueError:
            return False
    return False


@pytest.mark.parametrize("init", sorted(p.relative_to(PKG).as_posix() for p in PKG.glob("*/__init__.py")))
def test_package_inits_import_and_reexport_only(init):
    """Issue 26: a package's __init__.py imports and re-exports; the implementation lives in named modules."""
    body = ast.parse((PKG / init).read_text()).body
    code = [f"line {n.lineno}: {type(n).__name__}" for n in body if not _is_reexport(n)]
    if init.split("/")[0] in INIT_WITH_CODE:  # kept honest: once moved out, drop it from the set
        assert code, f"{init} re-exports only now: remove it from INIT_WITH_CODE"
    else:
        assert not code, f"{init} holds code, not only imports and __all__: {code}"
