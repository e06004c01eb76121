"""simfuse.repair.distributed: a sharded refresh over two gloo processes equals the single-process run.

The two ranks are real ``torch.distributed`` processes (``torch.multiprocessing.spawn``, gloo on
CPU, ``file://`` rendezvous); each opens the saved memory memory-mapped and writes its merged
store to disk; the test compares both with :func:`simfuse.repair_frames` in this process.
"""

from __future__ import annotations

import os
import pickle
import time

import numpy as np
import pytest
import torch.distributed as dist
import torch.multiprocessing as mp

from simfuse.repair.distributed import DistributedRepairError, dist_info, repair_frames_distributed
from simfuse.repair.edit_store import EditStore
from simfuse.io import instances_from_scenes
from simfuse.memory import MemoryConfig, ObjectMemory
from simfuse.repair import RepairConfig
from simfuse.repair.frames import Frame, repair_frames

from .helpers import hand_scene

N_FRAMES = 7  # odd: the ranks get 4 and 3 frames
# the paper gate: the memory below opens its delta thresholds, and test_memory_config_overrides closes one
PAPER = RepairConfig.paper()


def _pseudo_frame(seed: int) -> Frame:
    """A hand scene with teacher-like pseudo boxes: jittered, slightly enlarged, random scores."""
    scene = hand_scene(100 + seed, n_boxes=3)
    rng = np.random.default_rng(seed)
    boxes = scene.boxes.copy()
    boxes[:, :2] += rng.normal(0, 0.1, (boxes.shape[0], 2))
    boxes[:, 3:6] *= 1.1
    return Frame(f"f{seed:03d}", scene.points, boxes, np.ones(boxes.shape[0], np.int64),
                 rng.uniform(0.2, 0.9, boxes.shape[0]), (0.0, 0.0, 0.0))


def _load_frame(fid: str) -> Frame:
    return _pseudo_frame(int(fid[1:]))


def _failing_load_frame(fid: str) -> Frame:
    if fid == "f003":  # rank 1's second frame
        raise OSError("scan file unreadable")
    return _load_frame(fid)


@pytest.fixture(scope="module")
def memory_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("mem") / "memory"
    scenes = [hand_scene(s, n_boxes=4) for s in range(6)]
    mem = ObjectMemory.build(instances_from_scenes(scenes), config=MemoryConfig(index="exact"), progress=False)
    mem.with_config(delta_1=-1.0, delta_n=-1.0).save(d)  # accepts every encodable query
    return d


def _ids():
    return [f"f{i:03d}" for i in range(N_FRAMES)]


def _assert_same_repair(a, b):
    assert list(a.store) == list(b.store)
    assert a.store.refresh_id == b.store.refresh_id and a.store.memory_id == b.store.memory_id
    assert a.store.n_columns == b.store.n_columns and a.store.meta == b.store.meta
    for fid in a.store:
        for x, y in zip(a.store[fid], b.store[fid]):
            np.testing.assert_array_equal(x, y)
    assert list(a.labels) == list(b.labels)
    for fid in a.labels:
        for x, y in zip(a.labels[fid], b.labels[fid]):
            np.testing.assert_array_equal(x, y)


def _spy_pools() -> list:
    """In a spawned rank (no monkeypatch there): the ``processes`` of every pool repair_frames forks."""
    import simfuse.repair.frames as fr

    seen, real = [], fr._process_pool
    fr._process_pool = lambda n, memory: (seen.append(n), real(n, memory))[1]
    return seen


# ------------------------------------------------------------------------------ two gloo ranks
def _worker(rank: int, world: int, init: str, memory_dir: str, out: str) -> None:
    dist.init_process_group("gloo", init_method=init, rank=rank, world_size=world)
    try:
        assert dist_info() == (rank, world)
        res = repair_frames_distributed(_ids(), _load_frame, memory_dir, refresh_id="e4", chunk_frames=2, config=PAPER)
        res.store.save(os.path.join(out, f"store_rank{rank}.npz"))
        with open(os.path.join(out, f"labels_rank{rank}.pkl"), "wb") as f:
            pickle.dump(res.labels, f)
        pools = _spy_pools()  # each rank forks its own two workers for its shard
        res2 = repair_frames_distributed(_ids(), _load_frame, memory_dir, refresh_id="e4", chunk_frames=2,
                                         config=PAPER, processes=2)
        with open(os.path.join(out, f"processes_rank{rank}.pkl"), "wb") as f:
            pickle.dump((pools, dict(res2.store.items()), res2.store.meta, res2.labels), f)
        errors = {}
        for name, ids, load in (("load", _ids(), _failing_load_frame),
                                ("ids", _ids() if rank == 0 else _ids()[::-1], _load_frame)):
            try:
                repair_frames_distributed(ids, load, memory_dir, refresh_id="e4", config=PAPER)
                errors[name] = None
            except DistributedRepairError as exc:
                errors[name] = str(exc)
        with open(os.path.join(out, f"errors_rank{rank}.pkl"), "wb") as f:
            pickle.dump(errors, f)
    finally:
        dist.destroy_process_group()


@pytest.mark.slow
def test_two_gloo_ranks_equal_single_process(tmp_path, memory_dir):
    t0 = time.perf_counter()
    init = f"file://{tmp_path / 'rendezvous'}"
    mp.spawn(_worker, args=(2, init, str(memory_dir), str(tmp_path)), nprocs=2, join=True)
    elapsed = time.perf_counter() - t0
    print(f"two gloo ranks: {elapsed:.1f} s")

    single = repair_frames([_load_frame(f) for f in _ids()], ObjectMemory.load(memory_dir), refresh_id="e4",
                           progress=False, config=PAPER)
    assert sum(e.n_objects for e in single.store.values()) > 0          # the comparison is not vacuous
    for rank in (0, 1):
        store = EditStore.load(tmp_path / f"store_rank{rank}.npz", refresh_id="e4")
        with open(tmp_path / f"labels_rank{rank}.pkl", "rb") as f:
            labels = pickle.load(f)
        _assert_same_repair(type(single)(store, labels), single)
        with open(tmp_path / f"errors_rank{rank}.pkl", "rb") as f:
            errors = pickle.load(f)
        # a failure on rank 1 is raised on both ranks, naming rank 1 and its error
        assert "rank 1 failed" in errors["load"] and "scan file unreadable" in errors["load"]
        assert "different frame lists" in errors["ids"]
        with open(tmp_path / f"processes_rank{rank}.pkl", "rb") as f:
            pools, edits, meta, labels = pickle.load(f)
        assert pools == [2]
        _assert_same_repair(type(single)(EditStore(edits, refresh_id="e4", memory_id=single.store.memory_id,
                                                   n_columns=single.store.n_columns, meta=meta), labels), single)


# ------------------------------------------------------------------------------ one process
def test_without_process_group_equals_repair_frames(memory_dir):
    assert not dist.is_initialized() and dist_info() == (0, 1)
    mem = ObjectMemory.load(memory_dir)
    want = repair_frames([_load_frame(f) for f in _ids()], mem, refresh_id="r", progress=False, config=PAPER)
    got = repair_frames_distributed(_ids(), _load_frame, memory_dir, refresh_id="r", config=PAPER)
    _assert_same_repair(got, want)
    got2 = repair_frames_distributed([_load_frame(f) for f in _ids()], None, mem, refresh_id="r", config=PAPER)
    _assert_same_repair(got2, want)


def test_processes_without_process_group(memory_dir, monkeypatch):
    """``processes=2`` reaches repair_frames (the spy sees the pool) and changes nothing, bit for bit."""
    from .helpers import spy_process_pools

    want = repair_frames_distributed(_ids(), _load_frame, memory_dir, refresh_id="r", config=PAPER, chunk_frames=2)
    pools = spy_process_pools(monkeypatch)
    got = repair_frames_distributed(_ids(), _load_frame, memory_dir, refresh_id="r", config=PAPER, chunk_frames=2,
                                    processes=2)
    assert pools == [2] and sum(e.n_objects for e in want.store.values()) > 0
    _assert_same_repair(got, want)


def test_memory_config_overrides(memory_dir):
    strict = repair_frames_distributed(_ids()[:2], _load_frame, memory_dir, memory_config={"delta_1": 1.0},
                                       config=PAPER)
    assert sum(e.n_objects for e in strict.store.values()) == 0          # no crop of another scene reaches cosine 1
    loose = repair_frames_distributed(_ids()[:2], _load_frame, memory_dir, config=PAPER)
    assert sum(e.n_objects for e in loose.store.values()) > 0


def test_bad_input(memory_dir):
    with pytest.raises(ValueError, match="duplicate frame id 'f001'"):
        repair_frames_distributed(["f000", "f001", "f001"], _load_frame, memory_dir, config=PAPER)
    with pytest.raises(TypeError, match="load_frame: required"):
        repair_frames_distributed(["f000"], None, memory_dir, config=PAPER)
    with pytest.raises(TypeError, match="frames: expected a sequence"):
        repair_frames_distributed(iter(["f000"]), _load_frame, memory_dir, config=PAPER)
    with pytest.raises(TypeError, match=r"frames\[1\]: expected Frame records or frame ids"):
        repair_frames_distributed(["f000", 1.5], _load_frame, memory_dir, config=PAPER)
    with pytest.raises(TypeError, match="memory: expected a memory directory"):
        repair_frames_distributed(["f000"], _load_frame, 42, config=PAPER)
    with pytest.raises(ValueError, match="returned frame id 'f000', expected 'f001'"):
        repair_frames_distributed(["f001"], lambda fid: _load_frame("f000"), memory_dir, config=PAPER)
    with pytest.raises(TypeError, match="expected a simfuse.Frame"):
        repair_frames_distributed(["f001"], lambda fid: (1, 2), memory_dir, config=PAPER)
    with pytest.raises(TypeError, match="memory_config"):
        repair_frames_distributed(["f001"], _load_frame, memory_dir, memory_config=3, config=PAPER)
    with pytest.raises(ValueError, match=r"processes: expected an int >= 0, got -1"):
        repair_frames_distributed(["f001"], _load_frame, memory_dir, config=PAPER, processes=-1)
    with pytest.raises(TypeError, match=r"processes: expected an int"):
        repair_frames_distributed(["f001"], _load_frame, memory_dir, config=PAPER, processes=2.0)


# ------------------------------------------------------------------------------ collective_call
def _spawn_with_deadline(fn, args, seconds: float) -> None:
    """mp.spawn two ranks; a rank left waiting (the bug this guards against) fails the test."""
    ctx = mp.spawn(fn, args=args, nprocs=2, join=False)
    deadline = time.monotonic() + seconds
    while not ctx.join(timeout=1):
        if time.monotonic() > deadline:
            for p in ctx.processes:
                p.kill()
            pytest.fail(f"ranks still running after {seconds} s: one is waiting for the other")


def _fail_on(rank_to_fail: int):
    def fn():
        if dist.get_rank() == rank_to_fail:
            raise OSError(f"disk full on rank {rank_to_fail}")
        return dist.get_rank() * 10
    return fn


def _collective_worker(rank: int, world: int, init: str, out: str) -> None:
    from simfuse.repair.distributed import collective_call

    dist.init_process_group("gloo", init_method=init, rank=rank, world_size=world)
    try:
        got = {}
        ok = collective_call(lambda: dist.get_rank() + 1, share=lambda r: r * 2)
        got["ok"] = (ok.result, ok.shared)
        only0 = collective_call(lambda: "saved", ranks=0)
        got["only0"] = only0.result
        for name, ranks, fail in (("all_rank1_fails", "all", 1), ("zero_fails", 0, 0)):
            try:
                collective_call(_fail_on(fail), ranks=ranks, what=f"test {name}")
                got[name] = None
            except DistributedRepairError as exc:
                got[name] = (str(exc).split("\n")[0], type(exc.__cause__).__name__ if exc.__cause__ else None)
        with open(os.path.join(out, f"collective_rank{rank}.pkl"), "wb") as f:
            pickle.dump(got, f)
    finally:
        dist.destroy_process_group()


@pytest.mark.slow
def test_collective_call_every_rank_raises_when_one_fails(tmp_path):
    init = f"file://{tmp_path / 'rendezvous'}"
    _spawn_with_deadline(_collective_worker, (2, init, str(tmp_path)), 120)
    got = [pickle.load(open(tmp_path / f"collective_rank{r}.pkl", "rb")) for r in (0, 1)]
    assert got[0]["ok"] == (1, [2, 4]) and got[1]["ok"] == (2, [2, 4])
    assert got[0]["only0"] == "saved" and got[1]["only0"] is None
    # rank 1 fails: both ranks raise the same error (the cause is chained on the failing rank only)
    assert got[0]["all_rank1_fails"][0] == got[1]["all_rank1_fails"][0] == \
        "test all_rank1_fails: rank 1 failed: OSError: disk full on rank 1"
    assert got[0]["all_rank1_fails"][1] is None and got[1]["all_rank1_fails"][1] == "OSError"
    # rank 0 works alone and fails: rank 1 does not wait forever, it raises the same error
    assert got[0]["zero_fails"][0] == got[1]["zero_fails"][0] == "test zero_fails: rank 0 failed: OSError: disk full on rank 0"


def test_collective_call_without_process_group():
    from simfuse.repair.distributed import collective_call

    assert collective_call(lambda: 3).result == 3
    with pytest.raises(OSError, match="disk"):                        # in-process: the error itself
        collective_call(lambda: (_ for _ in ()).throw(OSError("disk")))
    with pytest.raises(ValueError, match="ranks: expected 'all' or 0"):
        collective_call(lambda: 3, ranks=1)
    with pytest.raises(TypeError, match="fn: expected a callable"):
        collective_call(3)


# ------------------------------------------------------------------------------ ST3D refresh, two ranks
def _st3d_records():
    ps = {}
    for i in range(N_FRAMES):
        f = _pseudo_frame(i)
        lab = np.where(f.scores > 0.3, 1, -1)
        gb = np.concatenate([f.boxes, lab[:, None], f.scores[:, None]], 1).astype(np.float32)
        ps[f.frame_id] = {"gt_boxes": gb, "cls_scores": None, "iou_scores": None, "memory_counter": np.zeros(len(gb))}
    return ps


def _st3d_worker(rank: int, world: int, init: str, memory_dir: str, out: str) -> None:
    import simfuse.integrations.openpcdet as sp

    dist.init_process_group("gloo", init_method=init, rank=rank, world_size=world)
    try:
        ps = _st3d_records()
        if rank == 1:  # the merged dict has another key order on each rank after ST3D's all_gather
            ps = dict(reversed(list(ps.items())))
        mem = ObjectMemory.load(memory_dir)
        res = sp.repair_pseudo_labels(ps, lambda fid: _load_frame(fid).points, mem, epoch=4,
                                      out_dir=os.path.join(out, "ps_label"), progress=False, config=PAPER)
        with open(os.path.join(out, f"st3d_rank{rank}.pkl"), "wb") as f:
            pickle.dump({fid: tuple(res.store[fid]) for fid in res.store}, f)
        pools = _spy_pools()
        res2 = sp.repair_pseudo_labels(ps, lambda fid: _load_frame(fid).points, mem, epoch=4, progress=False,
                                       config=PAPER, processes=2)
        with open(os.path.join(out, f"st3d_p2_rank{rank}.pkl"), "wb") as f:
            pickle.dump((pools, {fid: tuple(res2.store[fid]) for fid in res2.store}, res2.store.meta), f)
        try:  # rank 0 cannot save (out_dir is a file): both ranks raise, nobody waits at a barrier
            sp.repair_pseudo_labels(ps, lambda fid: _load_frame(fid).points, mem, epoch=8,
                                    out_dir=os.path.join(out, "not_a_dir"), progress=False, config=PAPER)
            err = None
        except DistributedRepairError as exc:
            err = str(exc).split("\n")[0]
        with open(os.path.join(out, f"st3d_err_rank{rank}.pkl"), "wb") as f:
            pickle.dump(err, f)
    finally:
        dist.destroy_process_group()


@pytest.mark.slow
def test_st3d_repair_sharded_over_two_ranks(tmp_path, memory_dir):
    import simfuse.integrations.openpcdet as sp

    (tmp_path / "ps_label").mkdir()
    (tmp_path / "not_a_dir").write_text("a file where a directory should be")
    init = f"file://{tmp_path / 'rendezvous'}"
    _spawn_with_deadline(_st3d_worker, (2, init, str(memory_dir), str(tmp_path)), 300)
    single = sp.repair_pseudo_labels(_st3d_records(), lambda fid: _load_frame(fid).points,
                                     ObjectMemory.load(memory_dir), epoch=4, progress=False, config=PAPER)
    assert sum(e.n_objects for e in single.store.values()) > 0
    saved = EditStore.load(tmp_path / "ps_label" / "simfuse_e4.npz", refresh_id="e4")
    assert saved.meta == single.store.meta
    for rank in (0, 1):
        got = pickle.load(open(tmp_path / f"st3d_rank{rank}.pkl", "rb"))
        assert sorted(got) == sorted(single.store)
        for fid in single.store:
            for a, b, c in zip(single.store[fid], got[fid], saved[fid]):
                np.testing.assert_array_equal(a, b)
                np.testing.assert_array_equal(a, c)
        pools, got2, meta2 = pickle.load(open(tmp_path / f"st3d_p2_rank{rank}.pkl", "rb"))
        assert pools == [2] and meta2 == single.store.meta and sorted(got2) == sorted(single.store)
        for fid in single.store:  # processes=2 on every rank: the same store, bit for bit
            for a, b in zip(single.store[fid], got2[fid]):
                np.testing.assert_array_equal(a, b)
    errs = [pickle.load(open(tmp_path / f"st3d_err_rank{r}.pkl", "rb")) for r in (0, 1)]
    assert errs[0] == errs[1] and errs[0].startswith("repair_pseudo_labels: saving ") and "rank 0 failed" in errs[0]


# ------------------------------------------------------------------------------ mmdet3d refresh, two ranks
def _mmdet3d_predictions():
    from simfuse.boxes import boxes_to_bottom_center

    out = {}
    for i in range(N_FRAMES):
        f = _pseudo_frame(i)
        out[i] = (boxes_to_bottom_center(f.boxes).astype(np.float32), f.scores.astype(np.float32),
                  np.zeros(f.boxes.shape[0], np.int64))
    return out


def _mmdet3d_worker(rank: int, world: int, init: str, memory_dir: str, out: str) -> None:
    pytest.importorskip("mmengine")
    import simfuse.integrations.mmdet3d as sm

    dist.init_process_group("gloo", init_method=init, rank=rank, world_size=world)
    try:
        preds = _mmdet3d_predictions()
        load = lambda sid: _pseudo_frame(int(sid)).points  # noqa: E731
        sm.repair_predictions(preds, load, memory_dir, epoch=2, out_dir=os.path.join(out, "ok"), progress=False,
                              config=PAPER)
        pools = _spy_pools()
        sm.repair_predictions(preds, load, memory_dir, epoch=2, out_dir=os.path.join(out, "ok_p2"), progress=False,
                              config=PAPER, processes=2)
        with open(os.path.join(out, f"mm_pools_rank{rank}.pkl"), "wb") as f:
            pickle.dump(pools, f)
        try:  # rank 0 cannot save (out_dir is a file): both ranks raise, nobody waits at a barrier
            sm.repair_predictions(preds, load, memory_dir, epoch=4, out_dir=os.path.join(out, "not_a_dir"),
                                  progress=False, config=PAPER)
            err = None
        except DistributedRepairError as exc:
            err = str(exc).split("\n")[0]
        with open(os.path.join(out, f"mm_err_rank{rank}.pkl"), "wb") as f:
            pickle.dump(err, f)
    finally:
        dist.destroy_process_group()


@pytest.mark.slow
def test_mmdet3d_refresh_every_rank_raises_when_rank0_cannot_save(tmp_path, memory_dir):
    pytest.importorskip("mmengine", reason="the mmdet3d adapter needs mmengine (test extra)")
    import simfuse.integrations.mmdet3d as sm

    (tmp_path / "not_a_dir").write_text("a file where a directory should be")
    init = f"file://{tmp_path / 'rendezvous'}"
    _spawn_with_deadline(_mmdet3d_worker, (2, init, str(memory_dir), str(tmp_path)), 300)
    assert sm.find_refreshes(tmp_path / "ok") == [2]  # the healthy refresh was published once
    # processes=2 on every rank: the same published refresh, bit for bit
    assert [pickle.load(open(tmp_path / f"mm_pools_rank{r}.pkl", "rb")) for r in (0, 1)] == [[2], [2]]
    want, got = (EditStore.load(tmp_path / d / "simfuse_e2.npz") for d in ("ok", "ok_p2"))
    assert list(got) == list(want) and got.meta == want.meta and sum(e.n_objects for e in want.values()) > 0
    for fid in want:
        for a, b in zip(want[fid], got[fid]):
            np.testing.assert_array_equal(a, b)
    (ha, a), (hb, b) = (sm.load_pseudo_labels(tmp_path / d / "simfuse_e2_labels.npz") for d in ("ok", "ok_p2"))
    assert ha == hb and list(a) == list(b)
    for sid in a:
        for x, y in zip(a[sid], b[sid]):
            np.testing.assert_array_equal(x, y)
    errs = [pickle.load(open(tmp_path / f"mm_err_rank{r}.pkl", "rb")) for r in (0, 1)]
    assert errs[0] == errs[1] and errs[0].startswith("repair_predictions: saving the refresh: rank 0 failed"), errs
