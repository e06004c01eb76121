"""ObjectMemory: build, the §2.4 gate, approximate == exact retrieval, bad input (method.md §2.3-§2.4)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from simfuse.memory import _retrieval as R
from simfuse.descriptor import DescriptorConfig, encode_crops
from simfuse.memory import (IndexConfig, MemoryConfig, ObjectMemory, QueryResult, SourceInstance, apply_gate,
                            similarity_study)

D = 2304
BOX = np.array([0.0, 0.0, 0.0, 4.0, 2.0, 1.5, 0.0])


def _instances(n, *, labels=None, frames=None, c=1, seed=0):
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        p = rng.integers(1, 12)
        pts = np.concatenate([rng.uniform(-1, 1, (p, 3)), rng.uniform(0, 1, (p, c))], axis=1).astype(np.float32)
        out.append(SourceInstance(pts, BOX.copy(), int(labels[i]) if labels is not None else 1, np.zeros(3),
                                  frames[i] if frames is not None else f"frame_{i}", i % 7))
    return out


def _controlled(sims):
    """Entries whose cosine to the query e0 is exactly ``float32(sims[j])``: z_j = a e0 + b e_{j+1}."""
    sims = np.asarray(sims, np.float64)
    z = np.zeros((sims.size, D), np.float64)
    z[:, 0] = sims
    z[np.arange(sims.size), np.arange(sims.size) + 1] = np.sqrt(1 - sims ** 2)
    q = np.zeros((1, D), np.float32)
    q[0, 0] = 1
    return z.astype(np.float32), q


def _memory(sims, labels, k=5, delta_1=0.5, delta_n=0.5, index="exact"):
    z, q = _controlled(sims)
    cfg = MemoryConfig(k=k, delta_1=delta_1, delta_n=delta_n, index=index)
    return ObjectMemory.from_descriptors(z, _instances(len(sims), labels=labels), cfg, progress=False), q


def _unit(x):
    return (x / np.linalg.norm(x, axis=1, keepdims=True)).astype(np.float32)


def _assert_same(a: QueryResult, b: QueryResult):
    for name, x, y in zip(QueryResult._fields, a, b):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y), err_msg=name)


# ------------------------------------------------------------------------------------- gate
def test_gate_majority_vote_and_top1():
    mem, q = _memory([0.99, 0.98, 0.97, 0.96, 0.95, 0.1], [1, 2, 2, 1, 2, 1])
    r = mem.query_descriptors(q)
    assert r.accepted[0] and r.label[0] == 2 and r.index[0] == 0
    assert r.similarity[0] == np.float32(0.99)
    np.testing.assert_array_equal(r.neighbours[0], [0, 1, 2, 3, 4])


def test_gate_count_tie_goes_to_larger_summed_similarity():
    # counts 2-2; sums: label 1 = 0.99 + 0.90, label 2 = 0.98 + 0.97 -> 2 wins; top-1 (label 1) is the match
    mem, q = _memory([0.99, 0.98, 0.97, 0.90], [1, 2, 2, 1], k=4)
    r = mem.query_descriptors(q)
    assert r.accepted[0] and r.label[0] == 2 and r.index[0] == 0


def test_gate_full_tie_goes_to_smaller_label():
    mem, q = _memory([0.875, 0.875], [3, 2], k=2)
    r = mem.query_descriptors(q)
    assert r.accepted[0] and r.label[0] == 2
    assert r.index[0] == 0  # equal similarity: the smaller entry index ranks first


def test_gate_delta_n_empties_neighbours_and_rejects():
    mem, q = _memory([0.8, 0.7], [1, 1], delta_1=0.6, delta_n=0.9)
    r = mem.query_descriptors(q)
    assert not r.accepted[0] and r.label[0] == 0 and r.index[0] == -1
    assert r.similarity[0] == np.float32(0.8)
    assert np.all(r.neighbours[0] == -1)


def test_gate_delta_n_filters_voters_inclusively():
    # 0.75 is exact in float32: a == delta_n votes; 0.5 does not -> label 1 wins 2:0 instead of 2:3
    mem, q = _memory([0.9, 0.75, 0.5, 0.5, 0.5], [1, 1, 2, 2, 2], delta_1=0.8, delta_n=0.75)
    r = mem.query_descriptors(q)
    assert r.accepted[0] and r.label[0] == 1
    np.testing.assert_array_equal(r.neighbours[0], [0, 1, -1, -1, -1])


def test_gate_delta_1_is_inclusive():
    # method.md §2.4: accept iff a_top1 >= delta_1. 0.75 and 0.625 are exact in float32, so the top-1
    # cosine equals delta_1 exactly: accepted; a hair above it: rejected.
    mem, q = _memory([0.75, 0.625], [2, 2], delta_1=0.75, delta_n=0.5)
    r = mem.query_descriptors(q)
    assert r.similarity[0] == np.float32(0.75)
    assert r.accepted[0] and r.label[0] == 2 and r.index[0] == 0
    above = mem.with_config(delta_1=float(np.nextafter(0.75, 1.0)))
    r = above.query_descriptors(q)
    assert not r.accepted[0] and r.index[0] == -1 and r.label[0] == 0


def test_gate_delta_1_rejects_but_reports():
    mem, q = _memory([0.9, 0.85], [1, 1], delta_1=0.95, delta_n=0.5)
    r = mem.query_descriptors(q)
    assert not r.accepted[0] and r.label[0] == 0 and r.index[0] == -1
    assert r.similarity[0] == np.float32(0.9)
    np.testing.assert_array_equal(r.neighbours[0], [0, 1, -1, -1, -1])


@pytest.mark.parametrize("index", ["exact", "hnsw", "hnsw_pca"])
def test_k_larger_than_memory_pads(index):
    z, q = _controlled([0.9, 0.8, 0.7])
    cfg = MemoryConfig(k=10, delta_1=0.5, delta_n=0.5, index=index, tuning=IndexConfig(pca_dim=2))
    mem = ObjectMemory.from_descriptors(z, _instances(3, labels=[2, 1, 2]), cfg, progress=False)
    r = mem.query_descriptors(q)
    assert r.neighbours.shape == (1, 10)
    np.testing.assert_array_equal(r.neighbours[0], [0, 1, 2] + [-1] * 7)
    assert r.accepted[0] and r.label[0] == 2
    s = mem.search(q)
    assert s.index.shape == (1, 10) and np.all(np.isneginf(s.similarity[0, 3:]))


def _random_ranked(rng, nq, c, n_entries, n_labels, ties):
    idx = np.stack([rng.permutation(n_entries)[:c] for _ in range(nq)]).astype(np.int64)
    sim = rng.uniform(0.3, 1.0, (nq, c))
    if ties:
        sim = np.round(sim * 8) / 8
    order = np.lexsort((idx, -sim), axis=-1)
    idx, sim = np.take_along_axis(idx, order, 1), np.take_along_axis(sim, order, 1)
    pad = rng.integers(0, c + 1, nq)
    for i, p in enumerate(pad):
        idx[i, p:] = -1
        sim[i, p:] = -np.inf
    return idx, sim, rng.integers(1, n_labels + 1, n_entries)


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), k=st.integers(1, 8), ties=st.booleans(),
       d1=st.sampled_from([0.3, 0.5, 0.75, 0.9]), dn=st.sampled_from([0.3, 0.5, 0.625, 0.9]))
def test_gate_matches_naive(seed, k, ties, d1, dn):
    rng = np.random.default_rng(seed)
    idx, sim, labels = _random_ranked(rng, 20, max(4 * k, 32) if seed % 2 else k, 50, 3, ties)
    a = R.gate(idx, sim, labels, k, d1, dn)
    b = R.gate_naive(idx, sim, labels, k, d1, dn)
    for name, x, y in zip(R.GateResult._fields, a, b):
        np.testing.assert_array_equal(x, y, err_msg=name)


def test_exact_candidates_match_naive():
    z, _ = R.structured_unit_vectors(700, seed=2)
    q = _unit(np.random.default_rng(0).standard_normal((9, D)))
    a = R.exact_candidates(z, np.concatenate([q, z[:5]]), 40)
    b = R.exact_candidates_naive(z, np.concatenate([q, z[:5]]), 40)
    assert [set(r) for r in a] == [set(r) for r in b]
    ia, sa = R.rerank(z, np.concatenate([q, z[:5]]), a)
    assert np.all(np.diff(sa, axis=1) <= 0)
    np.testing.assert_array_equal(ia[9:, 0], np.arange(5))


def test_rerank_matches_naive_with_padding_and_ties():
    z, _ = R.structured_unit_vectors(300, dim=D, seed=4)
    z = np.concatenate([z, z[:3]])  # entries 300-302 duplicate 0-2: exact ties -> smaller index first
    rng = np.random.default_rng(0)
    q = np.concatenate([z[:3], _unit(rng.standard_normal((7, D)))])
    rows = []
    for i in range(10):
        head = [[300, 0], [1, 301], [302, 2]][i] if i < 3 else []
        rows.append(head + [int(x) for x in rng.permutation(303) if x not in head][:37 - len(head)])
    cand = np.array(rows, np.int64)
    cand[5, 30:] = -1
    ia, sa = R.rerank(z, q, cand)
    ib, sb = R.rerank_naive(z, q, cand)
    np.testing.assert_array_equal(ia, ib)
    np.testing.assert_allclose(sa, sb, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(ia[:3, :2], [[0, 300], [1, 301], [2, 302]])
    assert np.all(ia[5, 30:] == -1) and np.all(np.isneginf(sa[5, 30:]))
    with pytest.raises(ValueError, match="candidates"):
        R.rerank(z, q, cand + 400)


# ----------------------------------------------------------------------- approximate == exact
@pytest.fixture(scope="module")
def structured_memory():
    z, cl = R.structured_unit_vectors(1800, seed=5)
    labels = (cl % 3 + 1).astype(np.int64)
    frames = [f"f{i // 20}" for i in range(len(z))]
    cfg = MemoryConfig(delta_1=0.985, delta_n=0.98)
    mem = ObjectMemory.from_descriptors(z, _instances(len(z), labels=labels, frames=frames), cfg, progress=False)
    return mem, z


def test_approximate_equals_exact_structured(structured_memory):
    mem, z = structured_memory
    rng = np.random.default_rng(1)
    fresh, _ = R.structured_unit_vectors(2100, seed=5)  # same generator: new members of the clusters
    q = np.concatenate([fresh[1800:], _unit(z[:100] + 0.01 * rng.standard_normal((100, D)))])
    approx, exact = mem.query_descriptors(q), mem.query_descriptors(q, exact=True)
    assert 0.05 < approx.accepted.mean() < 0.95  # thresholds exercise both outcomes
    _assert_same(approx, exact)
    for flavour in ("hnsw",):
        # not the shipped index: plain HNSW on 2,304 dims needs M = 16, ef = 256 for this set
        other = ObjectMemory.from_descriptors(z, [mem.instance(j) for j in range(len(mem))],
                                              MemoryConfig(index=flavour, delta_1=0.985, delta_n=0.98,
                                                           tuning=IndexConfig(hnsw_m=16, ef_search=256)),
                                              progress=False)
        _assert_same(other.query_descriptors(q), exact)


def test_search_apply_gate_and_with_config(structured_memory):
    mem, z = structured_memory
    q = z[:50]
    s = mem.search(q, k=8)
    assert s.index.shape == (50, 8) and np.all(np.diff(s.similarity, axis=1) <= 0)
    _assert_same(apply_gate(mem, s), mem.query_descriptors(q))
    swept = mem.with_config(delta_1=0.999, delta_n=0.99)
    assert swept.config.delta_1 == 0.999 and mem.config.delta_1 == 0.985
    _assert_same(apply_gate(mem, s, delta_1=0.999, delta_n=0.99), swept.query_descriptors(q))
    with pytest.raises(ValueError, match="query-time"):
        mem.with_config(pca_dim=64)


def test_similarity_study_excludes_same_frame(structured_memory):
    mem, _ = structured_memory
    study = similarity_study(mem, 200, seed=3)
    assert study.similarity.shape == (200, mem.config.k)
    frames = np.asarray(mem.frame_ids)
    assert np.all(study.neighbours >= 0)
    assert np.all(frames[study.neighbours] != frames[study.query_index][:, None])
    loo = similarity_study(mem, 200, seed=3, exclude_same_frame=False)
    assert np.all(loo.neighbours != loo.query_index[:, None])
    assert np.all(loo.similarity[:, 0] >= study.similarity[:, 0])
    d = study.as_dict()
    json.dumps(d)
    assert d["n_queries"] == 200 and d["top1"]["0.5"] <= 1.0


# ---------------------------------------------------------------------- real descriptors
@pytest.fixture(scope="module")
def scene_memory():
    from simfuse.io.gt_database import instances_from_scenes
    from simfuse.synthetic import generate_scene

    scenes = [generate_scene("vehicle", seed=s) for s in range(12)]
    inst = list(instances_from_scenes(scenes))
    mem = ObjectMemory.build(inst, MemoryConfig(delta_1=0.99, delta_n=0.985), progress=False)
    return mem, inst, scenes


def test_real_descriptors_approximate_equals_exact(scene_memory):
    from simfuse.synthetic import generate_scene

    mem, inst, _ = scene_memory
    assert len(mem) == len(inst) and mem.n_skipped == 0 and mem.n_features == 1
    target = generate_scene("drone", seed=77)
    boxes = np.concatenate([target.boxes, [[500.0, 500.0, 0.0, 4.0, 2.0, 1.5, 0.0]]])  # last: empty crop
    a = mem.query(target.points, boxes)
    e = mem.query(target.points, boxes, exact=True)
    _assert_same(a, e)
    assert not a.accepted[-1] and a.index[-1] == -1 and a.label[-1] == 0 and a.similarity[-1] == -1.0
    assert np.all(a.neighbours[-1] == -1)
    enc = encode_crops(target.points, boxes)
    _assert_same(mem.query_descriptors(enc), a)
    _assert_same(mem.query_descriptors(enc.descriptors, descriptor_config=DescriptorConfig()), a)


def test_source_query_finds_itself(scene_memory):
    from simfuse.io.gt_database import instances_from_scenes

    mem, inst, scenes = scene_memory
    sc = scenes[3]
    enc = encode_crops(sc.points, sc.boxes)
    same_crop = enc.valid & (enc.n_points == sc.num_points)
    grown = enc.valid & (enc.n_points > sc.num_points)  # sparse: the query crop was enlarged
    assert same_crop.any() and grown.any() and not enc.valid.all()

    def hits(memory):
        r = memory.search(enc, k=1)
        ok = r.index[:, 0] >= 0
        own = np.zeros(len(ok), bool)
        own[ok] = ((np.asarray(memory.frame_ids)[r.index[ok, 0]] == sc.frame_id)
                   & (np.asarray(memory.box_index)[r.index[ok, 0]] == np.nonzero(ok)[0]))
        return own & (r.similarity[:, 0] > 0.9999), r

    hit, r = hits(mem)  # instances carry context (the enlarged-box points): every crop finds itself
    np.testing.assert_array_equal(hit, enc.valid)
    assert np.all(r.index[~enc.valid, 0] == -1)
    bare = ObjectMemory.build(instances_from_scenes([sc], context_margin=None), MemoryConfig(index="exact"),
                              progress=False)
    hit, _ = hits(bare)  # without context a sparse entry is encoded from its in-box points only
    assert np.all(hit[same_crop]) and not np.any(hit[grown])


def test_context_points_reproduce_scene_crop(scene_memory):
    _, inst, scenes = scene_memory
    sc = scenes[0]
    enc = encode_crops(sc.points, sc.boxes)
    j = int(np.argmin(np.where(enc.n_points > 0, enc.n_points, 10**9)))  # the sparsest crop
    src = [i for i in inst if i.frame_id == sc.frame_id and i.box_index == j][0]
    mem = ObjectMemory.build([src._replace(context=sc.points)], MemoryConfig(index="exact"), progress=False)
    np.testing.assert_allclose(mem.descriptors[0], enc.descriptors[j], atol=1e-6)
    np.testing.assert_array_equal(mem.instance(0).points, src.points)  # stored points: the box only
    assert mem.instance(0).context is None


# ------------------------------------------------------------------------ build and accessors
def test_build_skips_empty_and_round_trips_features():
    rng = np.random.default_rng(0)
    inst = []
    for i in range(7):
        p = 0 if i in (1, 4) else (1 if i == 2 else 40)
        pts = np.concatenate([rng.uniform(-1, 1, (p, 3)) + [i, 0, 0], rng.uniform(0, 1, (p, 2))], axis=1)
        if i == 6:  # points that are not inside the box: nothing to encode
            pts[:, 2] += 10
        inst.append(SourceInstance(pts.astype(np.float32), BOX + [i, 0, 0, 0, 0, 0, 0], 1 + i % 2,
                                   np.array([0.0, 0.0, 1.5]), f"frame_{i}", 10 + i))
    mem = ObjectMemory.build(iter(inst), MemoryConfig(index="exact", tuning=IndexConfig(chunk_size=4)), progress=True)
    assert len(mem) == 4 and mem.n_skipped == 3 and mem.n_features == 2
    assert mem.build_info["skipped_empty"] == 2 and mem.build_info["skipped_unencodable"] == 1
    kept = [0, 2, 3, 5]
    for j, i in enumerate(kept):
        got = mem.instance(j)
        np.testing.assert_array_equal(got.points, inst[i].points)
        assert got.points.shape[1] == 5 and not got.points.flags.writeable
        np.testing.assert_array_equal(got.box, inst[i].box)
        assert (got.label, got.frame_id, got.box_index) == (inst[i].label, inst[i].frame_id, inst[i].box_index)
        np.testing.assert_array_equal(got.origin, [0, 0, 1.5])
    np.testing.assert_array_equal(mem.points_per_entry, [40, 1, 40, 40])
    assert np.allclose(np.linalg.norm(mem.descriptors, axis=1), 1, atol=1e-5)
    with pytest.raises(IndexError):
        mem.instance(4)
    with pytest.raises(ValueError):
        mem.descriptors[0, 0] = 1


def test_empty_memory_is_all_no_match():
    mem = ObjectMemory.build([], progress=False)
    assert len(mem) == 0
    r = mem.query_descriptors(_unit(np.ones((3, D))))
    assert not r.accepted.any() and np.all(r.index == -1) and np.all(r.label == 0)
    assert np.all(r.similarity == -1.0) and r.neighbours.shape == (3, 5) and np.all(r.neighbours == -1)
    only_empty = ObjectMemory.build(_instances(2)[:0] + [SourceInstance(np.zeros((0, 4), np.float32), BOX, 1,
                                                                          np.zeros(3), "a", 0)], progress=False)
    assert len(only_empty) == 0 and only_empty.n_skipped == 1
    r = only_empty.query(np.zeros((10, 4), np.float32), BOX[None])
    assert not r.accepted[0]


def test_zero_query_rows_are_no_match(structured_memory):
    mem, z = structured_memory
    q = np.concatenate([z[:2], np.zeros((1, D), np.float32)])
    r = mem.query_descriptors(q)
    assert r.accepted[:2].all() and not r.accepted[2] and r.similarity[2] == -1.0
    r2 = mem.query_descriptors(z[:2], valid=np.array([True, False]))
    assert r2.accepted[0] and not r2.accepted[1]


def test_torch_in_torch_out(structured_memory):
    torch = pytest.importorskip("torch")
    mem, z = structured_memory
    r = mem.query_descriptors(torch.from_numpy(z[:4]))
    assert isinstance(r.accepted, torch.Tensor) and r.accepted.dtype == torch.bool
    _assert_same(QueryResult(*(x.numpy() for x in r)), mem.query_descriptors(z[:4]))


def test_build_is_deterministic():
    z, _ = R.structured_unit_vectors(600, seed=9)
    inst = _instances(600)
    q = _unit(z[:80] + 0.02 * np.random.default_rng(2).standard_normal((80, D)))
    cfg = MemoryConfig(num_threads=1, delta_1=0.9, delta_n=0.9)
    a = ObjectMemory.from_descriptors(z, inst, cfg, progress=False)
    b = ObjectMemory.from_descriptors(z, inst, cfg, progress=False)
    np.testing.assert_array_equal(a._projection, b._projection)
    np.testing.assert_array_equal(a.search(q, k=20).index, b.search(q, k=20).index)


# --------------------------------------------------------------------------------- bad input
def _one(**kw):
    base = dict(points=np.zeros((5, 4), np.float32), box=BOX, label=1, origin=np.zeros(3), frame_id="f", box_index=0)
    base.update(kw)
    return SourceInstance(**base)


@pytest.mark.parametrize("bad, exc, words", [
    (dict(label=0), ValueError, ["instances[1]", "label", ">= 1"]),
    (dict(points=np.full((5, 4), np.nan, np.float32)), ValueError, ["instances[1]", "points", "NaN"]),
    (dict(box=BOX * [1, 1, 1, 1, 0, 1, 1]), ValueError, ["instances[1]", "box", "positive"]),
    (dict(points=np.zeros((5, 5), np.float32)), ValueError, ["instances[1]", "columns", "features"]),
    (dict(points=np.zeros((5, 2), np.float32)), ValueError, ["instances[1]", "points"]),
    (dict(frame_id=3), TypeError, ["instances[1]", "frame_id"]),
    (dict(origin=np.zeros(2)), ValueError, ["instances[1]", "origin"]),
    (dict(box_index=-1), ValueError, ["instances[1]", "box_index"]),
])
def test_bad_instances_raise_naming_them(bad, exc, words):
    with pytest.raises(exc) as info:
        ObjectMemory.build([_one(), _one(**bad)], MemoryConfig(index="exact"), progress=False)
    for w in words:
        assert w in str(info.value)
    with pytest.raises(TypeError, match="instances\\[0\\]"):
        ObjectMemory.build([np.zeros(3)], progress=False)


def test_bad_queries_raise(structured_memory):
    mem, z = structured_memory
    with pytest.raises(ValueError, match=r"\(Q, 2304\)"):
        mem.query_descriptors(z[:, :100])
    with pytest.raises(ValueError, match="unit-norm"):
        mem.query_descriptors(z[:3] * 2)
    with pytest.raises(ValueError, match="NaN"):
        mem.query_descriptors(np.full((1, D), np.nan, np.float32))
    with pytest.raises(ValueError, match="descriptor config.*sparse_margin"):
        mem.query_descriptors(z[:3], descriptor_config=DescriptorConfig(sparse_margin=0.5))
    with pytest.raises(ValueError, match="boxes.*positive"):
        mem.query(np.zeros((5, 4), np.float32), BOX[None] * [1, 1, 1, 0, 1, 1, 1])
    with pytest.raises(ValueError, match="points"):
        mem.query(np.full((5, 4), np.nan, np.float32), BOX[None])
    with pytest.raises(ValueError, match="descriptors"):
        ObjectMemory.from_descriptors(z[:2] * 3, _instances(2), progress=False)
    with pytest.raises(ValueError, match="descriptors: expected finite"):
        ObjectMemory.from_descriptors(np.full((2, D), np.nan, np.float32), _instances(2), progress=False)
    with pytest.raises(ValueError, match="one row per instance"):
        ObjectMemory.from_descriptors(z[:3], _instances(2), progress=False)
    with pytest.raises(TypeError, match="ObjectMemory.build"):
        ObjectMemory()


@pytest.mark.parametrize("kw, match", [
    (dict(k=0), "config.k"), (dict(delta_1=1.5), "delta_1"), (dict(delta_n=float("nan")), "delta_n"),
    (dict(index="faiss"), "config.index"), (dict(tuning=IndexConfig(pca_dim=2304)), "pca_dim"), (dict(descriptor={}), "descriptor"),
    (dict(num_threads=0), "num_threads"), (dict(delta_1="0.9"), "delta_1"),
])
def test_config_validation(kw, match):
    with pytest.raises((ValueError, TypeError), match=match):
        MemoryConfig(**kw)


def test_config_dict_round_trip():
    cfg = MemoryConfig(k=7, delta_1=0.97, descriptor=DescriptorConfig(frame="ray"), index="hnsw")
    d = json.loads(json.dumps(cfg.to_dict()))
    assert MemoryConfig.from_dict(d) == cfg
    with pytest.raises(ValueError, match="unknown"):
        MemoryConfig.from_dict({**d, "bogus": 1})


def test_build_counts_sparse_entries_without_context():
    from simfuse.descriptor import DescriptorConfig

    rng = np.random.default_rng(5)
    box = np.array([10.0, 0, 0, 4, 2, 1.5, 0])
    few = (rng.uniform(-0.4, 0.4, (5, 3)) * box[3:6] + box[:3]).astype(np.float32)
    many = (rng.uniform(-0.4, 0.4, (60, 3)) * box[3:6] + box[:3]).astype(np.float32)
    cfg = MemoryConfig(descriptor=DescriptorConfig(n_points=16, embed_dim=12, n_stages=2, k=4), index="exact")
    insts = [SourceInstance(few, box, 1, np.zeros(3), "a", 0), SourceInstance(many, box, 1, np.zeros(3), "b", 0),
             SourceInstance(few, box, 1, np.zeros(3), "c", 0, context=many)]
    mem = ObjectMemory.build(insts, cfg, progress=False)
    assert mem.build_info["sparse_without_context"] == 1
