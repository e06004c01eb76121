"""All the scan edits of one pseudo-label refresh, saved and loaded atomically as one file.

An :class:`EditStore` maps frame id -> :class:`~simfuse.repair.ScanEdit`. Its header names the
refresh (``refresh_id``, e.g. ``"e4"`` for ST3D's ``ps_label_e4.pkl``) and the memory the edits
came from (:func:`memory_fingerprint`), so that a training loop never applies the edits of
another refresh or another memory by mistake: :meth:`EditStore.load` checks both when asked to.

File format (``.npz``): packed arrays ``frame_ids (F,)``, ``frame_offsets (F+1,)`` over objects,
per object ``rows, clear_boxes, boxes, labels, memory_index, point_offsets (E+1,)``,
``points (P, 3+C) float32`` and a JSON ``header``. Written to a temp file beside the target,
fsynced, then renamed onto it.

- **Version 1**: exactly these arrays (every store of simfuse before D-11.8, and every store
  whose edits have no ``clear_regions``, so the paper's refreshes stay readable by older code).
- **Version 2**: version 1 plus ``clear_regions (E, 8) float64`` over all objects
  (:attr:`ScanEdit.clear_regions`; NaN rows for the frames whose edits have none). Written only
  when some edit has clear regions, so an older simfuse refuses the file (its version check)
  instead of silently replaying it without the extra clearing.
- **Version 3** (docs/decisions.md D-23.1): version 1 or 2 plus ``scans (F, 9) float64``, the
  provenance of every frame — :attr:`ScanEdit.scan`, the stamp of the scan the edits were computed
  on (point count, blake2b of the first 64 rows, their mean xyz, the origin;
  :func:`~simfuse.repair._stamp.scan_stamp`; NaN rows for frames never loaded) — and a header
  ``provenance`` (the origins, the memory id, the repair-config fingerprint). ``clear_regions``
  is present exactly when some edit has them. Written whenever some edit records its scan
  (every store a refresh makes), so an older simfuse refuses it instead of skipping the check.
  Consumers check a scan against its frame's stamp before editing it
  (:meth:`EditStore.check_scan`); a store of version 1 or 2 stays readable and, consumed, gives
  one :class:`ProvenanceWarning`.

This version reads 1, 2 and 3.
"""

from __future__ import annotations

import hashlib
import io
import json
import warnings
import zipfile
from pathlib import Path
from typing import Any, Dict, Iterator, Mapping, Optional

import numpy as np

from .._version import __version__
from .._atomic import as_path, atomic_write_bytes
from ._edit import ScanEdit, check_edit_arrays, empty_edit, with_scan
from ._stamp import STAMP_ROWS, check_scan

__all__ = ["EditStore", "EditStoreError", "ProvenanceWarning", "memory_fingerprint", "FORMAT_VERSION"]

FORMAT_VERSION = 3
"""The newest format this simfuse writes (1 or 2 when no edit records its scan, module docstring)."""
_READS = (1, 2, 3)
_MAGIC = "simfuse-edit-store"


class EditStoreError(ValueError):
    """A missing, corrupt, foreign or mismatched edit-store file (the message names it).

    >>> import os, tempfile
    >>> with tempfile.TemporaryDirectory() as d:
    ...     EditStore.load(os.path.join(d, "missing.npz"))  # doctest: +ELLIPSIS
    Traceback (most recent call last):
        ...
    simfuse.repair.edit_store.EditStoreError: edit store: file not found: .../missing.npz
    """


class ProvenanceWarning(UserWarning):
    """An edit store that does not record what scans it was computed on (format 1 or 2) is
    consumed: its edits cannot be checked against the scans they are applied to (once per store).

    >>> import warnings
    >>> from simfuse.repair import ScanEdit
    >>> box = np.array([[10.0, 0, 0, 4, 2, 1.5, 0]])
    >>> old = EditStore({"a": ScanEdit(np.array([0]), box, box, np.array([1]), np.array([0]),
    ...                                np.float32([[11, 0, 0]]), np.array([0, 1]))}, refresh_id="e0", memory_id="m")
    >>> with warnings.catch_warnings(record=True) as caught:
    ...     warnings.simplefilter("always")
    ...     old.check_scan("a", np.zeros((5, 3), np.float32), where="doc")
    False
    >>> caught[0].category.__name__
    'ProvenanceWarning'
    """


def memory_fingerprint(memory: Any) -> str:
    """A short, stable id of an Object Memory's content (16 hex digits).

    Hashes the entry count, the configuration, the class names (when recorded), the labels, the
    boxes and a strided sample of at most 1,024 descriptor rows — cheap for a memory-mapped 340k-entry memory, and unchanged by
    save/load.

    >>> from simfuse.memory.examples import tiny_memory
    >>> memory = tiny_memory().memory  # one 50-point car box in a 48-dim memory
    >>> fp = memory_fingerprint(memory)
    >>> len(fp), fp == memory_fingerprint(memory.with_config(k=1))  # query-time settings do not count
    (16, True)
    """
    h = hashlib.sha256()
    n = len(memory)
    cfg = memory.config.to_dict()
    for q in ("k", "delta_1", "delta_n", "ef_search", "num_threads"):
        cfg.pop(q, None)  # query-time settings do not change what an entry is
    h.update(json.dumps({"n": n, "config": cfg}, sort_keys=True).encode())
    names = getattr(memory, "class_names", None)
    if names is not None:  # what the class ids mean (D-23.11); a memory without names keeps its old id
        h.update(json.dumps({"class_names": list(names)}).encode())
    h.update(np.ascontiguousarray(memory.labels, np.int64).tobytes())
    h.update(np.ascontiguousarray(memory.boxes, np.float64).tobytes())
    if n:
        step = max(1, n // 1024)
        h.update(np.ascontiguousarray(np.asarray(memory.descriptors[::step]), np.float32).tobytes())
    return h.hexdigest()[:16]


class EditStore(Mapping):
    """frame id -> :class:`~simfuse.repair.ScanEdit` for one refresh.

    edits: mapping of frame id (str) to ScanEdit; every edit has the same column count
    refresh_id: which refresh produced the edits (e.g. ``"e4"``)
    memory_id: :func:`memory_fingerprint` of the memory used
    n_columns: 3 + C of the target scans (taken from the edits when omitted)
    meta: optional JSON-able extra header fields (configs, counts)

    A frame that was processed but had no accepted match maps to an empty edit; a frame that was
    never processed raises ``KeyError`` (use ``store.get(frame_id)``).

    >>> import os, tempfile
    >>> import numpy as np
    >>> from simfuse.repair import ScanEdit, empty_edit
    >>> box = np.array([[10.0, 0, 0, 4, 2, 1.5, 0]])
    >>> edit = ScanEdit(np.array([0]), box, box, np.array([1]), np.array([0]), np.float32([[11, 0, 0, 0.5]]),
    ...                 np.array([0, 1]))
    >>> store = EditStore({"a": edit, "b": empty_edit(4)}, refresh_id="e4", memory_id="0123456789abcdef")
    >>> with tempfile.TemporaryDirectory() as d:
    ...     back = EditStore.load(store.save(os.path.join(d, "edits.npz")), refresh_id="e4")
    >>> back
    EditStore(refresh_id='e4', memory_id='0123456789abcdef', frames=2, edited_objects=1)
    >>> back["a"].points.tolist(), back["b"].n_objects, back.get("c") is None
    ([[11.0, 0.0, 0.0, 0.5]], 0, True)
    """

    def __init__(self, edits: Mapping[str, ScanEdit], *, refresh_id: str, memory_id: str,
                 n_columns: Optional[int] = None, meta: Optional[dict] = None) -> None:
        if not isinstance(refresh_id, str) or not refresh_id:
            raise TypeError(f"refresh_id: expected a non-empty str, got {refresh_id!r}")
        if not isinstance(memory_id, str) or not memory_id:
            raise TypeError(f"memory_id: expected a non-empty str, got {memory_id!r}")
        self._edits: Dict[str, ScanEdit] = {}
        cols = n_columns
        for fid, e in edits.items():
            if not isinstance(fid, str):
                raise TypeError(f"edits: frame ids must be str, got {type(fid).__name__} {fid!r}")
            if not isinstance(e, ScanEdit):
                raise TypeError(f"edits[{fid!r}]: expected a ScanEdit, got {type(e).__name__}")
            if cols is None:
                cols = e.points.shape[1]
            elif e.points.shape[1] != cols:
                raise ValueError(f"edits[{fid!r}]: {e.points.shape[1]} point columns, expected {cols} like the others")
            self._edits[fid] = e
        self.refresh_id = refresh_id
        self.memory_id = memory_id
        self.n_columns = int(cols) if cols is not None else 4
        self.meta = dict(meta or {})
        self._provenance_warned = False

    def __getitem__(self, frame_id: str) -> ScanEdit:
        return self._edits[frame_id]

    def __iter__(self) -> Iterator[str]:
        return iter(self._edits)

    def __len__(self) -> int:
        return len(self._edits)

    def __repr__(self) -> str:
        n_obj = sum(e.n_objects for e in self._edits.values())
        return (f"EditStore(refresh_id={self.refresh_id!r}, memory_id={self.memory_id!r}, frames={len(self)}, "
                f"edited_objects={n_obj})")

    @property
    def format_version(self) -> int:
        """The format :meth:`save` writes: 3 when some edit records its scan, else 2 when some
        edit has ``clear_regions``, else 1."""
        if self.has_provenance:
            return 3
        return 2 if any(e.clear_regions is not None for e in self._edits.values()) else 1

    @property
    def has_provenance(self) -> bool:
        """Whether some frame records the scan its edits were computed on (:attr:`ScanEdit.scan`)."""
        return any(e.scan is not None for e in self._edits.values())

    @property
    def origins(self) -> list:
        """The distinct sensor origins ``[x, y, z]`` the stamped frames were repaired with (metres)."""
        seen: list = []
        for e in self._edits.values():
            if e.scan is not None:
                o = [round(float(v), 6) for v in e.scan[6:9]]
                if o not in seen:
                    seen.append(o)
        return seen

    @property
    def header(self) -> dict:
        """The JSON header written with the store."""
        h = {"magic": _MAGIC, "format_version": self.format_version, "simfuse_version": __version__,
             "refresh_id": self.refresh_id, "memory_id": self.memory_id, "n_columns": self.n_columns,
             "meta": self.meta}
        if self.has_provenance:
            origins = self.origins
            h["provenance"] = {"scan_rows": STAMP_ROWS, "checksum": "blake2b-8 of the float32 bytes of the first rows",
                               "origins": origins if len(origins) <= 16 else "per frame",
                               "memory_id": self.memory_id, "repair_config": self.meta.get("repair_config")}
        return h

    def check_scan(self, frame_id: str, points: np.ndarray, *, where: str, count: str = "warn") -> bool:
        """Check the scan a consumer is about to edit against what frame ``frame_id``'s edits were
        computed on (:func:`~simfuse.repair._stamp.check_scan`: another point frame, crop or scan
        raises :class:`~simfuse.repair.ScanMismatchError`). A store that records no scans (format
        1 or 2) warns once (:class:`ProvenanceWarning`); a frame the store holds without a stamp
        (never loaded by the repair, so without edits) is not checked.

        points: (N, 3+C) float32 — the scan as the consumer sees it
        where: the consumer's name, for the messages; count: as ``check_scan``
        returns True when a stamp was checked.
        """
        if not self.has_provenance:
            if not self._provenance_warned and any(e.n_objects for e in self._edits.values()):
                self._provenance_warned = True
                warnings.warn(f"{where}: edit store {self.refresh_id!r} (memory {self.memory_id}) records no scan "
                              f"provenance (format version < 3, simfuse before D-23.1): its edits cannot be checked "
                              f"against the scans they are applied to, so edits made in another point frame (e.g. "
                              f"without ST3D's SHIFT_COOR) would go unnoticed. Re-run the repair with this simfuse "
                              f"to record it (warned once per store)", ProvenanceWarning, stacklevel=3)
            return False
        edit = self._edits.get(frame_id)
        if edit is None:
            return False
        return check_scan(points, edit.scan, frame=frame_id, where=where, count=count)

    # ------------------------------------------------------------------------------------ I/O
    def save(self, path: Any) -> Path:
        """Write the store to ``path`` (one ``.npz`` file) atomically; returns the path."""
        path = as_path(path, "path")
        fids = list(self._edits)
        edits = [self._edits[f] for f in fids]
        counts = np.array([e.n_objects for e in edits], np.int64)
        cat = (lambda xs, shape, dt: np.concatenate(xs).astype(dt) if xs else np.zeros(shape, dt))
        pts_counts = np.concatenate([np.diff(e.offsets) for e in edits]) if edits else np.zeros(0, np.int64)
        arrays = {
            "header": np.array(json.dumps(self.header, sort_keys=True, default=float)),
            "frame_ids": np.array(fids, dtype=str) if fids else np.zeros(0, "<U1"),
            "frame_offsets": np.r_[0, np.cumsum(counts)].astype(np.int64),
            "rows": cat([e.rows for e in edits], (0,), np.int64),
            "clear_boxes": cat([e.clear_boxes.reshape(-1, 7) for e in edits], (0, 7), np.float64),
            "boxes": cat([e.boxes.reshape(-1, 7) for e in edits], (0, 7), np.float64),
            "labels": cat([e.labels for e in edits], (0,), np.int64),
            "memory_index": cat([e.memory_index for e in edits], (0,), np.int64),
            "point_offsets": np.r_[0, np.cumsum(pts_counts)].astype(np.int64),
            "points": cat([e.points for e in edits], (0, self.n_columns), np.float32),
        }
        if self.has_provenance:
            arrays["scans"] = np.stack([e.scan if e.scan is not None else np.full(9, np.nan) for e in edits]) \
                if edits else np.zeros((0, 9))
        if any(e.clear_regions is not None for e in edits):
            arrays["clear_regions"] = cat([e.clear_regions.reshape(-1, 8) if e.clear_regions is not None
                                           else np.full((e.n_objects, 8), np.nan) for e in edits], (0, 8), np.float64)
        buf = io.BytesIO()
        np.savez(buf, **arrays)
        atomic_write_bytes(path, buf.getvalue())
        return path

    @classmethod
    def load(cls, path: Any, *, refresh_id: Optional[str] = None, memory: Any = None,
             memory_id: Optional[str] = None) -> "EditStore":
        """Read a store written by :meth:`save`.

        refresh_id: when given, the store's must equal it
        memory / memory_id: when given, the store must come from this memory
            (:func:`memory_fingerprint`)
        Raises :class:`EditStoreError` naming the file for a missing, corrupt or foreign file, or
        one from another refresh or memory.
        """
        path = as_path(path, "path")
        if not path.is_file():
            raise EditStoreError(f"edit store: file not found: {path}")
        try:
            with np.load(path, allow_pickle=False) as z:
                data = {k: z[k] for k in z.files}
        except (zipfile.BadZipFile, ValueError, OSError, EOFError) as exc:
            raise EditStoreError(f"edit store: {path} is corrupt or not an edit store ({type(exc).__name__}: {exc})") from None
        if "header" not in data:
            raise EditStoreError(f"edit store: {path} has no header (not a simfuse edit store)")
        try:
            header = json.loads(str(data["header"]))
        except json.JSONDecodeError:
            raise EditStoreError(f"edit store: {path} has an unreadable header") from None
        if header.get("magic") != _MAGIC:
            raise EditStoreError(f"edit store: {path} is not a simfuse edit store")
        missing = [k for k in ("refresh_id", "memory_id", "n_columns") if k not in header]
        if missing:
            raise EditStoreError(f"edit store: {path} has a header without {missing}")
        version = header.get("format_version")
        if version not in _READS:
            raise EditStoreError(f"edit store: {path} has format version {version}, this simfuse reads "
                                 f"{', '.join(map(str, _READS))}")
        if version < 3 and (version == 2) != ("clear_regions" in data):
            raise EditStoreError(f"edit store: {path} is inconsistent: format version {version} "
                                 f"{'without' if version == 2 else 'with'} clear_regions")
        if (version >= 3) != ("scans" in data):
            raise EditStoreError(f"edit store: {path} is inconsistent: format version {version} "
                                 f"{'without' if version >= 3 else 'with'} scans")
        if refresh_id is not None and header["refresh_id"] != refresh_id:
            raise EditStoreError(f"edit store: {path} is from refresh {header['refresh_id']!r}, expected {refresh_id!r}")
        want = memory_fingerprint(memory) if memory is not None else memory_id
        if want is not None and header["memory_id"] != want:
            raise EditStoreError(f"edit store: {path} was made with memory {header['memory_id']}, "
                                 f"not the given memory {want}")
        try:
            edits = cls._unpack(data, int(header["n_columns"]))
        except (KeyError, ValueError, TypeError, IndexError) as exc:
            raise EditStoreError(f"edit store: {path} is inconsistent: {exc}") from None
        return cls(edits, refresh_id=header["refresh_id"], memory_id=header["memory_id"],
                   n_columns=int(header["n_columns"]), meta=header.get("meta", {}))

    @staticmethod
    def _unpack(d: Dict[str, np.ndarray], n_columns: int) -> Dict[str, ScanEdit]:
        fo, po = d["frame_offsets"].astype(np.int64), d["point_offsets"].astype(np.int64)
        fids = [str(f) for f in d["frame_ids"]]
        if fo.shape != (len(fids) + 1,) or po.shape != (int(fo[-1]) + 1,) or int(po[-1]) != d["points"].shape[0]:
            raise ValueError("offsets do not match the packed arrays")
        out: Dict[str, ScanEdit] = {}
        scans = d.get("scans")
        if scans is not None and scans.shape != (len(fids), 9):
            raise ValueError(f"scans: expected shape ({len(fids)}, 9), got {scans.shape}")
        for i, fid in enumerate(fids):
            a, b = int(fo[i]), int(fo[i + 1])
            scan = None if scans is None or np.isnan(scans[i]).all() else np.asarray(scans[i], np.float64)
            if a == b:
                out[fid] = with_scan(empty_edit(n_columns), scan)
                continue
            p0, p1 = int(po[a]), int(po[b])
            regions = None
            if "clear_regions" in d:
                regions = d["clear_regions"][a:b]
                gone = np.isnan(regions).all(axis=1)
                if gone.all():
                    regions = None
                elif gone.any():
                    raise ValueError(f"frame {fid!r}: clear_regions for some of its objects only")
            e = ScanEdit(d["rows"][a:b], d["clear_boxes"][a:b], d["boxes"][a:b], d["labels"][a:b],
                         d["memory_index"][a:b], d["points"][p0:p1], po[a:b + 1] - p0, regions, scan)
            out[fid] = check_edit_arrays(e, f"edits[{fid!r}]")
        return out

