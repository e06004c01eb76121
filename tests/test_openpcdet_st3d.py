"""The ST3D glue of simfuse.integrations.openpcdet (SELF_TRAIN.SIMFUSE, refresh, resume, CenterHead
per-head weights) and, when a real checkout is given, examples/openpcdet/verify_st3d.py.

``SIMFUSE_ST3D=/path/to/ST3D`` (CVMI-Lab/ST3D 8100ff44) runs verify_st3d.py on it; add
``SIMFUSE_OPENPCDET=/path/to/OpenPCDet`` (8cacccec) for the CenterHead part. The real-checkout
test needs ST3D's own imports (easydict, pyyaml, scikit-image, numba; SharedArray for OpenPCDet)
in this interpreter.
"""

from __future__ import annotations

import dataclasses
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import simfuse.integrations.openpcdet as sp
from simfuse.cmlr import CMLRConfig
from simfuse.io import instances_from_scenes, write_kitti_dataset
from simfuse.memory import MemoryConfig, ObjectMemory
from simfuse.repair import RepairConfig
from simfuse.repair import ScanMismatchError
from simfuse.repair.edit_store import EditStoreError
from simfuse.simulation import SimulationConfig
from simfuse.synthetic import emulate_teacher, generate_scene

ROOT = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("SIMFUSE_SHARED", ROOT.parent / "shared"))


# ------------------------------------------------------------------------------ fixtures
@pytest.fixture(scope="module")
def st3d_world(tmp_path_factory):
    root = tmp_path_factory.mktemp("st3d_glue")
    target = [generate_scene("drone", s) for s in range(2)]
    base = write_kitti_dataset(target, root / "kitti")
    ps = {}
    for i, scene in enumerate(target):
        gb = emulate_teacher(scene, seed=i).as_st3d_gt_boxes()
        gb = gb[gb[:, 8] >= 0.1]
        ps[f"{i:06d}"] = {"gt_boxes": gb, "cls_scores": None, "iou_scores": None,
                          "memory_counter": np.zeros(gb.shape[0])}
    source = [generate_scene("vehicle", s) for s in range(10, 13)]
    memory = ObjectMemory.build(instances_from_scenes(source), config=MemoryConfig(index="exact"), progress=False)
    memory.save(root / "memory")
    ps_dir = root / "ps_label"
    ps_dir.mkdir()

    def load_points(fid):
        return np.fromfile(base / "velodyne" / f"{fid}.bin", dtype=np.float32).reshape(-1, 4)

    return {"root": root, "ps": ps, "ps_dir": ps_dir, "load_points": load_points}


def _cfg(world, **extra):
    # the paper gate: MEMORY_QUERY's deltas are its thresholds, and the hand world's memory is not calibrated
    return {"ENABLED": True, "MEMORY": str(world["root"] / "memory"), "REPAIR_CONFIG": {"GATE": "paper"},
            "MEMORY_QUERY": {"DELTA_1": 0.9, "DELTA_N": 0.9}, "PROGRESS": False, **extra}


# ------------------------------------------------------------------------------ SELF_TRAIN.SIMFUSE
def test_settings_from_cfg(st3d_world):
    s = sp.settings_from_cfg(_cfg(st3d_world, CMLR={"GAMMA": 2.0, "BETA": 1.0}, ON_MISMATCH="raise"))
    assert s.repair and len(s.memory) > 0 and s.on_mismatch == "raise"
    assert s.memory.config.delta_1 == 0.9 and s.memory.config.delta_n == 0.9        # MEMORY_QUERY applied
    assert s.weights == CMLRConfig(gamma=2.0, beta=1.0)
    weights_only = sp.settings_from_cfg({"ENABLED": True, "REPAIR": False})
    assert weights_only.memory is None and weights_only.weights == CMLRConfig()
    with pytest.raises(ValueError, match=r"SELF_TRAIN.SIMFUSE: unknown keys \['MEMORY_DIR'\]"):
        sp.settings_from_cfg({"MEMORY_DIR": "x"})
    with pytest.raises(ValueError, match=r"SELF_TRAIN.SIMFUSE.CMLR: unknown keys \['ALPHA'\]"):
        sp.settings_from_cfg({"REPAIR": False, "CMLR": {"ALPHA": 1}})
    with pytest.raises(ValueError, match="SELF_TRAIN.SIMFUSE.MEMORY: required"):
        sp.settings_from_cfg({"ENABLED": True})
    with pytest.raises(ValueError, match="on_mismatch"):
        sp.settings_from_cfg({"REPAIR": False, "ON_MISMATCH": "loud"})
    with pytest.raises(ValueError, match="beta"):
        sp.settings_from_cfg({"REPAIR": False, "CMLR": {"BETA": 2.0}})
    with pytest.raises(ValueError):                                                  # not a memory directory
        sp.settings_from_cfg({"MEMORY": str(st3d_world["root"] / "kitti")})


def test_settings_processes_key():
    """``PROCESSES`` (default 0) reaches ST3DSettings; bad values name the yaml key (before the memory
    is opened: MEMORY points nowhere here)."""
    assert sp.settings_from_cfg({"REPAIR": False}).processes == 0
    assert sp.settings_from_cfg({"REPAIR": False, "PROCESSES": 3}).processes == 3
    with pytest.raises(ValueError, match=r"SELF_TRAIN.SIMFUSE.PROCESSES: expected an int >= 0, got -1"):
        sp.settings_from_cfg({"MEMORY": "/nowhere", "PROCESSES": -1})
    for bad in (1.5, True, "2"):
        with pytest.raises(TypeError, match=r"SELF_TRAIN.SIMFUSE.PROCESSES: expected an int"):
            sp.settings_from_cfg({"MEMORY": "/nowhere", "PROCESSES": bad})
    with pytest.raises(ValueError, match="processes"):
        sp.ST3DSettings(None, repair=False, processes=-2)


def test_refresh_with_processes_equals_serial(st3d_world, tmp_path, monkeypatch):
    """``PROCESSES: 2`` forks two workers at the refresh (seen by the spy) and gives the store of
    ``PROCESSES: 0``, bit for bit."""
    from .helpers import spy_process_pools

    w = st3d_world
    serial = sp.refresh_edit_store(w["ps"], w["load_points"], sp.settings_from_cfg(_cfg(w)), epoch=4,
                                   out_dir=tmp_path / "p0", origin=[0.0, 0.0, 1.6])
    pools = spy_process_pools(monkeypatch)
    settings = sp.settings_from_cfg(_cfg(w, PROCESSES=2))
    assert settings.processes == 2
    got = sp.refresh_edit_store(w["ps"], w["load_points"], settings, epoch=4, out_dir=tmp_path / "p2",
                                origin=[0.0, 0.0, 1.6])
    assert pools == [2]
    assert list(got) == list(serial) and got.meta == serial.meta and sum(e.n_objects for e in got.values()) > 0
    for fid in serial:
        for a, b in zip(got[fid], serial[fid]):
            np.testing.assert_array_equal(a, b)


def test_settings_repair_config_block():
    from simfuse import RepairConfig, simulation_preset

    base = {"ENABLED": True, "REPAIR": False}
    assert sp.settings_from_cfg(base).repair_config == RepairConfig() == RepairConfig.verified()   # D-11.18
    assert sp.ST3DSettings(memory=None, repair=False).repair_config == RepairConfig()
    s = sp.settings_from_cfg({**base, "REPAIR_CONFIG": {"GATE": "paper", "PRESET": ["vehicle", "drone"]}})
    assert s.repair_config == RepairConfig.paper(simulation=simulation_preset("vehicle", "drone"))
    assert s.repair_config.gate.name == "paper" and s.repair_config.resample is None
    assert s.repair_config.simulation != RepairConfig.paper().simulation            # the preset is not the default
    p = sp.settings_from_cfg({**base, "REPAIR_CONFIG": {"GATE": "paper"}})
    assert p.repair_config == RepairConfig.paper()
    v = sp.settings_from_cfg({**base, "REPAIR_CONFIG": {"GATE": "verified", "CLEAR_REPLACEMENT": True}})
    assert v.repair_config.gate.name == "verified" and v.repair_config.clear_replacement is not None
    assert v.repair_config.simulation == RepairConfig.verified().simulation
    with pytest.raises(ValueError, match="PRESET: only with GATE: paper"):           # the default gate is verified
        sp.settings_from_cfg({**base, "REPAIR_CONFIG": {"PRESET": ["vehicle", "drone"]}})
    with pytest.raises(ValueError, match=r"REPAIR_CONFIG: unknown keys \['DELTA'\]"):
        sp.settings_from_cfg({**base, "REPAIR_CONFIG": {"DELTA": 1}})
    with pytest.raises(ValueError, match="REPAIR_CONFIG.GATE: expected 'paper' or 'verified', got 'strict'"):
        sp.settings_from_cfg({**base, "REPAIR_CONFIG": {"GATE": "strict"}})
    with pytest.raises(ValueError, match="REPAIR_CONFIG.PRESET: only with GATE: paper"):
        sp.settings_from_cfg({**base, "REPAIR_CONFIG": {"GATE": "verified", "PRESET": ["vehicle", "drone"]}})
    with pytest.raises(ValueError, match=r"REPAIR_CONFIG.PRESET: expected \[SOURCE, TARGET\]"):
        sp.settings_from_cfg({**base, "REPAIR_CONFIG": {"PRESET": "vehicle"}})
    with pytest.raises(TypeError, match="CLEAR_REPLACEMENT: expected True or False, got 'yes'"):
        sp.settings_from_cfg({**base, "REPAIR_CONFIG": {"CLEAR_REPLACEMENT": "yes"}})
    with pytest.raises(TypeError, match="REPAIR_CONFIG: expected a mapping"):
        sp.settings_from_cfg({**base, "REPAIR_CONFIG": ["verified"]})


def test_refresh_then_resume(st3d_world):
    w = st3d_world
    settings = sp.settings_from_cfg(_cfg(w))
    store = sp.refresh_edit_store(w["ps"], w["load_points"], settings, epoch=4, out_dir=w["ps_dir"],
                                  origin=[0.0, 0.0, 1.6])
    assert (w["ps_dir"] / "simfuse_e4.npz").is_file() and store.refresh_id == "e4"
    assert sum(e.n_objects for e in store.values()) > 0                 # the comparison below is not vacuous
    want = sp.repair_pseudo_labels(w["ps"], w["load_points"], settings.memory, epoch=4, origin=(0.0, 0.0, 1.6),
                                   config=settings.repair_config, progress=False).store
    for fid in want:
        for a, b in zip(want[fid], store[fid]):
            np.testing.assert_array_equal(a, b)
    # resume: the saved store for exactly these records ...
    again = sp.resume_edit_store(w["ps"], w["ps_dir"] / "ps_label_e4.pkl", w["load_points"], settings,
                                 out_dir=w["ps_dir"], origin=[0.0, 0.0, 1.6])
    assert again.meta == store.meta
    # (the resume's origin is the refresh's, SHIFT_COOR: another one is refused, D-23.1)
    with pytest.raises(ScanMismatchError, match="sensor origin"):
        sp.resume_edit_store(w["ps"], w["ps_dir"] / "ps_label_e4.pkl", w["load_points"], settings, out_dir=w["ps_dir"])
    os.utime(w["ps_dir"] / "simfuse_e4.npz", (1, 1))                     # mark the file: a re-repair rewrites it
    assert sp.resume_edit_store(w["ps"], "ps_label_e4.pkl", w["load_points"], settings, out_dir=w["ps_dir"],
                                origin=[0.0, 0.0, 1.6]).meta \
        == store.meta and (w["ps_dir"] / "simfuse_e4.npz").stat().st_mtime == 1
    # ... records that changed since (another run, INIT_PS): repaired again, for these records
    changed = {k: dict(v, gt_boxes=v["gt_boxes"].copy()) for k, v in w["ps"].items()}
    fid = next(iter(changed))
    changed[fid]["gt_boxes"][0, 0] += 0.5
    new = sp.resume_edit_store(changed, w["ps_dir"] / "ps_label_e4.pkl", w["load_points"], settings,
                               out_dir=w["ps_dir"], origin=[0.0, 0.0, 1.6])
    assert new.meta["pseudo_labels_fingerprint"] == sp.pseudo_labels_fingerprint(changed) != \
        store.meta["pseudo_labels_fingerprint"]
    # ... another REPAIR_CONFIG since: repaired again with the new settings, never the old store
    strict = dataclasses.replace(settings, repair_config=RepairConfig.paper(simulation=SimulationConfig(n_min=10_000)))
    os.utime(w["ps_dir"] / "simfuse_e4.npz", (1, 1))
    redo = sp.resume_edit_store(w["ps"], w["ps_dir"] / "ps_label_e4.pkl", w["load_points"], strict, out_dir=w["ps_dir"],
                                origin=[0.0, 0.0, 1.6])
    assert redo.meta["repair_config"] == strict.repair_config.fingerprint() != store.meta["repair_config"]
    assert (w["ps_dir"] / "simfuse_e4.npz").stat().st_mtime != 1
    with pytest.raises(EditStoreError, match="made with other repair settings"):
        sp.load_edit_store(w["ps_dir"], 4, config=settings.repair_config)
    # INIT_PS (any other file name) is epoch 0, as ST3D dumps it as ps_label_e0.pkl
    init = sp.resume_edit_store(w["ps"], "/data/init_ps.pkl", w["load_points"], settings, out_dir=w["ps_dir"])
    assert init.refresh_id == "e0" and (w["ps_dir"] / "simfuse_e0.npz").is_file()
    off = sp.settings_from_cfg({"REPAIR": False})
    assert sp.refresh_edit_store(w["ps"], w["load_points"], off, epoch=8, out_dir=w["ps_dir"]) is None
    assert not (w["ps_dir"] / "simfuse_e8.npz").exists()
    with pytest.raises(TypeError, match="settings: expected ST3DSettings"):
        sp.refresh_edit_store(w["ps"], w["load_points"], {"MEMORY": "x"}, epoch=0, out_dir=w["ps_dir"])


# ------------------------------------------------------------------------------ CenterHead per head
def _slot_weights_reference(w, labels, class_names, heads, k):
    out = []
    for head in heads:
        ids = [class_names.index(n) + 1 for n in head]
        sw = np.zeros((w.shape[0], k), np.float32)
        for b in range(w.shape[0]):
            mine = [j for j in range(w.shape[1]) if int(labels[b, j]) in ids][:k]
            sw[b, :len(mine)] = w[b, mine]
        out.append(sw)
    return out


def test_centerhead_slot_weights_per_head():
    rng = np.random.default_rng(0)
    names = ["car", "truck", "bus", "ped"]
    heads = [["car"], ["truck", "bus"], ["ped"]]
    for trial in range(20):
        b, g, k = 3, int(rng.integers(0, 9)), int(rng.integers(1, 6))
        labels = rng.integers(-4, 5, (b, g)).astype(np.float32)         # negative = ignored, 0 = padding
        w = rng.uniform(0.1, 1.0, (b, g)).astype(np.float32)
        got = sp.centerhead_slot_weights_per_head(torch.from_numpy(w), torch.from_numpy(labels), names, heads, k)
        want = _slot_weights_reference(w, labels, names, heads, k)
        assert len(got) == len(heads)
        for x, y in zip(got, want):
            np.testing.assert_array_equal(x.numpy(), y)
    with pytest.raises(ValueError, match=r"class_names_each_head\[1\]: \['van'\] not in class_names"):
        sp.centerhead_slot_weights_per_head(torch.ones(1, 2), torch.ones(1, 2), names, [["car"], ["van"]], 4)


def test_anchor_hook_names_a_missing_index():
    with pytest.raises(ValueError, match="anchor_gt_index: None"):
        sp.anchor_reg_weights(torch.ones(1, 4, dtype=torch.long), None, torch.ones(1, 2))


# ------------------------------------------------------------------------------ the patches
def test_patch_files_are_unified_diffs_of_the_documented_files():
    here = ROOT / "examples" / "openpcdet"
    st3d = (here / "st3d.patch").read_text()
    files = sorted({line[6:] for line in st3d.splitlines() if line.startswith("+++ b/")})
    assert files == sorted([
        "pcdet/datasets/augmentor/data_augmentor.py", "pcdet/datasets/augmentor/database_sampler.py",
        "pcdet/datasets/dataset.py", "pcdet/datasets/kitti/kitti_dataset.py",
        "pcdet/datasets/processor/data_processor.py", "pcdet/models/dense_heads/anchor_head_multi.py",
        "pcdet/models/dense_heads/anchor_head_single.py", "pcdet/models/dense_heads/anchor_head_template.py",
        "pcdet/models/dense_heads/target_assigner/axis_aligned_target_assigner.py",
        "pcdet/models/roi_heads/roi_head_template.py",
        "pcdet/models/roi_heads/target_assigner/proposal_target_layer.py", "pcdet/utils/self_training_utils.py",
        "pcdet/utils/simfuse_hooks.py", "tools/train.py", "tools/train_utils/train_st_utils.py"])
    # simfuse is imported by simfuse_hooks only, lazily: no patched module imports it (D-23.3)
    added = [line for line in st3d.splitlines() if line.startswith("+") and not line.startswith("+++")]
    assert not [line for line in added if re.search(r"import simfuse\b(?!_hooks)", line)], \
        "a patched module imports simfuse"
    assert sum("simfuse_hooks as sf_pcdet" in line for line in added) == 9
    readme = (here / "README.md").read_text()
    for f in files:                                                  # the README explains every file
        assert f"`{f}`" in readme, f
    centre = (here / "openpcdet_centerhead.patch").read_text()
    assert [line[6:] for line in centre.splitlines() if line.startswith("+++ b/")] == \
        ["pcdet/models/dense_heads/center_head.py"]
    # CenterHead imports simfuse only inside the branches that weights reach (a SIMFUSE run), never at
    # module level: without the block it runs as upstream, simfuse installed or not
    added = [line[1:] for line in centre.splitlines() if line.startswith("+") and not line.startswith("+++")]
    imports = [line for line in added if re.search(r"^\s*(import|from) simfuse\b", line)]
    assert imports and all(line.startswith(" ") for line in imports), imports
    for key in ("ENABLED", "MEMORY", "REPAIR", "MEMORY_QUERY", "CMLR", "ON_MISMATCH", "PROGRESS"):
        assert f"{key}:" in readme, key                              # every SELF_TRAIN.SIMFUSE key documented


ST3D = os.environ.get("SIMFUSE_ST3D")
DATA = SHARED / "data" / "openpcdet_kitti_mini"


@pytest.mark.slow
@pytest.mark.skipif(not ST3D, reason="SIMFUSE_ST3D is not set (point it at a CVMI-Lab/ST3D 8100ff44 checkout; "
                                     "SIMFUSE_OPENPCDET at an OpenPCDet 8cacccec checkout adds CenterHead)")
def test_verify_st3d_on_a_real_checkout(tmp_path):
    if not (DATA / "kitti_dbinfos_train.pkl").is_file():
        pytest.skip(f"real KITTI mini data not found at {DATA} (set SIMFUSE_SHARED)")
    cmd = [sys.executable, str(ROOT / "examples" / "openpcdet" / "verify_st3d.py"), ST3D, "--data", str(DATA),
           "--workdir", str(tmp_path / "work")]
    if os.environ.get("SIMFUSE_OPENPCDET"):
        cmd += ["--openpcdet", os.environ["SIMFUSE_OPENPCDET"]]
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT / "src"), os.environ.get("PYTHONPATH", "")]))
    r = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=1800)
    print(r.stdout[-6000:])
    assert r.returncode == 0, r.stdout[-4000:] + r.stderr[-4000:]
    assert ", 0 failed" in r.stdout and "[FAIL]" not in r.stdout
    passed = [line for line in r.stdout.splitlines() if line.startswith("[PASS]")]
    for must in ("anchor head, target unit: equals upstream exactly",
                 "anchor head, CMLR weights: rpn_loss_loc / rpn_loss_dir equal the formula",
                 "anchor head, source after target: equals upstream exactly",
                 "RoI head, CMLR weights", "2-worker DataLoader", "refresh e4"):
        assert any(line.startswith("[PASS]") and must in line for line in passed), must
    if os.environ.get("SIMFUSE_OPENPCDET"):
        assert any("CenterHead, CMLR weights" in line for line in passed)


def test_verify_st3d_tells_pristine_from_patched_and_lists_missing_dependencies(tmp_path, monkeypatch):
    """verify_st3d.py takes a checkout the README's `git apply` already patched (D-23.5) and names every
    missing dependency at once."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("verify_st3d", ROOT / "examples" / "openpcdet" / "verify_st3d.py")
    v = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(v)
    ck = tmp_path / "ck"
    (ck / "pcdet").mkdir(parents=True)
    (ck / "pcdet" / "a.py").write_text("x = 1\n")
    patch = tmp_path / "p.patch"
    patch.write_text("--- a/pcdet/a.py\n+++ b/pcdet/a.py\n@@ -1 +1 @@\n-x = 1\n+x = 2\n")
    assert not v.is_patched(ck, patch)
    patched, upstream, state = v.prepare_pair(ck, tmp_path / "w1", "ck", patch)
    assert state == "pristine" and (patched / "pcdet" / "a.py").read_text() == "x = 2\n"
    assert (upstream / "pcdet" / "a.py").read_text() == "x = 1\n"
    v._git_apply([], patch, ck)                                   # what the README's `git apply` does
    assert v.is_patched(ck, patch)
    patched, upstream, state = v.prepare_pair(ck, tmp_path / "w2", "ck", patch)
    assert state == "already patched" and (patched / "pcdet" / "a.py").read_text() == "x = 2\n"
    assert (upstream / "pcdet" / "a.py").read_text() == "x = 1\n"
    monkeypatch.setattr(v, "NEEDS", {"numpy": "numpy", "no_such_mod_a": "pkg-a", "no_such_mod_b": "pkg-b"})
    assert v.missing_dependencies(openpcdet=False) == ["pkg-a", "pkg-b"]
