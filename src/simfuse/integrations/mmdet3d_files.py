"""MMDetection3D refresh files: the repaired pseudo labels, the pointer to the current refresh.

Part of :mod:`simfuse.integrations.mmdet3d` (import from there); split from
:mod:`~simfuse.integrations.mmdet3d_labels`, which writes these files at a refresh. A refresh at
epoch E writes ``simfuse_e{E}.npz`` (the EditStore), ``simfuse_e{E}_labels.npz`` (the repaired
pseudo labels, :func:`save_pseudo_labels`) and, last, ``simfuse_latest.json`` (the commit point).
"""

from __future__ import annotations

import io
import json
import os
import zipfile
from pathlib import Path
from typing import Any, Dict, Mapping, NamedTuple, Optional, Tuple

import numpy as np

from .._validation import check_int
from ..repair.edit_store import EditStore, EditStoreError
from .._atomic import as_path, atomic_write_bytes, atomic_write_text

__all__ = ["POINTER_NAME", "PseudoLabels", "store_path", "labels_path", "save_pseudo_labels",
           "load_pseudo_labels", "publish_refresh", "clear_refresh", "find_refreshes", "RefreshState",
           "load_refresh"]

POINTER_NAME = "simfuse_latest.json"
"""The pointer file of a refresh directory (module docstring)."""
_LABELS_MAGIC = "simfuse-mmdet3d-labels"
_POINTER_MAGIC = "simfuse-mmdet3d-refresh"
_FORMAT_VERSION = 1


# ------------------------------------------------------------------------------ files
class PseudoLabels(NamedTuple):
    """One sample's repaired pseudo labels in MMDetection3D's conventions (M boxes).

    >>> import numpy as np
    >>> p = PseudoLabels(np.zeros((1, 9), np.float32), np.array([0]), np.float32([1.0]), np.array([True]))
    >>> p.boxes_3d.shape, p.simulated.tolist()
    ((1, 9), [True])
    """

    boxes_3d: np.ndarray
    """(M, D) float32 — bottom-centre boxes, D = 7 or 9 as predicted; simulated rows hold the
    repaired box in columns 0-6 (velocity kept)."""
    labels_3d: np.ndarray
    """(M,) int64 — 0-based classes (the voted class in simulated rows)."""
    scores_3d: np.ndarray
    """(M,) float32 — teacher scores, 1.0 in simulated rows."""
    simulated: np.ndarray
    """(M,) bool — rows replaced by Target Simulation (CMLR weight 1)."""


def store_path(out_dir: Any, epoch: int) -> Path:
    """``out_dir / f"simfuse_e{epoch}.npz"`` (the edit store of the refresh at ``epoch``).

    >>> store_path("work_dirs/refresh", 3).as_posix()
    'work_dirs/refresh/simfuse_e3.npz'
    """
    return as_path(out_dir, "out_dir") / f"simfuse_e{check_int(epoch, 'epoch', minimum=0)}.npz"


def labels_path(out_dir: Any, epoch: int) -> Path:
    """``out_dir / f"simfuse_e{epoch}_labels.npz"`` (its pseudo labels).

    >>> labels_path("work_dirs/refresh", 3).as_posix()
    'work_dirs/refresh/simfuse_e3_labels.npz'
    """
    return as_path(out_dir, "out_dir") / f"simfuse_e{check_int(epoch, 'epoch', minimum=0)}_labels.npz"


def save_pseudo_labels(path: Any, labels: Mapping[str, PseudoLabels], *, refresh_id: str, memory_id: str) -> Path:
    """Write pseudo labels atomically as one ``.npz``: ``header`` (JSON: magic, version,
    refresh_id, memory_id, box_dim), ``frame_ids (F,)``, ``offsets (F+1,)``, ``boxes_3d (P, D)``
    float32, ``labels_3d (P,)`` int64, ``scores_3d (P,)`` float32, ``simulated (P,)`` bool.

    >>> import os, tempfile
    >>> import numpy as np
    >>> labels = {"7": PseudoLabels(np.ones((2, 7), np.float32), np.array([0, 1]), np.float32([0.5, 1.0]),
    ...                             np.array([False, True]))}
    >>> with tempfile.TemporaryDirectory() as d:
    ...     p = save_pseudo_labels(os.path.join(d, "l.npz"), labels, refresh_id="e0", memory_id="0123abcd")
    ...     header, back = load_pseudo_labels(p)
    >>> header["refresh_id"], header["box_dim"], back["7"].labels_3d.tolist(), back["7"].simulated.tolist()
    ('e0', 7, [0, 1], [False, True])
    """
    path = as_path(path, "path")
    fids = list(labels)
    dims = {int(labels[f].boxes_3d.shape[1]) for f in fids if labels[f].boxes_3d.shape[0]}
    if len(dims) > 1:
        raise ValueError(f"labels: boxes of different widths {sorted(dims)} (7 or 9, one per dataset)")
    d = dims.pop() if dims else 7
    def pick(k: str, dt: Any, shape: tuple) -> np.ndarray:
        if not fids:
            return np.zeros(tuple(max(s, 0) for s in shape), dt)
        return np.concatenate([np.asarray(getattr(labels[f], k)).reshape(shape) for f in fids]).astype(dt)
    counts = np.array([labels[f].boxes_3d.shape[0] for f in fids], np.int64)
    header = {"magic": _LABELS_MAGIC, "format_version": _FORMAT_VERSION, "refresh_id": refresh_id,
              "memory_id": memory_id, "box_dim": d}
    buf = io.BytesIO()
    np.savez(buf, header=np.array(json.dumps(header, sort_keys=True)),
             frame_ids=np.array(fids, dtype=str) if fids else np.zeros(0, "<U1"),
             offsets=np.r_[0, np.cumsum(counts)].astype(np.int64), boxes_3d=pick("boxes_3d", np.float32, (-1, d)),
             labels_3d=pick("labels_3d", np.int64, (-1,)), scores_3d=pick("scores_3d", np.float32, (-1,)),
             simulated=pick("simulated", bool, (-1,)))
    atomic_write_bytes(path, buf.getvalue())
    return path


def load_pseudo_labels(path: Any) -> Tuple[dict, Dict[str, PseudoLabels]]:
    """Read :func:`save_pseudo_labels` output -> ``(header, {frame_id: PseudoLabels})``.
    Raises :class:`~simfuse.repair.edit_store.EditStoreError` naming the file when it is missing,
    corrupt or foreign.

    >>> import os, tempfile
    >>> with tempfile.TemporaryDirectory() as d:
    ...     load_pseudo_labels(os.path.join(d, "missing.npz"))  # doctest: +ELLIPSIS
    Traceback (most recent call last):
        ...
    simfuse.repair.edit_store.EditStoreError: pseudo labels: file not found: .../missing.npz
    """
    path = as_path(path, "path")
    if not path.is_file():
        raise EditStoreError(f"pseudo labels: file not found: {path}")
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
        header = json.loads(str(data["header"]))
        if header.get("magic") != _LABELS_MAGIC or header.get("format_version") != _FORMAT_VERSION:
            raise EditStoreError(f"pseudo labels: {path} is not a simfuse mmdet3d pseudo-label file (version "
                                 f"{_FORMAT_VERSION})")
        off = data["offsets"].astype(np.int64)
        fids = [str(f) for f in data["frame_ids"]]
        n = data["boxes_3d"].shape[0]
        if off.shape != (len(fids) + 1,) or off[0] != 0 or off[-1] != n or np.any(np.diff(off) < 0) or any(
                data[k].shape[0] != n for k in ("labels_3d", "scores_3d", "simulated")):
            raise ValueError("offsets do not match the packed arrays")
    except EditStoreError:
        raise
    except (zipfile.BadZipFile, ValueError, OSError, EOFError, KeyError, json.JSONDecodeError) as exc:
        raise EditStoreError(f"pseudo labels: {path} is corrupt ({type(exc).__name__}: {exc})") from None
    out = {f: PseudoLabels(data["boxes_3d"][off[i]:off[i + 1]], data["labels_3d"][off[i]:off[i + 1]],
                           data["scores_3d"][off[i]:off[i + 1]], data["simulated"][off[i]:off[i + 1]])
           for i, f in enumerate(fids)}
    return header, out


def publish_refresh(out_dir: Any, epoch: int, *, refresh_id: str, memory_id: str) -> Path:
    """Atomically point ``out_dir / simfuse_latest.json`` at the refresh of ``epoch`` (both of
    its files must exist).

    >>> import tempfile
    >>> import numpy as np
    >>> from simfuse.repair import empty_edit
    >>> mid = "0123456789abcdef"
    >>> with tempfile.TemporaryDirectory() as d:
    ...     _ = EditStore({"7": empty_edit(4)}, refresh_id="e2", memory_id=mid).save(store_path(d, 2))
    ...     lab = PseudoLabels(np.ones((1, 7), np.float32), np.array([0]), np.float32([0.5]), np.array([False]))
    ...     _ = save_pseudo_labels(labels_path(d, 2), {"7": lab}, refresh_id="e2", memory_id=mid)
    ...     print(publish_refresh(d, 2, refresh_id="e2", memory_id=mid).name, load_refresh(d).refresh_id)
    simfuse_latest.json e2
    """
    out_dir = as_path(out_dir, "out_dir")
    sp, lp = store_path(out_dir, epoch), labels_path(out_dir, epoch)
    for p in (sp, lp):
        if not p.is_file():
            raise EditStoreError(f"publish_refresh: {p} does not exist")
    text = json.dumps({"magic": _POINTER_MAGIC, "format_version": _FORMAT_VERSION, "epoch": int(epoch),
                       "refresh_id": refresh_id, "memory_id": memory_id, "store": sp.name, "labels": lp.name},
                      sort_keys=True)
    return atomic_write_text(out_dir / POINTER_NAME, text)


def clear_refresh(out_dir: Any) -> None:
    """Remove the pointer (the refresh files stay): transforms then pass samples through.

    >>> import tempfile
    >>> import numpy as np
    >>> from simfuse.repair import empty_edit
    >>> mid = "0123456789abcdef"
    >>> with tempfile.TemporaryDirectory() as d:
    ...     _ = EditStore({}, refresh_id="e2", memory_id=mid).save(store_path(d, 2))
    ...     _ = save_pseudo_labels(labels_path(d, 2), {}, refresh_id="e2", memory_id=mid)
    ...     _ = publish_refresh(d, 2, refresh_id="e2", memory_id=mid)
    ...     clear_refresh(d)
    ...     print(load_refresh(d), load_refresh(d, 2).epoch)  # no pointer; the files stay
    None 2
    """
    try:
        os.unlink(as_path(out_dir, "out_dir") / POINTER_NAME)
    except FileNotFoundError:
        pass


def find_refreshes(out_dir: Any) -> list:
    """Epochs E with both ``simfuse_e{E}.npz`` and ``simfuse_e{E}_labels.npz`` in ``out_dir``, sorted.

    >>> import tempfile
    >>> mid = "0123456789abcdef"
    >>> with tempfile.TemporaryDirectory() as d:
    ...     for e in (4, 0):
    ...         _ = EditStore({}, refresh_id=f"e{e}", memory_id=mid).save(store_path(d, e))
    ...         _ = save_pseudo_labels(labels_path(d, e), {}, refresh_id=f"e{e}", memory_id=mid)
    ...     _ = EditStore({}, refresh_id="e8", memory_id=mid).save(store_path(d, 8))  # no labels: incomplete
    ...     print(find_refreshes(d))
    [0, 4]
    """
    out_dir = as_path(out_dir, "out_dir")
    if not out_dir.is_dir():
        return []
    eps = []
    for p in out_dir.glob("simfuse_e*_labels.npz"):
        e = p.name[len("simfuse_e"):-len("_labels.npz")]
        if e.isdigit() and store_path(out_dir, int(e)).is_file():
            eps.append(int(e))
    return sorted(eps)


class RefreshState(NamedTuple):
    """What a transform applies: the current refresh of a directory.

    >>> s = RefreshState(2, "e2", EditStore({}, refresh_id="e2", memory_id="0123456789abcdef"), {})
    >>> s.epoch, s.refresh_id, len(s.store)
    (2, 'e2', 0)
    """

    epoch: int
    refresh_id: str
    store: EditStore
    labels: Dict[str, PseudoLabels]


def load_refresh(out_dir: Any, epoch: Optional[int] = None) -> Optional[RefreshState]:
    """The refresh the pointer names (``epoch=None``; ``None`` when there is no pointer) or the
    refresh of ``epoch``. Checks that the store and the labels come from the same refresh and
    memory; :class:`~simfuse.repair.edit_store.EditStoreError` naming the file otherwise.

    >>> import tempfile
    >>> mid = "0123456789abcdef"
    >>> with tempfile.TemporaryDirectory() as d:
    ...     print(load_refresh(d))  # nothing published yet
    ...     _ = EditStore({}, refresh_id="e1", memory_id=mid).save(store_path(d, 1))
    ...     _ = save_pseudo_labels(labels_path(d, 1), {}, refresh_id="e1", memory_id=mid)
    ...     print(load_refresh(d, 1).refresh_id)
    None
    e1
    """
    out_dir = as_path(out_dir, "out_dir")
    if epoch is None:
        ptr = out_dir / POINTER_NAME
        try:
            text = ptr.read_text()
        except FileNotFoundError:
            return None
        try:
            p = json.loads(text)
            if p.get("magic") != _POINTER_MAGIC:
                raise ValueError("not a simfuse refresh pointer")
            epoch = int(p["epoch"])
        except (ValueError, KeyError, TypeError) as exc:
            raise EditStoreError(f"refresh pointer: {ptr} is corrupt ({type(exc).__name__}: {exc})") from None
    rid = f"e{check_int(epoch, 'epoch', minimum=0)}"
    store = EditStore.load(store_path(out_dir, epoch), refresh_id=rid)
    header, labels = load_pseudo_labels(labels_path(out_dir, epoch))
    if header.get("refresh_id") != rid or header.get("memory_id") != store.memory_id:
        raise EditStoreError(f"pseudo labels: {labels_path(out_dir, epoch)} is from refresh "
                             f"{header.get('refresh_id')!r} / memory {header.get('memory_id')}, the store from "
                             f"{rid!r} / {store.memory_id}")
    missing = [f for f in store if f not in labels]
    if missing:
        raise EditStoreError(f"pseudo labels: {labels_path(out_dir, epoch)} lacks samples {missing[:5]} of the store")
    return RefreshState(int(epoch), rid, store, labels)
