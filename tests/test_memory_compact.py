"""Issue 15: compact storage (PCA codes, fixed-point points), streaming atomic builds, format 2."""

from __future__ import annotations

import json
import pickle

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from simfuse.boxes import points_in_boxes_mask
from simfuse.descriptor import DescriptorConfig
from simfuse.memory import IndexConfig, MemoryConfig, ObjectMemory, QueryResult, SourceInstance, similarity_study
from simfuse.memory import _build as B
from simfuse.memory import _codes as C
from simfuse.memory import _retrieval as R
from simfuse.memory import _store as S

SMALL = DescriptorConfig(n_points=16, embed_dim=12, n_stages=2, k=4)
MID = DescriptorConfig(embed_dim=48, n_stages=2)  # D = 192: structured tests stay fast


def _instances(n, seed=0, c=2, size=(4.2, 1.8, 1.5)):
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        box = np.array([rng.uniform(-40, 40), rng.uniform(-40, 40), -1.0, *size, rng.uniform(-3, 3)])
        p = int(rng.integers(1, 60))
        loc = rng.uniform(-0.5, 0.5, (p, 3)) * box[3:6]
        cs, sn = np.cos(box[6]), np.sin(box[6])
        xyz = np.stack([loc[:, 0] * cs - loc[:, 1] * sn, loc[:, 0] * sn + loc[:, 1] * cs, loc[:, 2]], 1) + box[:3]
        pts = np.concatenate([xyz, rng.uniform(0, 255, (p, c))], axis=1).astype(np.float32)
        out.append(SourceInstance(pts, box, int(1 + i % 3), np.zeros(3), f"frame_{i // 7:05d}", i % 7))
    return out


def _same(a: QueryResult, b: QueryResult):
    for name, x, y in zip(QueryResult._fields, a, b):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y), err_msg=name)


@pytest.fixture(scope="module")
def structured():
    z, _ = R.structured_unit_vectors(1500, dim=MID.dim, latent=64, n_clusters=100, seed=3)
    q = R.structured_unit_vectors(1700, dim=MID.dim, latent=64, n_clusters=100, seed=3)[0][1500:]
    return z, q, _instances(1500)


# ------------------------------------------------------------------------------------ points
@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 10_000), length=st.floats(0.5, 20.0), far=st.floats(0.0, 80.0))
def test_fixed_point_points_within_a_hundredth_of_a_millimetre_per_metre(seed, length, far):
    rng = np.random.default_rng(seed)
    m = 5
    counts = rng.integers(0, 40, m)
    off = np.concatenate([[0], np.cumsum(counts)])
    centres = np.stack([rng.uniform(-far, far, m), rng.uniform(-far, far, m), rng.uniform(-2, 2, m)], 1)
    pts = np.concatenate([rng.uniform(-0.5, 0.5, (counts.sum(), 3)) * [length, length / 2, 2.0],
                          rng.uniform(0, 255, (counts.sum(), 1))], 1)
    pts[:, :3] += np.repeat(centres, counts, axis=0)
    pts = pts.astype(np.float32)
    before = pts.copy()
    xyz, scale, feat = C.pack_points(pts, off, centres)
    np.testing.assert_array_equal(pts, before)  # the caller's array is untouched
    assert xyz.dtype == np.int16 and feat.dtype == np.float16 and scale.dtype == np.float32
    for j in range(m):
        a, b = off[j], off[j + 1]
        back = C.unpack_points(xyz[a:b], scale[j], feat[a:b], centres[j])
        err = np.abs(back[:, :3].astype(np.float64) - pts[a:b, :3])
        # half a step (max |offset| / 65534) plus float32 rounding of the coordinates
        bound = np.abs(pts[a:b, :3].astype(np.float64) - centres[j]).max(axis=0, initial=0) / 65534 \
            + 2 * np.spacing(np.float32(far + length + 2))
        assert np.all(err <= bound + 1e-12)
        assert np.all(err <= max(length, 2.0) * 1e-5 + 2 * np.spacing(np.float32(far + length + 2)))
        np.testing.assert_allclose(back[:, 3], pts[a:b, 3], rtol=2 ** -11, atol=0)


def test_fixed_point_points_hand_case_and_in_box_test():
    box = np.array([[30.0, -12.0, -1.0, 4.0, 2.0, 1.6, 0.7]])
    rng = np.random.default_rng(0)
    loc = rng.uniform(-0.5, 0.5, (2000, 3)) * box[0, 3:6]
    c, s = np.cos(0.7), np.sin(0.7)
    xyz = np.stack([loc[:, 0] * c - loc[:, 1] * s, loc[:, 0] * s + loc[:, 1] * c, loc[:, 2]], 1) + box[0, :3]
    pts = np.concatenate([xyz, np.zeros((2000, 1))], 1).astype(np.float32)
    xyz_q, scale, feat = C.pack_points(pts, np.array([0, 2000]), box[:, :3])
    back = C.unpack_points(xyz_q, scale[0], feat, box[0, :3])
    assert np.abs(back[:, :3] - pts[:, :3]).max() < 5e-5  # < 0.05 mm for a 4 m car
    inside = points_in_boxes_mask(pts, box)[0]
    # the in-box test only changes for points within the quantisation error of a face
    assert np.array_equal(points_in_boxes_mask(back, box)[0], inside)
    # a single point and an all-zero axis
    one = np.float32([[30.0, -12.0, -0.5, 7.0]])
    q1, s1, f1 = C.pack_points(one, np.array([0, 1]), box[:, :3])
    np.testing.assert_array_equal(C.unpack_points(q1, s1[0], f1, box[0, :3]), one)


def test_float16_features_out_of_range_are_an_error():
    pts = np.float32([[1, 2, 3, 1e6]])
    with pytest.raises(ValueError, match="float16"):
        C.pack_points(pts, np.array([0, 1]), np.zeros((1, 3)), where="entries 0..0")


# ------------------------------------------------------------------------------------- codes
def test_code_rerank_matches_reference(structured):
    z, q, _ = structured
    book = C.fit_codebook(z, 160, sample=1000, seed=0)
    hi, lo = C.encode_codes(z, book)
    assert hi.dtype == np.int16 and lo.dtype == np.int8 and hi.shape == (1500, 128) and lo.shape == (1500, 32)
    rng = np.random.default_rng(1)
    cand = rng.integers(-1, 1500, (40, 33))
    terms = C.code_queries(q[:40], book)
    fast = C.code_rerank(hi, lo, terms, cand)
    slow = C.code_rerank_naive(hi, lo, terms, cand)
    np.testing.assert_allclose(fast[cand >= 0], slow[cand >= 0], rtol=0, atol=1e-12)
    assert np.all(np.isneginf(fast[cand < 0]))
    # the code similarity is the dot product with the reconstructed rows
    rec = C.code_rows(hi, lo, book).astype(np.float64)
    j = np.maximum(cand, 0)
    want = np.einsum("qd,qcd->qc", q[:40].astype(np.float64), rec[j])
    np.testing.assert_allclose(fast[cand >= 0], want[cand >= 0], atol=1e-6)
    # and close to the exact cosine (structured vectors: a few 1e-4)
    exact = np.einsum("qd,qcd->qc", q[:40].astype(np.float64), z[j].astype(np.float64))
    assert np.abs(fast - exact)[cand >= 0].max() < 5e-3


def test_full_rank_codes_are_near_lossless():
    rng = np.random.default_rng(0)
    z = rng.normal(size=(200, 48)).astype(np.float32)
    z /= np.linalg.norm(z, axis=1, keepdims=True)
    book = C.fit_codebook(z, 48, sample=1000, seed=0)
    hi, lo = C.encode_codes(z, book)
    assert lo.shape[1] == 0  # 48 < 128: all int16
    rec = C.code_rows(hi, lo, book)
    assert np.abs(rec - z).max() < 1e-4


# ---------------------------------------------------------------------------- compact memory
def test_compact_memory_answers_like_its_own_brute_force(structured):
    z, q, inst = structured
    mem = ObjectMemory.from_descriptors(z, inst, MemoryConfig(descriptor=MID, storage="compact", delta_1=0.985, delta_n=0.98,
                                                              tuning=IndexConfig(pca_dim=64, code_dim=96)), progress=False)
    assert mem.config.storage == "compact" and "descriptors" not in mem._a
    approx, brute = mem.query_descriptors(q), mem.query_descriptors(q, exact=True)
    _same(approx, brute)  # the index found every code-ranked top-K entry here
    full = ObjectMemory.from_descriptors(z, inst, MemoryConfig(descriptor=MID, delta_1=0.985,
                                                               delta_n=0.98, tuning=IndexConfig(pca_dim=64)), progress=False)
    ref = full.query_descriptors(q, exact=True)
    # codes are approximate: the accept decision agrees almost always, the top-1 entry less often
    assert np.mean(np.asarray(approx.accepted) == np.asarray(ref.accepted)) >= 0.97
    s1, s2 = mem.search(q, k=5), full.search(q, k=5, exact=True)
    recall = np.mean([len(set(a) & set(b)) / 5 for a, b in zip(s1.index, s2.index)])
    assert recall > 0.6
    # descriptors of a compact memory are reconstructed on access
    view = mem.descriptors
    assert view.shape == z.shape and np.asarray(view[::100]).shape == (15, z.shape[1])
    assert np.abs(np.asarray(view[[3, 7]]) - z[[3, 7]]).max() < 0.05
    study = similarity_study(mem, 50, seed=0)
    assert study.similarity.shape == (50, 5) and np.all(np.isfinite(study.similarity))


@pytest.mark.parametrize("mmap", [True, False])
def test_compact_round_trip_and_entries(structured, tmp_path, mmap):
    z, q, inst = structured
    mem = ObjectMemory.from_descriptors(z[:300], inst[:300], MemoryConfig(descriptor=MID,
                                                                          storage="compact", tuning=IndexConfig(pca_dim=64, code_dim=160)),
                                        progress=False)
    mem.save(tmp_path / "m")
    manifest = json.loads((tmp_path / "m" / S.MANIFEST).read_text())
    assert manifest["format_version"] == 2 and manifest["config"]["storage"] == "compact"
    assert "descriptors.npy" not in manifest["files"] and "points.npy" not in manifest["files"]
    back = ObjectMemory.load(tmp_path / "m", mmap=mmap)
    _same(back.query_descriptors(q), mem.query_descriptors(q))
    for j in (0, 17, 299):
        a, b = back.instance(j), inst[j]
        assert a.points.dtype == np.float32 and a.points.shape == b.points.shape and not a.points.flags.writeable
        assert np.abs(a.points[:, :3] - b.points[:, :3]).max() < 1e-4  # 0.1 mm
        np.testing.assert_allclose(a.points[:, 3:], b.points[:, 3:], rtol=2 ** -11)
        np.testing.assert_array_equal(a.box, b.box)


def test_config_validation():
    with pytest.raises(ValueError, match="config.storage"):
        MemoryConfig(storage="tiny")
    with pytest.raises(ValueError, match="config.tuning.code_dim"):
        MemoryConfig(storage="compact", descriptor=SMALL, tuning=IndexConfig(pca_dim=8))
    assert MemoryConfig(descriptor=SMALL, tuning=IndexConfig(pca_dim=8)).tuning.code_dim == 1024  # unused by exact storage
    assert MemoryConfig.from_dict({k: v for k, v in MemoryConfig().to_dict().items()
                                   if k not in ("storage", "code_dim")}).storage == "exact"


# -------------------------------------------------------------------------- streaming builds
@pytest.mark.parametrize("storage", ["exact", "compact"])
def test_build_into_a_directory_equals_build_then_save(tmp_path, storage):
    inst = _instances(90, seed=4, c=1)
    cfg = MemoryConfig(descriptor=SMALL, storage=storage, tuning=IndexConfig(pca_dim=8, code_dim=40, chunk_size=16))
    ram = ObjectMemory.build(inst, cfg, progress=False)
    disk = ObjectMemory.build(iter(inst), cfg, progress=False, path=tmp_path / "m")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m"]  # no staging directory left
    assert disk.build_info["loaded_from"] == str((tmp_path / "m").absolute())
    assert len(disk) == len(ram) and disk.n_skipped == ram.n_skipped
    for name, arr in ram._a.items():
        np.testing.assert_array_equal(np.asarray(disk._a[name]), np.asarray(arr), err_msg=name)
    q = np.asarray(ObjectMemory.build(inst[:20], MemoryConfig(descriptor=SMALL, index="exact"),
                                      progress=False).descriptors)
    _same(disk.query_descriptors(q), ram.query_descriptors(q))
    ram.save(tmp_path / "saved")
    a = json.loads((tmp_path / "saved" / S.MANIFEST).read_text())["files"]
    b = json.loads((tmp_path / "m" / S.MANIFEST).read_text())["files"]
    assert sorted(a) == sorted(b)
    for name in a:
        if name.endswith(".npy"):
            assert a[name]["sha256"] == b[name]["sha256"], name


class _Interrupted(Exception):
    pass


def test_interrupted_build_leaves_nothing(tmp_path):
    inst = _instances(60, seed=5)
    cfg = MemoryConfig(descriptor=SMALL, tuning=IndexConfig(pca_dim=8, chunk_size=8))
    old = ObjectMemory.build(inst[:10], cfg, progress=False, path=tmp_path / "m")

    def stream(exc):
        for i, x in enumerate(inst):
            if i == 40:
                raise exc
            yield x

    for exc in (_Interrupted("disk full"), KeyboardInterrupt()):
        with pytest.raises(type(exc)):
            ObjectMemory.build(stream(exc), cfg, progress=False, path=tmp_path / "m")
        assert sorted(p.name for p in tmp_path.iterdir()) == ["m"]
        back = ObjectMemory.load(tmp_path / "m")
        assert len(back) == len(old) == 10
    with pytest.raises(_Interrupted):
        ObjectMemory.build(stream(_Interrupted("x")), cfg, progress=False, path=tmp_path / "new")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m"]


def test_build_refuses_a_foreign_target_before_encoding(tmp_path):
    (tmp_path / "notes").mkdir()
    (tmp_path / "notes" / "thesis.tex").write_text("x")
    consumed = []

    def stream():
        for x in _instances(5):
            consumed.append(1)
            yield x

    with pytest.raises(FileExistsError, match="refusing"):
        ObjectMemory.build(stream(), MemoryConfig(descriptor=SMALL, tuning=IndexConfig(pca_dim=8)), progress=False,
                           path=tmp_path / "notes")
    assert not consumed
    ObjectMemory.build(_instances(5), MemoryConfig(descriptor=SMALL, tuning=IndexConfig(pca_dim=8)), progress=False, path=tmp_path / "m")
    with pytest.raises(FileExistsError, match="overwrite"):
        ObjectMemory.build(stream(), MemoryConfig(descriptor=SMALL, tuning=IndexConfig(pca_dim=8)), progress=False,
                           path=tmp_path / "m", overwrite=False)
    assert not consumed


def test_streamed_column_is_a_valid_npy(tmp_path):
    col = B.Column(np.int16, (3,), tmp_path / "c.npy")
    col.append(np.arange(6).reshape(2, 3))
    col.append(np.zeros((0, 3)))
    col.append(np.ones((1, 3)))
    arr = col.finish()
    np.testing.assert_array_equal(arr, [[0, 1, 2], [3, 4, 5], [1, 1, 1]])
    assert np.load(tmp_path / "c.npy").dtype == np.int16
    empty = B.Column(np.float32, (0,), tmp_path / "e.npy").finish()
    assert empty.shape == (0, 0)
    rows = [b for _, b in B.row_blocks(np.load(tmp_path / "c.npy", mmap_mode="r"), 2)]
    np.testing.assert_array_equal(np.concatenate(rows), arr)


def test_format_1_store_still_loads_and_is_exact():
    from pathlib import Path

    store = Path(__file__).parent / "data" / "memory_v0_1"
    manifest = json.loads((store / S.MANIFEST).read_text())
    assert manifest["format_version"] == 1 and "storage" not in manifest["config"]
    mem = ObjectMemory.load(store)
    assert mem.config.storage == "exact"
    np.testing.assert_array_equal(np.asarray(mem.descriptors), np.load(store / "descriptors.npy"))


# ---------------------------------------------------------------------------- gt database
def test_writer_streams_a_generator_like_a_list(tmp_path):
    from simfuse.io import write_openpcdet_gt_database
    from simfuse.synthetic import WorldConfig, generate_scene, sensor_preset

    sensor = sensor_preset("nuscenes_hdl32", azimuth_steps=360)
    world = WorldConfig(num_cars=(3, 5), num_poles=(0, 1), num_walls=(0, 0), num_bushes=(0, 0))
    scenes = [generate_scene(sensor, seed=s, world=world) for s in range(3)]
    a = write_openpcdet_gt_database(scenes, tmp_path / "a", dataset="nuscenes")
    b = write_openpcdet_gt_database((s for s in scenes), tmp_path / "b", dataset="nuscenes")
    ra, rb = pickle.loads(a.read_bytes()), pickle.loads(b.read_bytes())
    assert len(ra["car"]) == len(rb["car"]) > 0
    for x, y in zip(ra["car"], rb["car"]):
        assert x["path"] == y["path"] and (tmp_path / "a" / x["path"]).read_bytes() == (tmp_path / "b" / y["path"]).read_bytes()
    with pytest.raises(ValueError, match="at least one Scene"):
        write_openpcdet_gt_database(iter([]), tmp_path / "c", dataset="nuscenes")
    assert not (tmp_path / "c" / "nuscenes_dbinfos_10sweeps_withvelo.pkl").exists()
    with pytest.raises(TypeError, match="Scene"):
        write_openpcdet_gt_database(iter([scenes[0], "x"]), tmp_path / "d", dataset="nuscenes")
    assert not (tmp_path / "d" / "nuscenes_dbinfos_10sweeps_withvelo.pkl").exists()


@pytest.mark.slow
def test_cli_builds_a_compact_memory_from_a_nuscenes_database(tmp_path, capsys):
    from simfuse.cli import main
    from simfuse.io import write_openpcdet_gt_database
    from simfuse.synthetic import WorldConfig, generate_scene, sensor_preset

    sensor = sensor_preset("nuscenes_hdl32", azimuth_steps=360)
    world = WorldConfig(num_cars=(8, 10), num_poles=(0, 0), num_walls=(0, 0), num_bushes=(0, 0))
    pkl = write_openpcdet_gt_database((generate_scene(sensor, seed=s, world=world) for s in range(4)),
                                      tmp_path / "db", dataset="nuscenes")
    for storage in ("exact", "compact"):
        out = tmp_path / storage
        assert main(["--quiet", "memory", "build", "--dbinfos", str(pkl), "--classes", "car", "--num-point-features",
                     "5", "--out", str(out), "--storage", storage]) == 0
        mem = ObjectMemory.load(out)
        assert mem.config.storage == storage and len(mem) > 10 and mem.n_features == 2
    exact, compact = ObjectMemory.load(tmp_path / "exact"), ObjectMemory.load(tmp_path / "compact")
    np.testing.assert_array_equal(exact.boxes, compact.boxes)
    for j in range(len(exact)):
        assert np.abs(exact.instance(j).points[:, :3] - compact.instance(j).points[:, :3]).max() < 1e-3
    size = {f.name: f.stat().st_size for s in ("exact", "compact") for f in (tmp_path / s).iterdir()}
    # per-entry data (the code book is a fixed ~9 MB, which only a large memory amortises)
    assert size["codes_hi.npy"] + size["codes_lo.npy"] < size["descriptors.npy"] / 7.5
    assert size["points_xyz.npy"] + size["points_feat.npy"] + size["points_scale.npy"] < size["points.npy"] * 0.55
