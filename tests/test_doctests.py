"""Every docstring example in ``src/simfuse`` runs and gives what it shows (doctest, all modules).

Also: every public function and class of the modules listed in ``FULLY_DOCUMENTED`` carries a
runnable example (``>>>``); ``python tests/test_doctests.py`` lists the public callables of the
other modules that still lack one.
"""

from __future__ import annotations

import doctest
import importlib
import inspect
import pkgutil

import pytest

import simfuse

#: Thin re-exports at the pre-issue-10 module paths (pinned in test_public_api.py): nothing of their own to test.
MOVED_SHIMS = {"simfuse.refresh", "simfuse.edit_store", "simfuse.distributed", "simfuse.view_filters", "simfuse.demo"}
#: Modules that import mmdet3d (subclasses of its transforms and heads): their doctests run in the
#: real-framework tier (tests_frameworks/, `make test-frameworks`), not here.
NEEDS_MMDET3D = {"simfuse.integrations.mmdet3d_pipeline", "simfuse.integrations.mmdet3d_heads"}
MODULES = sorted(m.name for m in pkgutil.walk_packages(simfuse.__path__, "simfuse.")
                 if not m.name.endswith("__main__") and m.name not in MOVED_SHIMS and m.name not in NEEDS_MMDET3D)
FLAGS = doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE

#: Modules whose every public function / class has a docstring example (enforced below).
FULLY_DOCUMENTED = (
    "simfuse.cli", "simfuse.cli.demo", "simfuse.cli._plots", "simfuse.cli._io", "simfuse.cli._parser",
    "simfuse.boxes", "simfuse._iou", "simfuse.sampling", "simfuse.descriptor",
    "simfuse.memory", "simfuse.memory._config", "simfuse.simulation", "simfuse.repair", "simfuse.repair._scan",
    "simfuse.repair.frames", "simfuse.repair.edit_store", "simfuse.simulation.view_filters", "simfuse.cmlr",
    "simfuse.metrics", "simfuse.metrics._ap", "simfuse.metrics._consistency", "simfuse.metrics._recall", "simfuse.metrics._reliability",
    "simfuse.repair.distributed", "simfuse.memory.examples",
    "simfuse.synthetic", "simfuse.synthetic.world", "simfuse.synthetic.sensors", "simfuse.synthetic.scene",
    "simfuse.synthetic.teacher", "simfuse.synthetic.raycast",
    "simfuse.io", "simfuse.io.kitti", "simfuse.io.kitti_eval", "simfuse.io.openpcdet", "simfuse.io.mmdet3d", "simfuse.io.gt_database",
    "simfuse.integrations.openpcdet", "simfuse.integrations.openpcdet_records",
    "simfuse.integrations.openpcdet_labels", "simfuse.integrations.openpcdet_losses",
    "simfuse.integrations.mmdet3d", "simfuse.integrations.mmdet3d_labels", "simfuse.integrations.mmdet3d_files", "simfuse.integrations.mmdet3d_hook",
    "simfuse.integrations.mmdet3d_transform", "simfuse.integrations.mmdet3d_losses", "simfuse.integrations.mmdet3d_checks",
)


def test_every_module_is_walked():
    assert "simfuse.cli" in MODULES and "simfuse.synthetic.world" in MODULES and len(MODULES) > 30


@pytest.mark.parametrize("name", MODULES)
def test_doctests(name, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # examples that write files write them here
    module = importlib.import_module(name)
    finder = doctest.DocTestFinder(exclude_empty=True)
    runner = doctest.DocTestRunner(optionflags=FLAGS)
    failures = []
    for test in finder.find(module, name):
        runner.run(test, out=failures.append)
    assert not failures, "".join(failures)


def _public_callables(module):
    """(name, object) of the functions and classes in ``module.__all__`` (wherever defined)."""
    out = []
    for n in getattr(module, "__all__", ()):
        obj = getattr(module, n, None)
        if inspect.isfunction(obj) or inspect.isclass(obj):
            out.append((n, obj))
    return out


def _has_example(obj) -> bool:
    doc = inspect.getdoc(obj) or ""
    if ">>>" in doc:
        return True
    if inspect.isclass(obj):  # an example in the class docstring or in one of its own public methods
        # Only functions, properties and class/static methods count: a dataclass field's default
        # (an int, say) would otherwise lend the class the docstring of its type.
        def own(m):
            if isinstance(m, (staticmethod, classmethod)):
                m = m.__func__
            return inspect.isfunction(m) or isinstance(m, property)

        return any(">>>" in (inspect.getdoc(m) or "") for k, m in vars(obj).items() if not k.startswith("_") and own(m))
    return False


def _is_public(name: str) -> bool:
    return not any(part.startswith("_") for part in name.split("."))


def missing_examples(modules=None):
    """``[(module, name)]`` of functions/classes in ``__all__`` without a ``>>>`` example, each
    object once, under the first module (in walk order) that exports it. Default: the public
    modules (no ``_`` in the dotted name)."""
    modules = [m for m in MODULES if _is_public(m)] if modules is None else modules
    seen, out = set(), []
    for name in modules:
        module = importlib.import_module(name)
        for n, obj in _public_callables(module):
            if id(obj) in seen:
                continue
            seen.add(id(obj))
            if not _has_example(obj):
                out.append((name, n))
    return out


@pytest.mark.parametrize("name", FULLY_DOCUMENTED)
def test_public_callables_have_examples(name):
    assert missing_examples([name]) == []


if __name__ == "__main__":
    for mod, n in missing_examples():
        print(f"{mod}.{n}")
