"""The example notebooks run top to bottom (nbclient, the ``python3`` kernel of this interpreter),
and the committed .ipynb files are exactly what examples/build_notebooks.py writes, without outputs."""

from __future__ import annotations

import importlib.util
import os
import sys
from pathlib import Path

import nbclient  # test extras (pip install -e '.[test]')
import nbformat
import pytest

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"
NOTEBOOKS = ("quickstart.ipynb", "gt_database_memory.ipynb", "cmlr_loss.ipynb")


def _execute(nb, cwd: Path, timeout: int = 300):
    env_backend = os.environ.get("MPLBACKEND")
    os.environ["MPLBACKEND"] = "module://matplotlib_inline.backend_inline"
    try:
        client = nbclient.NotebookClient(nb, kernel_name="python3", timeout=timeout,
                                         resources={"metadata": {"path": str(cwd)}})
        return client.execute()
    finally:
        if env_backend is None:
            os.environ.pop("MPLBACKEND", None)
        else:
            os.environ["MPLBACKEND"] = env_backend


def _load_builder():
    spec = importlib.util.spec_from_file_location("build_notebooks", EXAMPLES / "build_notebooks.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_kernel_is_this_interpreter(tmp_path):
    """The ``python3`` kernel resolves to the interpreter running the tests (the venv), so the
    notebooks import this simfuse, not another installation."""
    nb = nbformat.v4.new_notebook(cells=[nbformat.v4.new_code_cell("import sys, simfuse; print(sys.executable); "
                                                                   "print(simfuse.__file__)")])
    out = _execute(nb, tmp_path).cells[0].outputs[0]["text"].split()
    assert Path(out[0]).resolve() == Path(sys.executable).resolve()
    import simfuse

    assert Path(out[1]).resolve() == Path(simfuse.__file__).resolve()


def test_committed_notebooks_are_built_and_clean():
    builder = _load_builder()
    assert set(builder.NOTEBOOKS) == set(NOTEBOOKS)
    for name in NOTEBOOKS:
        nb = nbformat.read(str(EXAMPLES / name), as_version=4)
        nbformat.validate(nb)
        assert nb == builder.build(builder.NOTEBOOKS[name]), f"{name}: re-run python examples/build_notebooks.py"
        for cell in nb.cells:
            if cell.cell_type == "code":
                assert cell.outputs == [] and cell.execution_count is None, f"{name}: committed with outputs"


@pytest.mark.slow
@pytest.mark.parametrize("name", NOTEBOOKS)
def test_notebook_runs(name, tmp_path):
    nb = nbformat.read(str(EXAMPLES / name), as_version=4)
    done = _execute(nb, tmp_path)
    errors = [o for c in done.cells if c.cell_type == "code" for o in c.outputs if o.get("output_type") == "error"]
    assert not errors
    images = [o for c in done.cells if c.cell_type == "code" for o in c.outputs
              if "image/png" in o.get("data", {})]
    assert images, f"{name}: expected at least one picture"
