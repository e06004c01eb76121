"""Class names in the Object Memory (issue 23 item 2, docs/decisions.md D-23.10/11): recorded at build,
kept by every path that builds or copies a memory, checked against the dataset's names."""

from __future__ import annotations

import json
import shutil
import warnings
from pathlib import Path

import numpy as np
import pytest

from simfuse.descriptor import DescriptorConfig
from simfuse.memory import IndexConfig, MemoryConfig, MemoryFormatError, ObjectMemory, SourceInstance
from simfuse.repair.edit_store import memory_fingerprint

LEGACY = Path(__file__).parent / "data" / "memory_v0_1"


def _instances(n, labels=(1, 2), seed=0):
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        pts = rng.uniform(-1, 1, (12, 4)).astype(np.float32)
        box = np.array([rng.uniform(-20, 20), rng.uniform(-20, 20), -1.0, 4.2, 1.8, 1.5, 0.0])
        out.append(SourceInstance(pts, box, labels[i % len(labels)], np.zeros(3), f"f{i // 4}", i % 4))
    return out


TINY = DescriptorConfig(n_points=16, embed_dim=12, n_stages=2, k=4)  # D = 48: fast builds


@pytest.fixture(scope="module")
def z():
    v = np.random.default_rng(3).normal(size=(60, TINY.dim))
    return (v / np.linalg.norm(v, axis=1, keepdims=True)).astype(np.float32)


def _mem(z, names=("Car", "Pedestrian"), labels=(1, 2), **kw):
    cfg = kw.pop("config", MemoryConfig(descriptor=TINY, index="exact"))
    return ObjectMemory.from_descriptors(z, _instances(len(z), labels), cfg, progress=False, class_names=names, **kw)


# ------------------------------------------------------------------------------------ recording
def test_names_recorded_saved_and_loaded(z, tmp_path):
    mem = _mem(z)
    assert mem.class_names == ("Car", "Pedestrian") and "classes=['Car', 'Pedestrian']" in repr(mem)
    mem.save(tmp_path / "m")
    assert json.loads((tmp_path / "m" / "manifest.json").read_text())["class_names"] == ["Car", "Pedestrian"]
    for mmap in (True, False):
        assert ObjectMemory.load(tmp_path / "m", mmap=mmap).class_names == ("Car", "Pedestrian")


@pytest.mark.parametrize("cfg", [MemoryConfig(descriptor=TINY, index="exact"),
                                 MemoryConfig(descriptor=TINY, index="exact", storage="compact", tuning=IndexConfig(code_dim=32)),
                                 MemoryConfig(descriptor=TINY, tuning=IndexConfig(pca_dim=16, shard_size=20))],
                         ids=["exact", "compact", "shards"])
def test_streaming_builds_keep_names(z, tmp_path, cfg):
    mem = _mem(z, config=cfg, path=tmp_path / "m")  # streamed into the directory, returned memory-mapped
    assert mem.class_names == ("Car", "Pedestrian")
    assert ObjectMemory.load(tmp_path / "m").class_names == ("Car", "Pedestrian")


def test_build_from_points_records_names():
    rng = np.random.default_rng(0)
    cfg = MemoryConfig(descriptor=TINY, index="exact")
    box = np.array([10.0, 0, 0, 4, 2, 1.5, 0])
    pts = (rng.uniform(-0.5, 0.5, (50, 3)) * box[3:6] + box[:3]).astype(np.float32)
    mem = ObjectMemory.build([SourceInstance(pts, box, 1, np.zeros(3), "a", 0)], cfg, progress=False,
                             class_names=["Car"])
    assert mem.class_names == ("Car",)


def test_copies_keep_names(z):
    mem = _mem(z)
    assert mem.with_config(k=3).class_names == ("Car", "Pedestrian")
    assert mem.with_calibration(None).class_names == ("Car", "Pedestrian")


def test_legacy_memory_loads_without_names_and_gets_them(tmp_path):
    legacy = ObjectMemory.load(LEGACY)
    assert legacy.class_names is None
    ids = sorted(set(np.asarray(legacy.labels).tolist()))
    names = [f"c{i}" for i in range(1, max(ids) + 1)]
    named = legacy.with_class_names(names)
    assert named.class_names == tuple(names) and legacy.class_names is None  # a copy
    shutil.copytree(LEGACY, tmp_path / "legacy")
    named_copy = ObjectMemory.load(tmp_path / "legacy").with_class_names(names)
    named_copy.save(tmp_path / "legacy")
    back = ObjectMemory.load(tmp_path / "legacy")
    assert back.class_names == tuple(names) and len(back) == len(legacy)
    np.testing.assert_array_equal(back.descriptors, legacy.descriptors)


# ------------------------------------------------------------------------------------ bad names
@pytest.mark.parametrize("names, err, match", [
    ("Car", TypeError, "got the str 'Car'"),
    ([], ValueError, "at least one class name"),
    (["Car", "Car"], ValueError, r"unique class names, got \['Car'\]"),
    (["Car", 3], TypeError, "got 3"),
    (["Car", ""], TypeError, "non-empty strs"),
    (["Car"], ValueError, r"instances\[1\].*label: expected a class id in 1..1.*got 2"),
])
def test_bad_class_names_at_build(z, names, err, match):
    with pytest.raises(err, match=match):
        _mem(z, names=names)


def test_bad_names_leave_no_directory(z, tmp_path):
    with pytest.raises(ValueError, match="class id in 1..1"):
        _mem(z, names=["Car"], path=tmp_path / "m")
    assert not (tmp_path / "m").exists() and not list(tmp_path.iterdir())


def test_with_class_names_validates_against_ids(z):
    mem = _mem(z, names=None, labels=(1, 3))
    with pytest.raises(ValueError, match=r"names class ids 1..2, but the memory holds entries of class ids \[3\]"):
        mem.with_class_names(["Car", "Van"])
    assert mem.with_class_names(["Car", "Van", "Truck"]).class_names == ("Car", "Van", "Truck")


def test_corrupt_names_in_manifest(z, tmp_path):
    _mem(z).save(tmp_path / "m")
    mf = tmp_path / "m" / "manifest.json"
    m = json.loads(mf.read_text())
    m["class_names"] = ["Car"]  # but the memory holds ids 1 and 2
    mf.write_text(json.dumps(m))
    with pytest.raises(MemoryFormatError, match="manifest.json: corrupt: bad class_names"):
        ObjectMemory.load(tmp_path / "m")


# ------------------------------------------------------------------------------------ checking
def test_check_classes_right_setups_are_silent(z):
    mem = _mem(z)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        mem.check_classes(["Car", "Pedestrian"], where="test")
        mem.check_classes(["Car", "Pedestrian", "Cyclist"], where="test")  # memory holds a subset
        _mem(z, names=["Car", "Pedestrian", "Cyclist"], labels=(1,)).check_classes(["Car"], where="test")
        _mem(z, names=["Car", "Pedestrian", "Cyclist"], labels=(2,)).check_classes(
            ["Car", "Pedestrian"], where="test")


def test_check_classes_another_class_is_an_error(z):
    ped = _mem(z, names=["Pedestrian"], labels=(1,))
    with pytest.raises(ValueError) as exc:
        ped.check_classes(["Car"], where="ST3D SIMFUSE.MEMORY")
    msg = str(exc.value)
    for part in ("ST3D SIMFUSE.MEMORY", "['Pedestrian']", "['Car']", "class ids [1]",
                 "memory 'Pedestrian' vs dataset 'Car'", "simfuse memory build --classes Car", "set-classes"):
        assert part in msg, part


def test_check_classes_order_and_missing_ids(z):
    mem = _mem(z, names=["Car", "Cyclist", "Pedestrian"], labels=(1, 2, 3))  # sorted, not KITTI order
    with pytest.raises(ValueError, match=r"class ids \[2, 3\] disagree"):
        mem.check_classes(["Car", "Pedestrian", "Cyclist"], where="x")
    with pytest.raises(ValueError, match=r"class ids \[3\] disagree.*id 3: memory 'Pedestrian' vs dataset None"):
        mem.check_classes(["Car", "Cyclist"], where="x")
    with pytest.raises(TypeError, match="x: class_names: expected a sequence"):
        mem.check_classes("Car", where="x")
    with pytest.raises(TypeError, match="where"):
        mem.check_classes(["Car"], where="")


def test_check_classes_without_names_warns_once_per_memory(z):
    mem = _mem(z, names=None)
    with pytest.warns(UserWarning, match="hook: the Object Memory records no class names.*set-classes"):
        mem.check_classes(["Car", "Pedestrian"], where="hook")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        mem.check_classes(["Car", "Pedestrian"], where="hook")  # once per memory object
    with pytest.warns(UserWarning):
        _mem(z, names=None).check_classes(["Car"], where="hook")  # another memory object warns again


# ------------------------------------------------------------------------------------ fingerprint
def test_fingerprint_counts_names_only_when_recorded(z):
    bare = _mem(z, names=None)
    named = bare.with_class_names(["Car", "Pedestrian"])
    other = bare.with_class_names(["Car", "Van"])
    assert len({memory_fingerprint(bare), memory_fingerprint(named), memory_fingerprint(other)}) == 3
    assert memory_fingerprint(named) == memory_fingerprint(_mem(z))


def _fingerprint_before_names(memory):
    """memory_fingerprint as it was before class names existed (simfuse 0.1 .. issue 22)."""
    import hashlib

    h = hashlib.sha256()
    cfg = memory.config.to_dict()
    for q in ("k", "delta_1", "delta_n", "ef_search", "num_threads"):
        cfg.pop(q, None)
    h.update(json.dumps({"n": len(memory), "config": cfg}, sort_keys=True).encode())
    h.update(np.ascontiguousarray(memory.labels, np.int64).tobytes())
    h.update(np.ascontiguousarray(memory.boxes, np.float64).tobytes())
    step = max(1, len(memory) // 1024)
    h.update(np.ascontiguousarray(np.asarray(memory.descriptors[::step]), np.float32).tobytes())
    return h.hexdigest()[:16]


def test_fingerprint_of_memories_without_names_unchanged(z):
    # edit stores written before D-23.11 name their memory by this id; it must stay valid
    for mem in (ObjectMemory.load(LEGACY), _mem(z, names=None)):
        assert memory_fingerprint(mem) == _fingerprint_before_names(mem)
    assert memory_fingerprint(_mem(z)) != _fingerprint_before_names(_mem(z))
