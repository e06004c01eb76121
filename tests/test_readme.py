"""The README's API example runs as written."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

README = Path(__file__).resolve().parents[1] / "README.md"


def test_readme_python_example_runs(capsys):
    text = README.read_text()
    blocks = re.findall(r"```python\n(.*?)```", text, flags=re.S)
    assert blocks, "README.md has no ```python block"
    namespace: dict = {}
    exec(compile(blocks[0], str(README), "exec"), namespace)
    out = capsys.readouterr().out
    assert "pseudo objects replaced" in out
    w = namespace["weights"]
    assert w.shape == namespace["out"].simulated.shape
    assert ((w > 0) & (w <= 1)).all()


def test_readme_install_version_and_store_sizes_agree_with_the_code(capsys):
    """Issue 23 item 5 (D-23.22, D-23.23): what the README says about installing, the version and
    the memory's size per entry is what the code and `memory build --help` say."""
    import simfuse
    from simfuse.cli import build_parser

    text = README.read_text()
    assert "not on PyPI" in text and 'pip install -e ".[viz]"' in text and "git+https://" in text
    assert "Python ≥ 3.10" in text and "torch ≥ 2.0" in text
    pyproject = (README.parent / "pyproject.toml").read_text()
    assert 'requires-python = ">=3.10"' in pyproject and '"torch>=2.0"' in pyproject
    assert f"`{simfuse.__version__}`" in text and "pre-0.2" not in text
    with pytest.raises(SystemExit):
        build_parser().parse_args(["--version"])
    assert capsys.readouterr().out.strip() == f"simfuse {simfuse.__version__}"
    with pytest.raises(SystemExit):
        build_parser().parse_args(["memory", "build", "--help"])
    help_text = " ".join(capsys.readouterr().out.split())
    for size in ("9.2 kB/entry", "13.2 kB/entry exact", "3.8 kB/entry compact"):
        assert size in help_text, size
    assert "13.2 kB" in text and "9.2 kB" in text and "3.8 kB" in text


def _blocks(lang: str) -> list:
    return re.findall(rf"```{lang}\n(.*?)```", README.read_text(), flags=re.S)


def test_readme_framework_snippets_name_what_exists():
    """The ```py blocks (ST3D / Pi3DET / mmdet3d snippets: they need your data or a framework, so
    they are not run) compile, every simfuse module they import and every attribute they read from
    it exists, and every simfuse type an mmdet3d config names is a class in simfuse.integrations."""
    import ast
    import importlib
    import importlib.util
    import types

    def load(name):
        """The module, or for the mmdet3d adapters (importing mmengine costs ~10 s) a stand-in
        holding the names its source file lists in ``__all__``."""
        if not name.startswith("simfuse.integrations.mmdet3d"):
            return importlib.import_module(name)
        tree = ast.parse(open(importlib.util.find_spec(name).origin).read())
        (names,) = [ast.literal_eval(n.value) for n in tree.body if isinstance(n, ast.Assign)
                    and any(isinstance(t, ast.Name) and t.id == "__all__" for t in n.targets)]
        return types.SimpleNamespace(**{k: object() for k in names})

    blocks = _blocks("py")
    assert len(blocks) >= 3, "expected the Pi3DET and MMDetection3D snippets as ```py blocks"
    checked = 0
    for code in blocks:
        tree = ast.parse(code)
        aliases = {}
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                for a in node.names:
                    if a.name.split(".")[0] == "simfuse":
                        aliases[a.asname or "simfuse"] = load(a.name) if a.asname else importlib.import_module("simfuse")
            elif isinstance(node, ast.ImportFrom) and (node.module or "").split(".")[0] == "simfuse":
                mod = load(node.module)
                for a in node.names:
                    assert hasattr(mod, a.name), f"README: {node.module} has no {a.name}"
                    checked += 1
        for node in ast.walk(tree):
            if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id in aliases:
                assert hasattr(aliases[node.value.id], node.attr), f"README: {node.value.id}.{node.attr} does not exist"
                checked += 1
    assert checked >= 6, checked
    defined = set()
    for path in (README.parent / "src" / "simfuse" / "integrations").glob("*.py"):
        defined |= {n.name for n in ast.walk(ast.parse(path.read_text())) if isinstance(n, ast.ClassDef)}
    named = set(re.findall(r"type='(\w*(?:SimFuse|WithWeight)\w*)'", README.read_text()))
    assert len(named) >= 5, named
    assert named <= defined, f"README names mmdet3d types simfuse does not define: {sorted(named - defined)}"


def test_readme_st3d_yaml_block_is_accepted_by_the_adapter(tmp_path):
    """The ST3D block of the README is a valid SELF_TRAIN.SIMFUSE (its MEMORY pointed at a saved
    memory): settings_from_cfg rejects unknown or missing keys, so a stale key here fails."""
    import yaml

    import simfuse
    from simfuse.integrations.openpcdet import settings_from_cfg
    from simfuse.io import instances_from_scenes
    from simfuse.synthetic import generate_scenes

    (block,) = [b for b in _blocks("yaml") if "SIMFUSE" in b]
    cfg = yaml.safe_load(block)["SELF_TRAIN"]["SIMFUSE"]
    assert cfg["ENABLED"] is True and cfg["MEMORY"]
    memory = simfuse.ObjectMemory.build(instances_from_scenes(generate_scenes("vehicle", [0, 1], progress=False)),
                                        progress=False)
    memory.save(tmp_path / "memory")
    settings = settings_from_cfg({**cfg, "MEMORY": str(tmp_path / "memory")})
    assert settings.memory is not None and len(settings.memory) == len(memory)
    with pytest.raises(ValueError, match="MEMORY"):
        settings_from_cfg({k: v for k, v in cfg.items() if k != "MEMORY"})


def test_readme_and_docs_relative_links_resolve():
    """Every relative markdown link in README.md and docs/*.md names a file or folder that exists
    (files move in issue 26: a stale link fails here, not in a reader's browser)."""
    root = README.parent
    broken = []
    for page in [README, *sorted((root / "docs").glob("*.md"))]:
        for target in re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", page.read_text()):
            if "://" not in target and not (page.parent / target).exists():
                broken.append(f"{page.relative_to(root)}: {target}")
    assert not broken, broken
