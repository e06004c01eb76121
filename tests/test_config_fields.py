"""Every field of MemoryConfig / IndexConfig, DescriptorConfig's crop margin and CMLRConfig reaches
the code it configures (issue 26: "every field set by at least one test"): each test below fails if
the field were ignored. Tiny 48-d descriptors, so it runs in seconds."""

from __future__ import annotations

import numpy as np
import pytest

from simfuse.cmlr import CMLRConfig
from simfuse.descriptor import DescriptorConfig, encode_crops
from simfuse.memory import IndexConfig, MemoryConfig, ObjectMemory, SourceInstance
from simfuse.memory import _assemble, _hnsw
from simfuse.memory import _retrieval as R

TINY = DescriptorConfig(n_points=16, embed_dim=12, n_stages=2, k=4)  # D = 48
N = 200


def _instances(n):
    return [SourceInstance(np.zeros((3, 3), np.float32), np.array([10.0 + i, 0, 0, 4, 2, 1.5, 0]), 1 + i % 2,
                           np.zeros(3), f"f{i // 4}", i % 4) for i in range(n)]


@pytest.fixture(scope="module")
def z():
    return R.structured_unit_vectors(N, TINY.dim, latent=16, n_clusters=10, seed=0)[0]


def _memory(z, **tuning):
    kw = {k: tuning.pop(k) for k in ("index", "storage", "num_threads", "k") if k in tuning}
    cfg = MemoryConfig(descriptor=TINY, tuning=IndexConfig(**{"pca_dim": 8, **tuning}), **kw)
    return ObjectMemory.from_descriptors(z, _instances(len(z)), cfg, progress=False)


def test_projection_follows_pca_dim_pca_sample_and_seed(z):
    base = _memory(z, pca_sample=50)
    assert base._projection.shape == (TINY.dim, 8)
    assert _memory(z, pca_dim=12, pca_sample=50)._projection.shape == (TINY.dim, 12)
    # a sample smaller than the memory: which rows (seed) and how many (pca_sample) change the fit
    assert not np.allclose(np.abs(base._projection), np.abs(_memory(z, pca_sample=50, seed=1)._projection))
    assert not np.allclose(np.abs(base._projection), np.abs(_memory(z, pca_sample=120)._projection))


def test_graph_follows_hnsw_m_ef_construction_space_and_shard_size(z):
    mem = _memory(z, hnsw_m=7, ef_construction=33, hnsw_space="ip", shard_size=70)
    idx = mem._index
    assert idx.space == "ip" and idx.n_shards == 3  # ceil(200 / 70)
    assert {(s.M, s.ef_construction) for s in idx._shards} == {(7, 33)}
    default = _memory(z)._index
    assert default.space == "l2_mips" and default.n_shards == 1
    assert {(s.M, s.ef_construction) for s in default._shards} == {(16, 200)}


def test_queries_pass_ef_search_index_candidates_and_num_threads(z, monkeypatch):
    calls = []
    knn = _hnsw.HnswIndex.knn

    def spy(self, x, k, *, ef, num_threads):
        calls.append((k, ef, num_threads))
        return knn(self, x, k, ef=ef, num_threads=num_threads)

    monkeypatch.setattr(_hnsw.HnswIndex, "knn", spy)
    mem = _memory(z, ef_search=90, index_candidates=50, num_threads=1)
    mem.query_descriptors(z[:3])
    assert calls[-1] == (50, 90, 1)  # 50 > K' = 32 candidates; ef = max(ef_search, candidates)
    mem.with_config(ef_search=20, index_candidates=40, num_threads=2).query_descriptors(z[:3])
    assert calls[-1] == (40, 40, 2)
    assert mem.with_config(k=3).query_descriptors(z[:3]).neighbours.shape == (3, 3)


def test_build_passes_num_threads_and_encodes_chunk_size_instances_per_call(monkeypatch):
    built, encoded = [], []
    build, encode = _hnsw.HnswIndex.build.__func__, _assemble.encode_crops_packed

    def spy_build(cls, vectors, **kw):
        built.append(kw["num_threads"])
        return build(cls, vectors, **kw)

    def spy_encode(points, offsets, boxes, **kw):
        encoded.append(len(boxes))
        return encode(points, offsets, boxes, **kw)

    monkeypatch.setattr(_hnsw.HnswIndex, "build", classmethod(spy_build))
    monkeypatch.setattr(_assemble, "encode_crops_packed", spy_encode)
    rng = np.random.default_rng(0)
    box = np.array([10.0, 0, 0, 4, 2, 1.5, 0])
    inst = [SourceInstance((rng.uniform(-0.5, 0.5, (40, 3)) * box[3:6] + box[:3]).astype(np.float32), box, 1,
                           np.zeros(3), f"f{i}", 0) for i in range(10)]
    cfg = MemoryConfig(descriptor=TINY, num_threads=1, tuning=IndexConfig(pca_dim=8, chunk_size=3))
    ObjectMemory.build(inst, cfg, progress=False)
    assert encoded == [3, 3, 3, 1] and built == [1]
    encoded.clear()
    ObjectMemory.build(inst, MemoryConfig(descriptor=TINY, index="exact"), progress=False)
    assert encoded == [10]


def test_compact_codes_follow_code_dim(z):
    mem = _memory(z, index="exact", storage="compact", code_dim=20)
    assert mem._book.basis.shape == (TINY.dim, 20)
    assert mem._a["codes_hi"].shape[1] + mem._a["codes_lo"].shape[1] == 20
    assert _memory(z, index="exact", storage="compact", code_dim=30)._book.basis.shape == (TINY.dim, 30)


def test_sparse_margin_sets_how_far_a_sparse_crop_reaches():
    box = np.array([[10.0, 0, 0, 4, 2, 1.5, 0]])
    rng = np.random.default_rng(1)
    inside = (rng.uniform(-0.4, 0.4, (5, 3)) * box[0, 3:6] + box[0, :3]).astype(np.float32)
    shell = np.float32([[12.25, 0, 0], [7.75, 0, 0], [10, 1.25, 0], [10, -1.25, 0]])  # 0.25 m outside
    scan = np.concatenate([inside, shell])
    near = DescriptorConfig(n_points=16, embed_dim=12, n_stages=2, k=4, sparse_margin=0.1)
    far = DescriptorConfig(n_points=16, embed_dim=12, n_stages=2, k=4, sparse_margin=0.4)
    assert encode_crops(scan, box, config=near).n_points.tolist() == [5]
    assert encode_crops(scan, box, config=far).n_points.tolist() == [9]


@pytest.mark.parametrize("field, value", [("gamma", 2.5), ("omega_min", 0.6), ("beta", 0.3)])
def test_each_cmlr_field_changes_the_weights_as_method_4_says(field, value):
    s = np.array([0.05, 0.3, 0.7, 0.95])
    cfg = CMLRConfig(**{field: value})
    want = cfg.beta * np.maximum(s ** cfg.gamma, cfg.omega_min) + (1 - cfg.beta)
    np.testing.assert_allclose(cfg.weights(s), want, rtol=1e-12)
    assert not np.allclose(cfg.weights(s), CMLRConfig().weights(s))
