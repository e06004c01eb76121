"""Distributed pseudo-label refresh on ``torch.distributed`` (issue 5 item 5).

:func:`repair_frames_distributed` is :func:`simfuse.repair_frames` spread over the ranks of a
process group, the engine the self-training loops (ST3D's DDP, mmengine's runner) already run on:

1. every rank opens the Object Memory itself, read-only and memory-mapped
   (``ObjectMemory.load(memory_dir, mmap=True)``), so the ranks of one machine share its pages;
2. rank ``r`` of ``W`` repairs the frames at positions ``r, r + W, r + 2W, ...`` of the frame list
   (the list must be the same on every rank — checked);
3. the per-rank results are exchanged **once**, with ``torch.distributed.all_gather_object``, and
   merged into one :class:`~simfuse.repair.edit_store.EditStore` in the original frame order. Every rank
   returns the same, complete result — it equals a single-process :func:`~simfuse.repair_frames`
   over the same frames (tests/test_distributed.py runs two gloo processes against it).

A failure on any rank (bad frame, loader error) is exchanged in the same gather: every rank
raises, naming the failing rank and its error, instead of leaving the others blocked in a
collective. Nothing is written to disk here; saving the store is the caller's (one rank's) job.

Without an initialised process group (or with ``world_size == 1``) it runs in-process, no torch
needed. ``torch`` is imported only when a process group is in use.

Backend note: ``all_gather_object`` pickles each rank's edits into a byte tensor. With ``gloo``
that stays on the CPU; with ``nccl`` it goes through the GPU of ``torch.cuda.current_device()``
(set it per rank, as mmengine and ``torchrun`` scripts do), or pass a gloo ``group``.
"""

from __future__ import annotations

import hashlib
import os
import sys
import traceback
from typing import Any, Callable, Dict, List, NamedTuple, Optional, Sequence, Tuple

from .._validation import check_int
from .edit_store import EditStore
from .frames import Frame, FramesRepair, RepairedLabels, repair_frames
from ._scan import RepairConfig

__all__ = ["repair_frames_distributed", "dist_info", "DistributedRepairError", "collective_call", "CollectiveResult"]


class DistributedRepairError(RuntimeError):
    """A rank failed during :func:`repair_frames_distributed` (raised on every rank).

    >>> raise DistributedRepairError("repair_frames_distributed: rank 1 failed: ValueError: bad frame")
    Traceback (most recent call last):
        ...
    simfuse.repair.distributed.DistributedRepairError: repair_frames_distributed: rank 1 failed:
    ValueError: bad frame
    """


def dist_info(group: Any = None) -> Tuple[int, int]:
    """``(rank, world_size)`` in ``group`` (default group); ``(0, 1)`` when ``torch.distributed``
    is not initialised (or torch was never imported: then it cannot be).

    >>> dist_info()  # no process group initialised
    (0, 1)
    """
    if "torch" not in sys.modules:
        return 0, 1
    import torch.distributed as dist

    if not (dist.is_available() and dist.is_initialized()):
        return 0, 1
    return dist.get_rank(group), dist.get_world_size(group)


class CollectiveResult(NamedTuple):
    """Result of :func:`collective_call` on one rank.

    >>> CollectiveResult(3, [True, True]).shared
    [True, True]
    """

    result: Any
    """What ``fn`` returned on this rank (``None`` on a rank that did not run it)."""
    shared: Optional[List[Any]]
    """``share(result)`` of every rank, in rank order (``None`` without ``share``)."""


def collective_call(fn: Callable[[], Any], *, ranks: Any = "all", group: Any = None, what: str = "collective_call",
                    share: Optional[Callable[[Any], Any]] = None) -> CollectiveResult:
    """Run ``fn()`` on every rank (``ranks="all"``) or on rank 0 only (``ranks=0``), then exchange
    each rank's outcome once (``all_gather_object``): when ``fn`` raised on **any** rank, every
    rank raises the same :class:`DistributedRepairError` naming the failing rank and its error
    (chained to the original on the rank where it happened). This replaces "rank 0 works, the
    others wait at a barrier", which leaves them waiting forever when rank 0 fails.

    fn: a callable without arguments; ranks: ``"all"`` or ``0``; group: the process group
    (default group); what: the operation's name for the message; share: ``result -> small
    picklable value`` exchanged with the outcome (e.g. "did it load?"), returned as ``shared``.
    Without a process group (or ``world_size == 1``) ``fn`` runs in-process and its exceptions
    propagate unchanged.

    >>> collective_call(lambda: 41 + 1, share=lambda r: r > 0)  # no process group
    CollectiveResult(result=42, shared=[True])
    """
    if not callable(fn):
        raise TypeError(f"fn: expected a callable, got {type(fn).__name__}")
    if ranks not in ("all", 0):
        raise ValueError(f"ranks: expected 'all' or 0, got {ranks!r}")
    rank, world = dist_info(group)
    if world == 1:
        res = fn()
        return CollectiveResult(res, None if share is None else [share(res)])

    import torch.distributed as dist

    result, error, exc_obj = None, None, None
    payload: Dict[str, Any] = {"rank": rank, "error": None, "shared": None}
    if ranks == "all" or rank == 0:
        try:
            result = fn()
            if share is not None:
                payload["shared"] = share(result)
        except Exception as exc:  # reported to every rank through the gather below
            exc_obj = exc
            payload["error"] = f"{type(exc).__name__}: {exc}"
            payload["traceback"] = traceback.format_exc()
    gathered: List[Any] = [None] * world
    dist.all_gather_object(gathered, payload, group=group)
    failed = [g for g in gathered if g["error"] is not None]
    if failed:
        first = failed[0]
        error = DistributedRepairError(f"{what}: rank {first['rank']} failed: {first['error']}"
                                       + (f" (and ranks {[g['rank'] for g in failed[1:]]})" if len(failed) > 1 else "")
                                       + f"\n--- traceback of rank {first['rank']} ---\n{first.get('traceback', '')}")
        raise error from exc_obj
    return CollectiveResult(result, None if share is None else [g["shared"] for g in gathered])


def _open_memory(memory: Any, memory_config: Any) -> Any:
    from collections.abc import Mapping

    from ..memory import MemoryConfig, ObjectMemory

    if memory_config is not None and not isinstance(memory_config, (MemoryConfig, Mapping)):
        raise TypeError(f"memory_config: expected a MemoryConfig, a dict of query-time settings or None, got "
                        f"{type(memory_config).__name__}")
    if isinstance(memory, ObjectMemory):
        if isinstance(memory_config, MemoryConfig):
            raise ValueError("memory_config: a MemoryConfig is only used when memory is a directory (it is passed "
                             "to ObjectMemory.load); pass a dict of query-time settings instead")
        mem = memory
    elif isinstance(memory, (str, os.PathLike)) and not isinstance(memory, bytes):
        mem = ObjectMemory.load(memory, mmap=True,
                                config=memory_config if isinstance(memory_config, MemoryConfig) else None)
    else:
        raise TypeError(f"memory: expected a memory directory (str / os.PathLike) or an ObjectMemory, got "
                        f"{type(memory).__name__}")
    if isinstance(memory_config, Mapping) and memory_config:
        mem = mem.with_config(**dict(memory_config))
    return mem


def _frame_key(item: Any, where: str) -> str:
    if isinstance(item, Frame):
        return str(item.frame_id)
    if isinstance(item, (str, int)) and not isinstance(item, bool):
        return str(item)
    raise TypeError(f"{where}: expected Frame records or frame ids (str or int), got {type(item).__name__}")


def _ids_fingerprint(keys: Sequence[str]) -> str:
    h = hashlib.sha256()
    for k in keys:
        h.update(k.encode() + b"\0")
    return h.hexdigest()[:16]


def _shard_frames(items: Sequence[Any], positions: Sequence[int], load_frame: Optional[Callable[[Any], Any]]):
    for i in positions:
        it = items[i]
        if isinstance(it, Frame):
            yield it
            continue
        f = load_frame(it)  # type: ignore[misc]
        if not isinstance(f, Frame):
            raise TypeError(f"load_frame({it!r}): expected a simfuse.Frame, got {type(f).__name__}")
        if str(f.frame_id) != str(it):
            raise ValueError(f"load_frame({it!r}): returned frame id {f.frame_id!r}, expected {str(it)!r}")
        yield f


def repair_frames_distributed(
    frames: Sequence[Any],
    load_frame: Optional[Callable[[Any], Frame]],
    memory: Any,
    *,
    config: RepairConfig = RepairConfig(),
    refresh_id: str = "refresh",
    memory_config: Any = None,
    chunk_frames: int = 64,
    progress: bool = False,
    group: Any = None,
    processes: int = 0,
) -> FramesRepair:
    """:func:`simfuse.repair_frames` sharded over the ranks of ``group`` (module docstring).

    frames: sequence of frame ids (str or int; ``load_frame`` makes the :class:`~simfuse.Frame`)
        or of :class:`~simfuse.Frame` records — the *same* sequence on every rank (checked by a
        fingerprint of the ids); ids must be unique
    load_frame: ``frame_id -> Frame`` (called only for this rank's ids, on this rank); ``None``
        when ``frames`` holds Frames
    memory: the memory directory written by ``ObjectMemory.save`` — every rank opens it with
        ``ObjectMemory.load(memory, mmap=True)`` — or an already open
        :class:`~simfuse.memory.ObjectMemory`
    memory_config: ``None``; a :class:`~simfuse.memory.MemoryConfig` passed to
        ``ObjectMemory.load`` (directory only); or a dict of query-time settings (``k``,
        ``delta_1``, ``delta_n``, ...) applied with ``ObjectMemory.with_config``
    config, refresh_id, chunk_frames: as :func:`simfuse.repair_frames`
    progress: tqdm bar on rank 0 only (its shard)
    group: the ``torch.distributed`` process group (default: the default group)
    processes: forked worker processes per rank for the per-frame work (as
        :func:`simfuse.repair_frames`: pays for the verified gate; each rank forks its own, so a
        machine runs ranks x processes of them). Default 0. The result is the same for any value.

    returns a :class:`~simfuse.repair.frames.FramesRepair` on **every** rank: the store holds every
    frame in the order of ``frames``; ``labels`` likewise. Equal to ``repair_frames`` over all
    frames in one process (same frame order, same ScanEdit arrays, same header and meta).
    Raises :class:`DistributedRepairError` on every rank when any rank fails (the message names
    the rank and repeats its error); ``TypeError``/``ValueError`` for bad arguments (before any
    collective, the same on every rank when the arguments are).

    Example (no process group: runs in-process; a one-entry memory with a tiny descriptor):

    >>> import numpy as np
    >>> from simfuse.memory.examples import tiny_memory
    >>> memory, box, obj = tiny_memory()  # one 50-point car box in a 48-dim memory
    >>> load = lambda fid: Frame(fid, obj, box[None], np.array([2]), np.array([0.4]))
    >>> out = repair_frames_distributed(["a", "b"], load, memory, refresh_id="e2", config=RepairConfig.paper())
    >>> list(out.store), out.store.refresh_id, out.labels["b"].simulated.tolist()
    (['a', 'b'], 'e2', [True])
    """
    if isinstance(frames, (str, bytes)) or not isinstance(frames, Sequence):
        raise TypeError(f"frames: expected a sequence (list/tuple) of frame ids or Frames, the same on every rank, "
                        f"got {type(frames).__name__}")
    items = list(frames)
    keys = [_frame_key(it, f"frames[{i}]") for i, it in enumerate(items)]
    if len(set(keys)) != len(keys):
        seen, dup = set(), None
        for k in keys:
            if k in seen:
                dup = k
                break
            seen.add(k)
        raise ValueError(f"frames: duplicate frame id {dup!r}")
    if load_frame is None and not all(isinstance(it, Frame) for it in items):
        raise TypeError("load_frame: required when frames holds frame ids (a callable frame_id -> Frame)")
    if load_frame is not None and not callable(load_frame):
        raise TypeError(f"load_frame: expected a callable frame_id -> Frame or None, got {type(load_frame).__name__}")
    if not isinstance(config, RepairConfig):
        raise TypeError(f"config: expected a RepairConfig, got {type(config).__name__}")
    # here, not in repair_frames: a bad value must raise on every rank before the collective
    processes = check_int(processes, "processes", minimum=0)
    rank, world = dist_info(group)

    if world == 1:
        mem = _open_memory(memory, memory_config)
        return repair_frames(_shard_frames(items, range(len(items)), load_frame), mem, config=config,
                             refresh_id=refresh_id, chunk_frames=chunk_frames, progress=progress, total=len(items),
                             processes=processes)

    import torch.distributed as dist

    positions = list(range(rank, len(items), world))
    payload: Dict[str, Any] = {"rank": rank, "ids": _ids_fingerprint(keys), "error": None}
    try:
        mem = _open_memory(memory, memory_config)
        res = repair_frames(_shard_frames(items, positions, load_frame), mem, config=config, refresh_id=refresh_id,
                            chunk_frames=chunk_frames, progress=progress and rank == 0, total=len(positions),
                            processes=processes)
        payload.update(memory_id=res.store.memory_id, n_columns=res.store.n_columns if len(res.store) else None,
                       edits=dict(res.store.items()), labels=res.labels)
    except Exception as exc:  # reported to every rank through the gather below
        payload["error"] = f"{type(exc).__name__}: {exc}"
        payload["traceback"] = traceback.format_exc()
    gathered: List[Any] = [None] * world
    dist.all_gather_object(gathered, payload, group=group)
    return _merge(gathered, items, keys, world, refresh_id, config)


def _merge(gathered: List[dict], items: Sequence[Any], keys: Sequence[str], world: int, refresh_id: str,
           config: RepairConfig) -> FramesRepair:
    failed = [g for g in gathered if g["error"] is not None]
    if failed:
        first = failed[0]
        raise DistributedRepairError(f"repair_frames_distributed: rank {first['rank']} failed: {first['error']}"
                                     + (f" (and ranks {[g['rank'] for g in failed[1:]]})" if len(failed) > 1 else "")
                                     + f"\n--- traceback of rank {first['rank']} ---\n{first.get('traceback', '')}")
    fps = {g["ids"] for g in gathered}
    if len(fps) != 1:
        raise DistributedRepairError(f"repair_frames_distributed: the ranks were given different frame lists "
                                     f"(fingerprints by rank: {[g['ids'] for g in gathered]}); pass the same "
                                     f"sequence, in the same order, on every rank")
    mids = {g["memory_id"] for g in gathered}
    if len(mids) != 1:
        raise DistributedRepairError(f"repair_frames_distributed: the ranks opened different memories "
                                     f"({[g['memory_id'] for g in gathered]})")
    cols = [g["n_columns"] for g in gathered if g["n_columns"] is not None]
    if len(set(cols)) > 1:
        raise DistributedRepairError(f"repair_frames_distributed: frames of different ranks have different point "
                                     f"column counts {sorted(set(cols))} (every scan must have the same columns)")
    edits: Dict[str, Any] = {}
    labels: Dict[str, RepairedLabels] = {}
    for i, k in enumerate(keys):
        g = gathered[i % world]
        edits[k] = g["edits"][k]
        labels[k] = g["labels"][k]
    n_boxes = sum(int(lab.boxes.shape[0]) for lab in labels.values())
    n_sim = sum(int(lab.simulated.sum()) for lab in labels.values())
    meta = {"frames": len(edits), "boxes": n_boxes, "simulated": n_sim, "repair_config": config.fingerprint()}
    store = EditStore(edits, refresh_id=refresh_id, memory_id=mids.pop(), n_columns=cols[0] if cols else None,
                      meta=meta)
    return FramesRepair(store, labels)
