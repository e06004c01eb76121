"""ObjectMemory.save / load: round trips, memory mapping, atomic writes, clear errors naming files."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

from simfuse.memory import _files as F
from simfuse.memory import _store as S
from simfuse.memory import _retrieval as R
from simfuse.memory import IndexConfig, MemoryConfig, MemoryFormatError, ObjectMemory, QueryResult, SourceInstance

D = 2304


def _instances(n, seed=0, c=2):
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        p = int(rng.integers(1, 30))
        pts = np.concatenate([rng.uniform(-1, 1, (p, 3)), rng.uniform(0, 1, (p, c))], axis=1).astype(np.float32)
        box = np.array([rng.uniform(-20, 20), rng.uniform(-20, 20), -1.0, 4.2, 1.8, 1.5, rng.uniform(-3, 3)])
        out.append(SourceInstance(pts, box, int(1 + i % 3), np.array([0.0, 0.0, 0.1 * i]), f"scene_{i // 9:04d}é", i % 9))
    return out


@pytest.fixture(scope="module")
def built():
    z, _ = R.structured_unit_vectors(800, seed=11)
    inst = _instances(800)
    mem = ObjectMemory.from_descriptors(z, inst, MemoryConfig(delta_1=0.985, delta_n=0.98), progress=False)
    q = np.concatenate([z[:30], R.structured_unit_vectors(900, seed=11)[0][800:]])
    return mem, inst, q


@pytest.fixture()
def saved(built, tmp_path):
    mem, _, _ = built
    path = tmp_path / "mem"
    mem.save(path)
    return path


def _same(a: QueryResult, b: QueryResult):
    for name, x, y in zip(QueryResult._fields, a, b):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y), err_msg=name)


def _leftovers(parent):
    return sorted(p.name for p in parent.iterdir() if p.name.startswith("."))


@pytest.mark.parametrize("mmap", [True, False])
def test_round_trip(built, saved, mmap):
    mem, inst, q = built
    back = ObjectMemory.load(saved, mmap=mmap)
    assert len(back) == len(mem) and back.config == mem.config
    assert back.n_skipped == mem.n_skipped and back.n_features == 2
    assert isinstance(back.descriptors, np.memmap) == mmap and not back.descriptors.flags.writeable
    for name in ("descriptors", "boxes", "labels", "origins", "frame_ids", "box_index"):
        np.testing.assert_array_equal(getattr(back, name), getattr(mem, name), err_msg=name)
    for j in (0, 17, len(mem) - 1):
        a, b = back.instance(j), inst[j]
        np.testing.assert_array_equal(a.points, b.points)
        np.testing.assert_array_equal(a.box, b.box)
        np.testing.assert_array_equal(a.origin, b.origin)
        assert (a.label, a.frame_id, a.box_index) == (b.label, b.frame_id, b.box_index)
    _same(back.query_descriptors(q), mem.query_descriptors(q))
    _same(back.query_descriptors(q, exact=True), mem.query_descriptors(q, exact=True))
    assert _leftovers(saved.parent) == []


def test_manifest_contents(built, saved):
    mem, _, _ = built
    m = json.loads((saved / S.MANIFEST).read_text())
    assert m["format"] == S.FORMAT_NAME and m["format_version"] == S.FORMAT_VERSION
    assert MemoryConfig.from_dict(m["config"]) == mem.config
    assert m["counts"]["entries"] == 800 and m["counts"]["dim"] == D and m["counts"]["features"] == 2
    assert m["index"]["ef_search"] == mem.config.tuning.ef_search and m["index"]["dim"] == mem.config.tuning.pca_dim
    for name, info in m["files"].items():
        assert (saved / name).stat().st_size == info["bytes"] and len(info["sha256"]) == 64


@pytest.mark.parametrize("index", ["exact", "hnsw"])
def test_round_trip_other_index_kinds_and_empty(tmp_path, index):
    z, _ = R.structured_unit_vectors(60, seed=1)
    mem = ObjectMemory.from_descriptors(z, _instances(60), MemoryConfig(index=index), progress=False)
    mem.save(tmp_path / "m")
    assert (tmp_path / "m" / S.INDEX_FILE).exists() == (index != "exact")
    _same(ObjectMemory.load(tmp_path / "m").query_descriptors(z[:5]), mem.query_descriptors(z[:5]))
    empty = ObjectMemory.build([], progress=False)
    empty.save(tmp_path / "e")
    back = ObjectMemory.load(tmp_path / "e")
    assert len(back) == 0 and not back.query_descriptors(z[:2]).accepted.any()


def test_query_time_config_may_change_build_time_may_not(saved):
    back = ObjectMemory.load(saved, config=MemoryConfig(delta_1=0.5, delta_n=0.4, k=3,
                                                        tuning=IndexConfig(ef_search=64)))
    assert back.config.delta_1 == 0.5 and back.config.k == 3 and back.config.tuning.ef_search == 64
    with pytest.raises(MemoryFormatError) as info:
        ObjectMemory.load(saved, config=MemoryConfig(tuning=IndexConfig(pca_dim=64)))
    assert "manifest.json" in str(info.value) and "pca_dim" in str(info.value)
    from simfuse.descriptor import DescriptorConfig

    with pytest.raises(MemoryFormatError, match="descriptor.sparse_margin"):
        ObjectMemory.load(saved, config=MemoryConfig(descriptor=DescriptorConfig(sparse_margin=0.5)))


# ------------------------------------------------------------------------------- bad dirs
def test_missing_and_foreign_directories(tmp_path, saved):
    with pytest.raises(FileNotFoundError, match="nothere"):
        ObjectMemory.load(tmp_path / "nothere")
    (tmp_path / "plain").mkdir()
    with pytest.raises(MemoryFormatError, match="manifest.json: missing"):
        ObjectMemory.load(tmp_path / "plain")
    (saved / S.MANIFEST).write_text(json.dumps({"format": "faiss-index", "format_version": 1}))
    with pytest.raises(MemoryFormatError, match="manifest.json: foreign"):
        ObjectMemory.load(saved)


def test_corrupt_manifest_and_newer_version(saved):
    text = (saved / S.MANIFEST).read_text()
    (saved / S.MANIFEST).write_text(text[: len(text) // 2])
    with pytest.raises(MemoryFormatError, match="manifest.json: corrupt"):
        ObjectMemory.load(saved)
    m = json.loads(text)
    m["format_version"] = S.FORMAT_VERSION + 1
    (saved / S.MANIFEST).write_text(json.dumps(m))
    with pytest.raises(MemoryFormatError, match="newer"):
        ObjectMemory.load(saved)


@pytest.mark.parametrize("verify", [True, False])
def test_truncated_file_named(saved, verify):
    fn = saved / "descriptors.npy"
    with open(fn, "r+b") as f:
        f.truncate(fn.stat().st_size - 100)
    with pytest.raises(MemoryFormatError, match="descriptors.npy: truncated"):
        ObjectMemory.load(saved, verify=verify)


def test_flipped_byte_caught_by_checksum(saved):
    fn = saved / "points.npy"
    data = bytearray(fn.read_bytes())
    data[-5] ^= 0xFF
    fn.write_bytes(bytes(data))
    with pytest.raises(MemoryFormatError, match="points.npy: corrupt"):
        ObjectMemory.load(saved)
    ObjectMemory.load(saved, verify=False)  # documented: without verify only sizes and headers are checked


def test_corrupt_index_caught_even_without_verify(saved):
    fn = saved / S.INDEX_FILE
    data = bytearray(fn.read_bytes())
    data[:64] = bytes(64)
    fn.write_bytes(bytes(data))
    with pytest.raises(MemoryFormatError, match="index.bin: corrupt"):
        ObjectMemory.load(saved, verify=False)


def test_missing_file_and_bad_header_named(saved):
    os.remove(saved / "labels.npy")
    with pytest.raises(MemoryFormatError, match="labels.npy: missing"):
        ObjectMemory.load(saved)


def test_swapped_file_named(saved):
    # a well-formed .npy of the right size but the wrong content type (e.g. copied from elsewhere)
    m = json.loads((saved / S.MANIFEST).read_text())
    arr = np.load(saved / "box_index.npy").astype(np.float64)
    np.save(saved / "box_index.npy", arr)
    info = m["files"]["box_index.npy"]
    info["bytes"] = (saved / "box_index.npy").stat().st_size
    info["sha256"] = S.sha256_file(saved / "box_index.npy")
    (saved / S.MANIFEST).write_text(json.dumps(m))
    with pytest.raises(MemoryFormatError, match="box_index.npy: corrupt: holds <f8"):
        ObjectMemory.load(saved)


# ------------------------------------------------------------------------------ atomicity
def test_failed_save_leaves_old_memory_intact(built, saved, monkeypatch):
    mem, _, q = built
    before = {p.name: p.read_bytes() for p in saved.iterdir()}
    other = ObjectMemory.from_descriptors(np.asarray(mem.descriptors[:50]), _instances(50, seed=3),
                                          MemoryConfig(index="exact"), progress=False)
    real_save = np.save
    calls = []

    def failing_save(f, arr, **kw):
        calls.append(1)
        if len(calls) == 3:
            raise OSError("disk full (simulated)")
        return real_save(f, arr, **kw)

    monkeypatch.setattr(S.np, "save", failing_save)
    with pytest.raises(OSError, match="simulated"):
        other.save(saved)
    monkeypatch.undo()
    assert {p.name: p.read_bytes() for p in saved.iterdir()} == before
    assert _leftovers(saved.parent) == []
    _same(ObjectMemory.load(saved).query_descriptors(q), mem.query_descriptors(q))
    with pytest.raises(OSError, match="simulated"):
        monkeypatch.setattr(S.np, "save", lambda *a, **k: (_ for _ in ()).throw(OSError("simulated")))
        other.save(saved.parent / "fresh")
    assert not (saved.parent / "fresh").exists() and _leftovers(saved.parent) == []


@pytest.mark.parametrize("exchange", [True, False])
def test_overwrite_replaces_completely(built, saved, monkeypatch, exchange):
    mem, _, _ = built
    if not exchange:
        monkeypatch.setattr(F, "_exchange", lambda a, b: False)  # the rename-aside fallback
    small = ObjectMemory.from_descriptors(np.asarray(mem.descriptors[:40]), _instances(40, seed=4),
                                          MemoryConfig(index="exact"), progress=False)
    small.save(saved)
    back = ObjectMemory.load(saved)
    assert len(back) == 40 and not (saved / S.INDEX_FILE).exists()
    assert _leftovers(saved.parent) == []
    with pytest.raises(FileExistsError, match="overwrite=True"):
        small.save(saved, overwrite=False)


def test_refuses_to_replace_a_foreign_directory(built, tmp_path):
    mem, _, _ = built
    d = tmp_path / "home"
    d.mkdir()
    (d / "thesis.tex").write_text("precious")
    with pytest.raises(FileExistsError, match="not a simfuse ObjectMemory"):
        mem.save(d)
    assert (d / "thesis.tex").read_text() == "precious" and _leftovers(tmp_path) == []


def test_resave_onto_own_mmapped_directory(built, saved):
    mem, _, q = built
    back = ObjectMemory.load(saved, mmap=True)
    back.save(saved)
    _same(ObjectMemory.load(saved).query_descriptors(q), mem.query_descriptors(q))
    _same(back.query_descriptors(q), mem.query_descriptors(q))  # old maps stay valid after the swap
