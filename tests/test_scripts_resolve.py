"""Every import of the scripts in benchmarks/, studies/ and experiments/selftrain/ resolves (issue 26).

Those scripts are not imported by the test suite (most take minutes), so a moved or renamed module
would break them silently. This reads each script's imports with ``ast`` (the script is neither run nor
imported; the modules it names are imported) and
checks that every ``simfuse`` module and name exists, that every sibling import (``import
_gate_study``, ``from _timing import median_s``: scripts run as files find their own folder on
``sys.path``) names a file beside the script, and that package imports of the repository's own
folders (``experiments.selftrain``) name existing files.
"""

from __future__ import annotations

import ast
import importlib
import importlib.util
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
FOLDERS = ("benchmarks", "studies", "experiments")
SCRIPTS = sorted(p for f in FOLDERS for p in (ROOT / f).rglob("*.py")
                 if "tests" not in p.relative_to(ROOT).parts)


def _imports(path: Path):
    """(line, module, names, optional) of every absolute import in ``path``; names None for ``import
    m``; optional when the import sits in a ``try`` whose handler catches ImportError."""
    tree = ast.parse(path.read_text(), str(path))
    optional = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Try) and any(
                isinstance(h.type, ast.Name) and h.type.id in ("ImportError", "ModuleNotFoundError")
                for h in node.handlers):
            optional.update(id(n) for b in node.body for n in ast.walk(b))
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                yield node.lineno, a.name, None, id(node) in optional
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            yield node.lineno, node.module, [a.name for a in node.names], id(node) in optional


def _check(module: str, names):
    """Problems importing ``module`` and taking ``names`` from it (a name may be a submodule)."""
    try:
        mod = importlib.import_module(module)
    except ImportError as e:
        return [f"{module}: {e}"]
    out = []
    for n in names or ():
        if not hasattr(mod, n):
            try:
                importlib.import_module(f"{module}.{n}")
            except ImportError:
                out.append(f"{module} has no {n}")
    return out


def test_the_folders_hold_scripts():
    names = {p.relative_to(ROOT).as_posix() for p in SCRIPTS}
    for expected in ("benchmarks/bench_repair.py", "studies/repair_quality/repair_quality.py",
                     "studies/similarity/similarity_study.py", "experiments/selftrain/ablation.py"):
        assert expected in names


@pytest.mark.parametrize("path", SCRIPTS, ids=lambda p: p.relative_to(ROOT).as_posix())
def test_script_imports_resolve(path, monkeypatch):
    monkeypatch.syspath_prepend(str(ROOT))  # the repository's own folders, as `python -m` from the root
    problems = []
    for line, module, names, optional in _imports(path):
        top = module.split(".")[0]
        where = f"{path.relative_to(ROOT)}:{line}"
        if top == "simfuse" or top in FOLDERS:
            problems += [f"{where}: {p}" for p in _check(module, names)]
        elif (path.parent / f"{top}.py").is_file() or (path.parent / top / "__init__.py").is_file():
            continue  # a sibling: a script run as a file finds its own folder on sys.path
        elif importlib.util.find_spec(top) is None and not optional:
            problems.append(f"{where}: {module} is neither installed nor beside the script")
    assert not problems, "\n".join(problems)
