"""ST3D pseudo-label records (integration notes §1.3): validate, read, write, fingerprint, and the
``gt_weights`` side-key helpers for OpenPCDet's gt masking sites (integration notes §1.7).

Part of :mod:`simfuse.integrations.openpcdet` (import from there).
"""

from __future__ import annotations

import hashlib
import pickle
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional

import numpy as np

from .._validation import check_array, check_int
from .._atomic import as_path, atomic_pickle

__all__ = ["PS_KEYS", "GT_WEIGHTS_KEY", "check_pseudo_labels", "read_pseudo_labels", "write_pseudo_labels",
           "pseudo_labels_fingerprint", "store_path",
           "mask_gt_weights", "append_gt_weights", "collate_gt_weights", "check_gt_weights_aligned"]

PS_KEYS = ("gt_boxes", "cls_scores", "iou_scores", "memory_counter")
"""The keys of an ST3D pseudo-label record (integration notes §1.3)."""
GT_WEIGHTS_KEY = "gt_weights"
"""The side key :func:`~simfuse.integrations.openpcdet.apply_edits` adds to a data dict: (N,)
float32, aligned with ``gt_boxes``."""


# ------------------------------------------------------------------------------------ records
def _check_record(fid: Any, rec: Any, name: str) -> int:
    if not isinstance(fid, str):
        raise TypeError(f"{name}: frame ids must be str (ST3D's frame_id), got {type(fid).__name__} {fid!r}")
    where = f"{name}[{fid!r}]"
    if not isinstance(rec, Mapping):
        raise TypeError(f"{where}: expected a dict record, got {type(rec).__name__}")
    missing = [k for k in PS_KEYS if k not in rec]
    if missing:
        raise ValueError(f"{where}: missing keys {missing}; an ST3D record has {list(PS_KEYS)}")
    gb = check_array(rec["gt_boxes"], f"{where}['gt_boxes']", shape=(None, 9))
    n = gb.shape[0]
    if n:
        lab = gb[:, 7]
        if np.any(lab != np.round(lab)) or np.any(lab == 0):
            raise ValueError(f"{where}['gt_boxes']: column 7 must hold non-zero integer labels (+cls, or -cls = "
                             f"ignore), got {np.unique(lab)[:6].tolist()}")
        sc = gb[:, 8]
        if sc.min() < 0 or sc.max() > 1:
            raise ValueError(f"{where}['gt_boxes']: column 8 (score) must be in [0, 1], got range "
                             f"[{sc.min():.6g}, {sc.max():.6g}]")
        pos = lab > 0
        if np.any(gb[pos, 3:6] <= 0):
            raise ValueError(f"{where}['gt_boxes']: non-positive sizes dx, dy, dz in positive rows "
                             f"{np.nonzero(pos & np.any(gb[:, 3:6] <= 0, axis=1))[0][:5].tolist()}")
    for k in ("cls_scores", "iou_scores"):
        if rec[k] is not None:
            check_array(rec[k], f"{where}[{k!r}]", shape=(n,))
    check_array(rec["memory_counter"], f"{where}['memory_counter']", shape=(n,))
    return n


def check_pseudo_labels(ps_dict: Any, name: str = "ps_dict") -> int:
    """Validate an ST3D pseudo-label dict ``frame_id -> record``; returns the number of boxes.

    Raises ``TypeError``/``ValueError`` naming the frame and key: a non-str frame id, a missing
    key, ``gt_boxes`` not (N, 9) (e.g. 11 columns with velocity) or not finite, a zero or
    non-integer label, a score outside [0, 1], or score arrays of another length.

    >>> import numpy as np
    >>> gb = np.float32([[10, 0, -1, 4, 2, 1.5, 0, 1, 0.8], [20, 0, -1, 4, 2, 1.5, 0, -1, 0.3]])  # 2nd: ignored
    >>> rec = {"gt_boxes": gb, "cls_scores": None, "iou_scores": None, "memory_counter": np.zeros(2)}
    >>> check_pseudo_labels({"000001": rec})
    2
    >>> check_pseudo_labels({"000001": {**rec, "gt_boxes": gb[:, :7]}})
    Traceback (most recent call last):
        ...
    ValueError: ps_dict['000001']['gt_boxes']: expected shape (*, 9), got (2, 7)
    """
    if not isinstance(ps_dict, Mapping):
        raise TypeError(f"{name}: expected a dict frame_id -> record, got {type(ps_dict).__name__}")
    return sum(_check_record(fid, rec, name) for fid, rec in ps_dict.items())


def read_pseudo_labels(path: Any) -> Dict[str, dict]:
    """Read and validate an ST3D ``ps_label_e{E}.pkl`` (a pickle: only read files you trust).

    path: an ST3D ``ps_label_e{E}.pkl``. Returns ``{frame_id: record}``.

    >>> import os, tempfile
    >>> import numpy as np
    >>> rec = {"gt_boxes": np.float32([[10, 0, -1, 4, 2, 1.5, 0, 1, 0.8]]), "cls_scores": None,
    ...        "iou_scores": None, "memory_counter": np.zeros(1)}
    >>> with tempfile.TemporaryDirectory() as d:
    ...     back = read_pseudo_labels(write_pseudo_labels({"000001": rec}, os.path.join(d, "ps_label_e0.pkl")))
    >>> list(back), back["000001"]["gt_boxes"].shape
    (['000001'], (1, 9))
    """
    path = as_path(path, "path")
    try:
        with open(path, "rb") as f:
            data = pickle.load(f)
    except (pickle.UnpicklingError, EOFError, ValueError, TypeError, AttributeError, ImportError) as exc:
        raise ValueError(f"{path}: not a readable pseudo-label pickle ({type(exc).__name__}: {exc})") from None
    check_pseudo_labels(data, name=str(path))
    return data


def write_pseudo_labels(ps_dict: Mapping[str, Mapping[str, Any]], path: Any) -> Path:
    """Validate, then pickle ``ps_dict`` to ``path`` atomically (as ST3D's ``pkl.dump``).

    ps_dict: frame id -> ST3D record (validated first). Returns the path.

    >>> import os, tempfile
    >>> import numpy as np
    >>> rec = {"gt_boxes": np.zeros((0, 9), np.float32), "cls_scores": None, "iou_scores": None,
    ...        "memory_counter": np.zeros(0)}
    >>> with tempfile.TemporaryDirectory() as d:
    ...     write_pseudo_labels({"000001": rec}, os.path.join(d, "ps_label_e0.pkl")).name
    'ps_label_e0.pkl'
    """
    check_pseudo_labels(ps_dict)
    path = as_path(path, "path")
    atomic_pickle(path, dict(ps_dict))
    return path


def pseudo_labels_fingerprint(ps_dict: Mapping[str, Mapping[str, Any]]) -> str:
    """16 hex digits identifying the frame ids and ``gt_boxes`` of a pseudo-label dict (order of
    frames does not matter, order of rows does).

    >>> import numpy as np
    >>> rec = lambda x: {"gt_boxes": np.float32([[x, 0, -1, 4, 2, 1.5, 0, 1, 0.8]]), "cls_scores": None,
    ...                  "iou_scores": None, "memory_counter": np.zeros(1)}
    >>> fp = pseudo_labels_fingerprint({"a": rec(10), "b": rec(20)})
    >>> same = fp == pseudo_labels_fingerprint({"b": rec(20), "a": rec(10)})  # frame order does not matter
    >>> len(fp), same, fp == pseudo_labels_fingerprint({"a": rec(10)})
    (16, True, False)
    """
    h = hashlib.sha256()
    for fid in sorted(ps_dict):
        gb = np.ascontiguousarray(np.asarray(ps_dict[fid]["gt_boxes"], np.float32).reshape(-1, 9))
        h.update(fid.encode() + b"\0" + str(gb.shape[0]).encode() + b"\0" + gb.tobytes())
    return h.hexdigest()[:16]


def store_path(ps_label_dir: Any, epoch: int) -> Path:
    """``ps_label_dir / f"simfuse_e{epoch}.npz"`` — beside ST3D's ``ps_label_e{epoch}.pkl``.

    >>> store_path("output/ps_label", 4).as_posix()
    'output/ps_label/simfuse_e4.npz'
    """
    epoch = check_int(epoch, "epoch", minimum=0)
    return as_path(ps_label_dir, "ps_label_dir") / f"simfuse_e{epoch}.npz"


# ------------------------------------------------------------------------------------ masking sites
def _weights_of(data_dict: Mapping[str, Any]) -> Optional[np.ndarray]:
    w = data_dict.get(GT_WEIGHTS_KEY)
    return None if w is None else np.asarray(w)


def mask_gt_weights(data_dict: Mapping[str, Any], mask: Any) -> Dict[str, np.ndarray]:
    """``{'gt_weights': gt_weights[mask]}`` (``{}`` when the dict has none), for every site that
    masks ``gt_boxes``: ``data_dict.update(mask_gt_weights(data_dict, mask))`` *before* or after
    masking ``gt_boxes`` with the same mask. Raises ``ValueError`` when the mask's length is not the
    weights' (a masking site was missed earlier).

    >>> import numpy as np
    >>> d = {"gt_boxes": np.zeros((3, 7)), "gt_weights": np.float32([1.0, 0.5, 0.25])}
    >>> mask_gt_weights(d, np.array([True, False, True]))["gt_weights"].tolist(), mask_gt_weights({}, [True])
    ([1.0, 0.25], {})
    """
    w = _weights_of(data_dict)
    if w is None:
        return {}
    mk = np.asarray(mask)
    if mk.dtype == bool and mk.shape != w.shape:
        raise ValueError(f"mask: expected a boolean mask of shape {w.shape} (gt_weights), got {mk.shape}; a "
                         f"gt_boxes masking site does not mask gt_weights")
    return {GT_WEIGHTS_KEY: w[mk]}


def append_gt_weights(data_dict: Mapping[str, Any], n_new: int, weight: float = 1.0) -> Dict[str, np.ndarray]:
    """``{'gt_weights': concat(gt_weights, [weight] * n_new)}`` for gt_sampling's appended source
    objects (source objects weigh 1, docs/method.md §4); ``{}`` when the dict has no weights.

    >>> import numpy as np
    >>> append_gt_weights({"gt_weights": np.float32([1.0, 0.5])}, 2)["gt_weights"].tolist()  # 2 sampled
    [1.0, 0.5, 1.0, 1.0]
    """
    w = _weights_of(data_dict)
    if w is None:
        return {}
    n_new = check_int(n_new, "n_new", minimum=0)
    return {GT_WEIGHTS_KEY: np.concatenate([w.astype(np.float32), np.full(n_new, weight, np.float32)])}


def collate_gt_weights(values: List[Any]) -> np.ndarray:
    """(B, G_max) float32, zero padded — the ``gt_scores`` branch of ``collate_batch``.

    values: list of B (G_b,) float arrays.

    >>> collate_gt_weights([[1.0, 0.5], [0.25]]).tolist()
    [[1.0, 0.5], [0.25, 0.0]]
    """
    arrs = [np.asarray(v, np.float32).reshape(-1) for v in values]
    g = max([a.shape[0] for a in arrs], default=0)
    out = np.zeros((len(arrs), g), np.float32)
    for k, a in enumerate(arrs):
        out[k, :a.shape[0]] = a
    return out


def check_gt_weights_aligned(data_dict: Mapping[str, Any]) -> None:
    """Raise ``ValueError`` when ``gt_weights`` and ``gt_boxes`` have different lengths (call at
    the end of ``prepare_data`` to catch a masking site that was not patched).

    >>> import numpy as np
    >>> check_gt_weights_aligned({"frame_id": "000001", "gt_boxes": np.zeros((2, 7)), "gt_weights": np.ones(2)})
    >>> check_gt_weights_aligned({"frame_id": "000001", "gt_boxes": np.zeros((1, 7)), "gt_weights": np.ones(2)})
    Traceback (most recent call last):
        ...
    ValueError: gt_weights: 2 rows but gt_boxes has 1 (frame '000001');
    a gt_boxes masking site does not mask gt_weights
    """
    w = _weights_of(data_dict)
    if w is None or data_dict.get("gt_boxes") is None:
        return
    n = np.asarray(data_dict["gt_boxes"]).shape[0]
    if w.shape[0] != n:
        raise ValueError(f"gt_weights: {w.shape[0]} rows but gt_boxes has {n} (frame "
                         f"{data_dict.get('frame_id')!r}); a gt_boxes masking site does not mask gt_weights")
