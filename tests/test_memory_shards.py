"""The HNSW index in shards and in the ``"l2_mips"`` space (issue 15 item 4, docs/decisions.md D-15.5):
the row partition, the norm augmentation against plain inner products, sharded answers against
exact search, the multi-file store (round trip, a corrupt or missing shard named), old stores."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from simfuse.memory import IndexConfig, MemoryConfig, MemoryFormatError, ObjectMemory, SourceInstance
from simfuse.memory import _retrieval as R
from simfuse.memory import _store as S

OLD_STORE = Path(__file__).parent / "data" / "memory_v0_1"


def _instances(n, seed=0):
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        pts = rng.uniform(-1, 1, (5, 4)).astype(np.float32)
        box = np.array([rng.uniform(-20, 20), rng.uniform(-20, 20), -1.0, 4.2, 1.8, 1.5, 0.0])
        out.append(SourceInstance(pts, box, int(1 + i % 3), np.zeros(3), f"f{i // 10}", i % 10))
    return out


def _unit(x):
    return (x / np.linalg.norm(x, axis=1, keepdims=True)).astype(np.float32)


@given(n=st.integers(0, 500), size=st.integers(1, 200))
@settings(max_examples=60, deadline=None)
def test_shard_rows_partition_the_memory(n, size):
    shards = R.shard_count(n, size)
    assert shards == max(1, -(-n // size))
    rows = [R.shard_rows(n, shards, s) for s in range(shards)]
    np.testing.assert_array_equal(np.sort(np.concatenate(rows)), np.arange(n))
    sizes = [r.size for r in rows]
    assert max(sizes) - min(sizes) <= 1 and max(sizes) <= max(size, 1) + 1


def test_l2_mips_augmentation_ranks_like_the_inner_product():
    rng = np.random.default_rng(3)
    x = (rng.standard_normal((300, 16)) * rng.uniform(0.5, 1.5, (300, 1))).astype(np.float32)
    q = rng.standard_normal((40, 16)).astype(np.float32)
    idx = R.HnswIndex([], 16, space="l2_mips", phi=float(np.linalg.norm(x, axis=1).max()))
    xs, qs = idx._stored(x).astype(np.float64), idx._queried(q).astype(np.float64)
    assert xs.shape == (300, 17) and qs.shape == (40, 17)
    np.testing.assert_allclose(np.linalg.norm(xs, axis=1), idx.phi, rtol=1e-6)  # all on one sphere
    d2 = ((qs[:, None, :] - xs[None]) ** 2).sum(-1)
    ip = q.astype(np.float64) @ x.T.astype(np.float64)
    # |q' - x'|^2 = |q|^2 + phi^2 - 2 q.x exactly (up to float32 storage)
    expect = (q.astype(np.float64) ** 2).sum(1)[:, None] + idx.phi ** 2 - 2 * ip
    np.testing.assert_allclose(d2, expect, atol=1e-4)
    assert (np.argsort(d2, axis=1)[:, :5] == np.argsort(-ip, axis=1)[:, :5]).mean() > 0.99


@pytest.mark.parametrize("space", ["l2_mips", "ip"])
def test_sharded_index_finds_the_exact_neighbours(space):
    z, _ = R.structured_unit_vectors(2500, dim=64, latent=24, seed=2)
    q = _unit(z[:200] + 0.02 * np.random.default_rng(0).standard_normal((200, 64)))
    idx = R.HnswIndex.build(z, m=16, ef_construction=200, seed=0, num_threads=1, shard_size=800, space=space)
    assert idx.n_shards == 4 and len(idx) == 2500 and idx.space == space
    got = idx.knn(q, 10, ef=64, num_threads=1)
    assert got.shape == (200, 10) and got.dtype == np.int64
    exact = np.argsort(-(q @ z.T), axis=1, kind="stable")[:, :10]
    recall = np.mean([len(set(a) & set(b)) / 10 for a, b in zip(got, exact)])
    assert recall > 0.98
    assert all(len(set(r)) == 10 for r in got)  # shards hold disjoint rows: no entry twice


def test_sharded_memory_equals_exact_and_round_trips(tmp_path):
    z, cl = R.structured_unit_vectors(1500, seed=5)
    cfg = MemoryConfig(delta_1=0.985, delta_n=0.98, tuning=IndexConfig(shard_size=400))
    mem = ObjectMemory.from_descriptors(z, _instances(len(z)), cfg, progress=False)
    assert mem._index.n_shards == 4
    fresh, _ = R.structured_unit_vectors(1800, seed=5)
    q = fresh[1500:]
    approx, exact = mem.query_descriptors(q), mem.query_descriptors(q, exact=True)
    assert 0.05 < exact.accepted.mean() < 0.95
    same = (approx.accepted == exact.accepted) & (approx.index == exact.index) & (approx.label == exact.label)
    assert same.mean() >= 0.99
    mem.save(tmp_path / "m")
    manifest = json.loads((tmp_path / "m" / S.MANIFEST).read_text())
    names = ["index.bin", "index.1.bin", "index.2.bin", "index.3.bin"]
    assert manifest["index"]["files"] == names and manifest["index"]["shards"] == 4
    assert manifest["index"]["space"] == "l2_mips" and manifest["index"]["phi"] == pytest.approx(
        float(np.linalg.norm(R.project(z, mem._projection), axis=1).max()), rel=1e-6)
    for name in names:
        assert name in manifest["files"]
    back = ObjectMemory.load(tmp_path / "m")
    assert back.config == mem.config and back._index.n_shards == 4
    again = back.query_descriptors(q)
    for name in ("accepted", "index", "label", "similarity"):
        np.testing.assert_array_equal(np.asarray(getattr(again, name)), np.asarray(getattr(approx, name)))


def test_a_corrupt_or_missing_shard_is_named(tmp_path):
    z, _ = R.structured_unit_vectors(300, seed=1)
    mem = ObjectMemory.from_descriptors(z, _instances(300), MemoryConfig(tuning=IndexConfig(shard_size=100)), progress=False)
    mem.save(tmp_path / "m")
    shard = tmp_path / "m" / "index.2.bin"
    data = bytearray(shard.read_bytes())
    data[len(data) // 2] ^= 0xFF
    shard.write_bytes(bytes(data))
    with pytest.raises(MemoryFormatError, match=r"index\.2\.bin"):
        ObjectMemory.load(tmp_path / "m")
    shard.unlink()
    with pytest.raises(MemoryFormatError, match=r"index\.2\.bin"):
        ObjectMemory.load(tmp_path / "m")


def test_manifest_space_must_match_the_config(tmp_path):
    z, _ = R.structured_unit_vectors(120, seed=1)
    ObjectMemory.from_descriptors(z, _instances(120), MemoryConfig(), progress=False).save(tmp_path / "m")
    fn = tmp_path / "m" / S.MANIFEST
    manifest = json.loads(fn.read_text())
    manifest["index"]["space"] = "ip"
    fn.write_text(json.dumps(manifest))
    with pytest.raises(MemoryFormatError, match="hnsw_space"):
        ObjectMemory.load(tmp_path / "m", verify=False)


@pytest.mark.skipif(not OLD_STORE.exists(), reason="tests/data/memory_v0_1 is not in this checkout")
def test_a_store_from_before_sharding_is_one_ip_graph():
    mem = ObjectMemory.load(OLD_STORE)
    assert mem._index.n_shards == 1 and mem._index.space == "ip"
    assert mem.config.tuning.hnsw_space == "ip" and mem.config.tuning.shard_size == max(len(mem), 1)
    # asking for today's defaults still loads it: the old layout is not "another configuration"
    same = ObjectMemory.load(OLD_STORE, config=MemoryConfig.from_dict({
        k: v for k, v in mem.config.to_dict().items() if k not in ("shard_size", "hnsw_space")}))
    assert same._index.n_shards == 1


def test_index_candidates_are_re_ranked_then_cut_to_k_prime():
    z, _ = R.structured_unit_vectors(600, seed=4)
    mem = ObjectMemory.from_descriptors(z, _instances(600), MemoryConfig(), progress=False)
    q = z[:20]
    wide = mem.search(q, k=5)
    narrow = mem.with_config(index_candidates=8).search(q, k=5)
    assert np.asarray(wide.index).shape == (20, 5) == np.asarray(narrow.index).shape
    np.testing.assert_array_equal(np.asarray(wide.index)[:, 0], np.arange(20))  # each finds itself


@pytest.mark.parametrize("kw, match", [
    ({"hnsw_space": "cosine"}, "hnsw_space"),
    ({"shard_size": 0}, "shard_size"),
    ({"index_candidates": 0}, "index_candidates"),
])
def test_index_config_validation(kw, match):
    with pytest.raises(ValueError, match=match):
        IndexConfig(**kw)
