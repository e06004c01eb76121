"""Repair the pseudo labels of many frames at one refresh (:func:`repair_frames`).

Frames are processed in chunks: every pseudo box of a chunk is cropped and encoded in one call
(the fused descriptor kernel runs on all cores), the memory is queried once for the whole chunk, then each
frame's matches are simulated and its :class:`~simfuse.repair.ScanEdit` recorded. At most two chunks
of scans are held in memory at a time (with workers: one being repaired, the next being encoded), so ``frames``
may be a generator that loads scans from disk.

With ``threads >= 1`` the per-frame work after the query (the verified gate's posing and
verification, Target Simulation, resampling, Eq. 6) runs on worker threads, one frame per task,
while the calling thread encodes and queries the next chunk: the numba kernels release the GIL, and each
frame's answer depends on that frame alone, so the result is the same, bit for bit, for any thread
count (tested; docs/decisions.md D-11.14). With ``processes >= 1`` forked worker processes do
that per-frame work instead, so its Python runs in parallel too (D-11.20); same result, bit for bit.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from typing import Any, Dict, Iterable, Iterator, List, NamedTuple, Optional

import numpy as np

from .._validation import check_boxes, check_int, check_labels, check_points, check_scores, check_vector
from ..descriptor import _encode_scans
from .edit_store import EditStore, memory_fingerprint
from ._scan import RepairConfig, RepairedLabels, _repair_checked

__all__ = ["Frame", "RepairedLabels", "FramesRepair", "repair_frames"]


class Frame(NamedTuple):
    """One target scan with its pseudo labels (M boxes).

    >>> import numpy as np
    >>> f = Frame("000001", np.zeros((10, 4), np.float32), np.array([[10.0, 0, 0, 4, 2, 1.5, 0]]),
    ...           np.array([1]), np.array([0.7]))
    >>> f.frame_id, f.points.shape, f.origin
    ('000001', (10, 4), (0.0, 0.0, 0.0))
    """

    frame_id: str
    """Unique frame id (the key of the edit store)."""
    points: Any
    """(N, 3+C) float32 — the scan, xyz in metres in its sensor frame, then C features."""
    boxes: Any
    """(M, 7) float — pseudo boxes (docs/method.md §1)."""
    labels: Any
    """(M,) int — classes >= 1."""
    scores: Any
    """(M,) float — teacher scores in [0, 1]."""
    origin: Any = (0.0, 0.0, 0.0)
    """(3,) float — the sensor position in the frame of ``points``."""


class FramesRepair(NamedTuple):
    """Result of :func:`repair_frames`.

    >>> from simfuse.repair import empty_edit
    >>> res = FramesRepair(EditStore({"000001": empty_edit(4)}, refresh_id="e4", memory_id="0123"), {})
    >>> res.store.refresh_id, len(res.store), res.labels
    ('e4', 1, {})
    """

    store: EditStore
    """frame id -> ScanEdit, with the refresh and memory ids in its header."""
    labels: Dict[str, RepairedLabels]
    """frame id -> repaired pseudo labels."""


def _chunks(frames: Iterable[Frame], size: int) -> Iterator[List[Frame]]:
    buf: List[Frame] = []
    for f in frames:
        buf.append(f)
        if len(buf) == size:
            yield buf
            buf = []
    if buf:
        yield buf


def _repair_one(job):
    """One frame (a worker thread's task): :func:`~simfuse.repair.repair_scan`'s body on the frame's
    validated arrays, its slice of the chunk's query and the resolved gate rule."""
    return _repair_checked(*job)


_PROCESS_MEMORY: Any = None  # in a worker process: the memory, inherited at fork (never pickled)


def _init_process(memory: Any) -> None:
    global _PROCESS_MEMORY
    _PROCESS_MEMORY = memory


def _repair_in_process(job):
    """One frame in a worker process: ``job`` without the memory (the worker has its own copy)."""
    pts, bx, lab, sc, org, config, query, resolved = job
    return _repair_checked(pts, bx, lab, sc, _PROCESS_MEMORY, org, config, query, resolved)


def _result(future: Any, fid: str) -> Any:
    """A worker's answer; a worker process that died (killed, out of memory, a native crash) is an
    error naming the frame, not a hang."""
    from concurrent.futures.process import BrokenProcessPool

    try:
        return future.result()
    except BrokenProcessPool as e:
        raise RuntimeError(f"processes: a worker process died while repairing frame {fid!r} or one beside it "
                           f"({e}); run with processes=0 to see the error in this process") from e


def _process_pool(processes: int, memory: Any):
    """N forked worker processes holding ``memory`` (copy-on-write, not pickled). Fork, not spawn: a
    spawned worker would import simfuse again and receive the whole memory through a pipe."""
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    if "fork" not in mp.get_all_start_methods():
        raise ValueError(f"processes: worker processes need the 'fork' start method, which this platform "
                         f"lacks ({mp.get_all_start_methods()}); use processes=0 or threads")
    return ProcessPoolExecutor(processes, mp_context=mp.get_context("fork"), initializer=_init_process,
                               initargs=(memory,))


def repair_frames(
    frames: Iterable[Frame],
    memory: Any,
    *,
    config: RepairConfig = RepairConfig(),
    refresh_id: str = "refresh",
    chunk_frames: int = 64,
    progress: bool = True,
    total: Optional[int] = None,
    threads: int = 0,
    processes: int = 0,
) -> FramesRepair:
    """:func:`~simfuse.repair.repair_scan` over many frames, one memory query per chunk.

    frames: iterable of :class:`Frame` (a generator is fine; frame ids must be unique)
    memory: the :class:`~simfuse.memory.ObjectMemory`
    config: :class:`~simfuse.repair.RepairConfig`, shared by all frames
    refresh_id: recorded in the store's header (e.g. ``"e4"``)
    chunk_frames: frames encoded and queried together
    progress: show a tqdm bar (``total`` frames, when known)
    threads: worker threads for the per-frame work after each chunk's query; default 0 (the calling
        thread), the result is the same for any value (docs/decisions.md D-11.14)
    processes: forked worker processes for that work instead (Linux ``fork`` only; at most one of
        ``threads`` / ``processes`` > 0); default 0, the same result for any value (D-11.20)

    The result equals calling :func:`repair_scan` frame by frame (tested).

    Example (a one-entry memory with a tiny descriptor; frame "a" shows the object, "b" shows nothing):

    >>> import numpy as np
    >>> from simfuse.memory.examples import tiny_memory
    >>> memory, box, obj = tiny_memory()  # one 50-point car box in a 48-dim memory
    >>> frames = [Frame("a", obj, box[None], np.array([2]), np.array([0.4])),
    ...           Frame("b", obj[:5] - 20, box[None], np.array([1]), np.array([0.9]))]
    >>> out = repair_frames(frames, memory, config=RepairConfig.paper(), refresh_id="e4", progress=False)
    >>> out.labels["a"].simulated.tolist(), out.labels["b"].simulated.tolist()
    ([True], [False])
    >>> out.store["a"].n_objects, out.store["b"].n_objects, out.store.memory_id == memory_fingerprint(memory)
    (1, 0, True)
    """
    chunk_frames = check_int(chunk_frames, "chunk_frames", minimum=1)
    threads = check_int(threads, "threads", minimum=0)
    processes = check_int(processes, "processes", minimum=0)
    if threads and processes:
        raise ValueError(f"threads, processes: at most one may be > 0, got threads={threads}, processes={processes}")
    if not isinstance(config, RepairConfig):
        raise TypeError(f"config: expected a RepairConfig, got {type(config).__name__}")
    resolved: Any = None  # the verified gate's rule, resolved at the first chunk (warns or raises once)
    edits: Dict[str, Any] = {}
    labels: Dict[str, RepairedLabels] = {}
    seen: set = set()
    n_cols: Optional[int] = None
    n_boxes = n_sim = 0
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=total, desc="simfuse repair", unit="frame")
    pool = (ThreadPoolExecutor(threads, thread_name_prefix="simfuse-repair") if threads
            else _process_pool(processes, memory) if processes else None)
    pending: list = []  # (frame id, number of boxes, result or future) of the chunk being repaired

    def collect() -> None:
        nonlocal n_boxes, n_sim
        for fid, m, out in pending:  # frame order, whatever order the workers finished in
            lab, edits[fid] = _result(out, fid) if pool is not None else out
            labels[fid] = lab
            n_boxes += m
            n_sim += int(lab.simulated.sum())
        if bar is not None and pending:
            bar.update(len(pending))
            bar.set_postfix(boxes=n_boxes, simulated=n_sim)
        pending.clear()

    try:
        for chunk in _chunks(frames, chunk_frames):
            prepared = []
            for f in chunk:
                if not isinstance(f, Frame):
                    raise TypeError(f"frames: expected Frame records, got {type(f).__name__}")
                fid = str(f.frame_id)
                if fid in seen:
                    raise ValueError(f"frames: duplicate frame id {fid!r}")
                seen.add(fid)
                pts = check_points(f.points, f"frames[{fid!r}].points")
                bx = check_boxes(f.boxes, f"frames[{fid!r}].boxes")
                m = bx.shape[0]
                lab = check_labels(f.labels, f"frames[{fid!r}].labels", n=m)
                sc = check_scores(f.scores, f"frames[{fid!r}].scores", n=m)
                org = check_vector(f.origin, f"frames[{fid!r}].origin")
                if n_cols is None:
                    n_cols = pts.shape[1]
                elif pts.shape[1] != n_cols:
                    raise ValueError(f"frames[{fid!r}].points: {pts.shape[1]} columns, earlier frames have {n_cols}")
                prepared.append((fid, pts, bx, lab, sc, org))
            if not prepared:
                continue
            # the chunk's crops in one resampling and one encoder call (few parallel launches;
            # each row is the one encode_crops gives for its scan)
            enc = _encode_scans([(p[1], p[2], p[5]) for p in prepared], memory.config.descriptor)
            z, valid = enc.descriptors, np.asarray(enc.valid, bool)
            gate = config.active_gate
            q_all = gate.chunk_query(memory, z, valid)  # the verified gate poses its candidates per scan
            if resolved is None and gate.poses(q_all):
                # here, not in a worker or a helper: a fallback warning names repair_frames' caller
                resolved = gate.resolve(memory)
            collect()  # the previous chunk, repaired meanwhile by the workers
            start = 0
            for fid, pts, bx, lab, sc, org in prepared:
                m = bx.shape[0]
                q = type(q_all)(*(np.asarray(a)[start:start + m] for a in q_all))
                start += m
                # each frame's answer depends on that frame alone: the same edits for any worker count
                if processes:
                    out = pool.submit(_repair_in_process, (pts, bx, lab, sc, org, config, q, resolved))
                else:
                    job = (pts, bx, lab, sc, memory, org, config, q, resolved)
                    out = pool.submit(_repair_one, job) if pool is not None else _repair_one(job)
                pending.append((fid, m, out))
        collect()
    finally:
        if pool is not None:
            pool.shutdown(wait=True, cancel_futures=True)
        if bar is not None:
            bar.close()
    meta = {"frames": len(edits), "boxes": n_boxes, "simulated": n_sim, "repair_config": config.fingerprint()}
    store = EditStore(edits, refresh_id=refresh_id, memory_id=memory_fingerprint(memory),
                      n_columns=n_cols, meta=meta)
    return FramesRepair(store, labels)
