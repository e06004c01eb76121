"""repair_frames and the EditStore file."""

from __future__ import annotations

import numpy as np
import pytest

from simfuse.repair.edit_store import EditStore, EditStoreError, memory_fingerprint
from simfuse.repair.frames import Frame, repair_frames
from simfuse.gate import VerifiedGate
from simfuse.repair import RepairConfig, ScanEdit, apply_edit, repair_scan

from .helpers import eq6_literal
from .helpers import WIDE
from .helpers import car_scan as _scan
from .helpers import open_memory as _memory


@pytest.fixture(scope="module")
def memory():
    return _memory(n=16, seed=3)


def _frames(n=5):
    out = []
    for i in range(n):
        scan, boxes, labels, scores = _scan(100 + i, n_boxes=3 + i % 2)
        out.append(Frame(f"f{i:03d}", scan, boxes, labels, scores))
    return out


def test_repair_frames_equals_per_frame(memory):
    frames = _frames()
    res = repair_frames(iter(frames), memory, config=WIDE, refresh_id="e4", chunk_frames=2, progress=False)
    assert list(res.store) == [f.frame_id for f in frames]
    assert res.store.meta["simulated"] > 0
    for f in frames:
        one = repair_scan(f.points, f.boxes, f.labels, f.scores, memory, config=WIDE)
        got = res.store[f.frame_id]
        # the batched path (one query per chunk) and the per-frame path agree field by field
        for name, x, y in zip(ScanEdit._fields, got, one.edit):
            np.testing.assert_array_equal(x, y, err_msg=name)
        for name in ("boxes", "labels", "scores", "simulated"):
            np.testing.assert_array_equal(getattr(res.labels[f.frame_id], name), getattr(one, name), err_msg=name)
        # and the stored edit replays to Eq. 6 built without apply_edit
        np.testing.assert_array_equal(apply_edit(f.points, got), eq6_literal(f.points, f.boxes[got.rows], got.points))
        np.testing.assert_array_equal(got.rows, np.flatnonzero(one.simulated))


def test_repair_frames_gives_simulated_rows_the_voted_class():
    # every entry is class 2, so every vote is 2 (method.md §2.4); the teacher said 1 or 3
    mem = _memory(n=16, seed=3, label=2)
    frames = [f._replace(labels=np.where(np.arange(f.labels.size) % 2, 3, 1)) for f in _frames(3)]
    res = repair_frames(frames, mem, config=WIDE, refresh_id="e2", progress=False)
    n = 0
    for f in frames:
        lab = res.labels[f.frame_id]
        assert lab.simulated.any()
        np.testing.assert_array_equal(lab.labels[lab.simulated], 2)
        np.testing.assert_array_equal(lab.labels[~lab.simulated], f.labels[~lab.simulated])
        np.testing.assert_array_equal(res.store[f.frame_id].labels, 2)
        n += int(lab.simulated.sum())
    assert n == res.store.meta["simulated"]


def test_store_round_trip_and_header_checks(memory, tmp_path):
    frames = _frames(4)
    res = repair_frames(frames, memory, config=WIDE, refresh_id="e8", progress=False)
    path = res.store.save(tmp_path / "simfuse_e8.npz")
    back = EditStore.load(path, refresh_id="e8", memory=memory)
    assert back.memory_id == memory_fingerprint(memory) == res.store.memory_id
    assert list(back) == list(res.store)
    for fid in back:
        a, b = back[fid], res.store[fid]
        for x, y in zip(a, b):
            np.testing.assert_array_equal(x, y)
    with pytest.raises(EditStoreError, match=r"from refresh 'e8', expected 'e12'"):
        EditStore.load(path, refresh_id="e12")
    other = _memory(n=16, seed=4)
    with pytest.raises(EditStoreError, match="made with memory"):
        EditStore.load(path, memory=other)


def test_store_empty_frames_and_missing(memory, tmp_path):
    strict = memory.with_config(delta_1=1.0, delta_n=1.0)
    res = repair_frames(_frames(2), strict, config=WIDE, refresh_id="e0", progress=False)
    back = EditStore.load(res.store.save(tmp_path / "s.npz"))
    assert all(back[f].n_objects == 0 for f in back)
    with pytest.raises(KeyError):
        back["nope"]
    assert back.get("nope") is None


def test_store_bad_files(tmp_path, memory):
    with pytest.raises(EditStoreError, match="not found"):
        EditStore.load(tmp_path / "missing.npz")
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"PK\x03\x04 not really a zip")
    with pytest.raises(EditStoreError, match="junk.npz"):
        EditStore.load(junk)
    foreign = tmp_path / "foreign.npz"
    np.savez(foreign, a=np.zeros(3))
    with pytest.raises(EditStoreError, match="foreign.npz has no header"):
        EditStore.load(foreign)
    res = repair_frames(_frames(2), memory, config=WIDE, refresh_id="e1", progress=False)
    good = res.store.save(tmp_path / "good.npz")
    data = good.read_bytes()
    trunc = tmp_path / "trunc.npz"
    trunc.write_bytes(data[: len(data) // 2])
    with pytest.raises(EditStoreError, match="trunc.npz"):
        EditStore.load(trunc)


def test_store_save_is_atomic(memory, tmp_path, monkeypatch):
    res = repair_frames(_frames(2), memory, config=WIDE, refresh_id="e1", progress=False)
    path = res.store.save(tmp_path / "store.npz")
    before = path.read_bytes()

    def boom(*a, **k):
        raise RuntimeError("disk full")

    monkeypatch.setattr(np, "savez", boom)
    with pytest.raises(RuntimeError):
        res.store.save(path)
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["store.npz"]


def test_repair_frames_bad_input(memory):
    f = _frames(2)
    with pytest.raises(ValueError, match="duplicate frame id 'f000'"):
        repair_frames([f[0], f[0]], memory, config=WIDE, progress=False)
    g = f[1]._replace(points=np.c_[f[1].points, f[1].points[:, 3]])
    with pytest.raises(ValueError, match=r"frames\['f001'\].points: 5 columns"):
        repair_frames([f[0], g], memory, config=WIDE, progress=False)
    with pytest.raises(TypeError, match="Frame"):
        repair_frames([tuple(f[0])], memory, config=WIDE, progress=False)
    with pytest.raises(ValueError, match=r"frames\['f001'\].labels"):
        repair_frames([f[0], f[1]._replace(labels=f[1].labels[:1])], memory, config=WIDE, progress=False)
    with pytest.raises(ValueError, match="threads"):
        repair_frames(f, memory, config=WIDE, progress=False, threads=-1)
    with pytest.raises(TypeError, match="threads"):
        repair_frames(f, memory, config=WIDE, progress=False, threads=1.5)
    # a duplicate in a later chunk, while the workers still repair the first one
    with pytest.raises(ValueError, match="duplicate frame id 'f000'"):
        repair_frames([f[0], f[1], f[0]], memory, config=WIDE, progress=False, chunk_frames=2, threads=2)
    with pytest.raises(ValueError, match="duplicate frame id 'f000'"):
        repair_frames([f[0], f[1], f[0]], memory, config=WIDE, progress=False, chunk_frames=2, processes=2)
    with pytest.raises(ValueError, match="processes"):
        repair_frames(f, memory, config=WIDE, progress=False, processes=-1)
    with pytest.raises(ValueError, match=r"threads, processes: at most one may be > 0, got threads=1, processes=2"):
        repair_frames(f, memory, config=WIDE, progress=False, threads=1, processes=2)


def test_a_worker_process_that_dies_is_an_error_not_a_hang(memory, monkeypatch):
    import os

    import simfuse.repair.frames as fr

    # patched before the fork, so the workers inherit it: each dies at its first frame
    monkeypatch.setattr(fr, "_repair_checked", lambda *a: os._exit(3))
    with pytest.raises(RuntimeError, match=r"processes: a worker process died while repairing frame 'f000'"):
        repair_frames(_frames(3), memory, config=WIDE, progress=False, processes=2)


VERIFIED = RepairConfig.verified(gate=VerifiedGate(thresholds=((-1.0, 1.0, -1.0),) * 4))  # open thresholds


@pytest.fixture(scope="module")
def per_frame(memory):
    """7 frames and each one's repair_scan, one frame at a time (no chunks, no workers), per config;
    every other frame has a pseudo box on nothing (never simulated), so counts of simulated rows
    and of boxes differ."""
    empty = np.array([[200.0, 200.0, -0.9, 4.0, 1.8, 1.5, 0.0]])
    frames = [f if i % 2 else f._replace(boxes=np.r_[f.boxes, empty], labels=np.r_[f.labels, 1],
                                         scores=np.r_[f.scores, 0.3]) for i, f in enumerate(_frames(7))]
    return frames, {name: {f.frame_id: repair_scan(f.points, f.boxes, f.labels, f.scores, memory, config=cfg)
                           for f in frames} for name, cfg in (("paper", WIDE), ("verified", VERIFIED))}


@pytest.mark.parametrize("gate, threads, processes, chunk", [
    ("paper", 0, 0, 1), ("paper", 0, 0, 3), ("paper", 1, 0, 2), ("paper", 2, 0, 3), ("paper", 3, 0, 7),
    ("paper", 0, 1, 2), ("paper", 0, 3, 3), ("verified", 0, 0, 3), ("verified", 2, 0, 2), ("verified", 0, 2, 1)])
def test_repair_frames_same_for_any_thread_count(memory, per_frame, gate, threads, processes, chunk):
    """The workers (threads or processes) repair a chunk while the next one is encoded; for any
    chunk size and worker count the result is repair_scan's frame by frame, bit for bit
    (docs/decisions.md D-11.14, D-11.20), and the store's counts are those frames' counts."""
    frames, want = per_frame[0], per_frame[1][gate]
    got = repair_frames(iter(frames), memory, config=WIDE if gate == "paper" else VERIFIED, chunk_frames=chunk,
                        progress=False, threads=threads, processes=processes)
    assert list(got.store) == [f.frame_id for f in frames]
    n_sim = sum(int(w.simulated.sum()) for w in want.values())
    assert 0 < n_sim < sum(f.boxes.shape[0] for f in frames) and (got.store.meta["frames"], got.store.meta["boxes"], got.store.meta["simulated"]) == \
        (7, sum(f.boxes.shape[0] for f in frames), n_sim)
    for f in frames:
        w = want[f.frame_id]
        for name, x, y in zip(ScanEdit._fields, got.store[f.frame_id], w.edit):
            np.testing.assert_array_equal(x, y, err_msg=name)
        for name in type(got.labels[f.frame_id])._fields:
            np.testing.assert_array_equal(getattr(got.labels[f.frame_id], name), getattr(w, name), err_msg=name)


def test_store_header_without_ids_is_a_clear_error(tmp_path):
    import json

    bad = tmp_path / "noid.npz"
    np.savez(bad, header=np.array(json.dumps({"magic": "simfuse-edit-store", "format_version": 1})))
    with pytest.raises(EditStoreError, match=r"noid.npz has a header without \['refresh_id', 'memory_id', 'n_columns'\]"):
        EditStore.load(bad, refresh_id="e1")
