"""Building blocks of :meth:`simfuse.ObjectMemory.build` (private): per-instance validation and the
accumulator that packs accepted entries into the arrays of docs/method.md §2.3, in RAM or streamed into
a staging directory (``build(..., path=...)``: bounded memory for a nuScenes-sized memory)."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Dict, Iterator, List, Optional, Tuple

import numpy as np

from .._validation import check_box, check_int, check_points, check_vector

__all__ = ["UNIT_TOL", "check_instance", "Column", "Packer", "row_blocks", "unit_rows"]

#: A descriptor row counts as unit-norm when ``| ||z|| - 1 | <= UNIT_TOL``.
UNIT_TOL = 1e-3


def check_instance(inst: Any, i: int, source_instance_type: type):
    """Validate instance ``i``; returns ``(points, box, label, origin, frame_id, box_index, context)``
    with fresh arrays. Errors name ``instances[i]`` and its frame id."""
    if not isinstance(inst, tuple) or len(inst) not in (6, 7):
        raise TypeError(f"instances[{i}]: expected a SourceInstance(points, box, label, origin, frame_id, "
                        f"box_index), got {type(inst).__name__}")
    if not isinstance(inst, source_instance_type):
        inst = source_instance_type(*inst)
    frame_id = inst.frame_id
    if not isinstance(frame_id, str):
        raise TypeError(f"instances[{i}].frame_id: expected a str, got {type(frame_id).__name__}")
    where = f"instances[{i}] (frame {frame_id!r})"
    points = check_points(inst.points, f"{where}.points")
    box = check_box(inst.box, f"{where}.box")
    label = check_int(inst.label, f"{where}.label", minimum=1)
    origin = check_vector(inst.origin, f"{where}.origin", 3)
    box_index = check_int(inst.box_index, f"{where}.box_index", minimum=0)
    context = None
    if inst.context is not None:
        context = check_points(inst.context, f"{where}.context")
    return points, box, label, origin, frame_id, box_index, context


def unit_rows(z: np.ndarray, name: str, *, allow_zero: bool) -> np.ndarray:
    """``(M,) bool`` non-zero rows; raises when a non-zero row is not unit-norm (or a zero row
    appears and ``allow_zero`` is False)."""
    norms = np.sqrt(np.einsum("ij,ij->i", z, z, dtype=np.float64)) if z.size else np.zeros(z.shape[0])
    nonzero = norms > 0
    if not allow_zero and not np.all(nonzero):
        raise ValueError(f"{name}: expected unit-norm rows, got zero rows {np.nonzero(~nonzero)[0][:5].tolist()}")
    bad = nonzero & (np.abs(norms - 1.0) > UNIT_TOL)
    if np.any(bad):
        r = int(np.nonzero(bad)[0][0])
        raise ValueError(f"{name}: expected unit-norm rows (docs/method.md §2.2: z = g / ||g||), row {r} has "
                         f"norm {norms[r]:.6g}")
    return nonzero


_HEADER = 128  # bytes reserved for the .npy header of a column streamed to disk


def _npy_header(dtype: np.dtype, shape: tuple) -> bytes:
    """The version-1.0 .npy header ``np.save`` writes, which is ``_HEADER`` bytes for any shape
    below ~10^30 elements (numpy pads to 64 bytes), so a streamed file is byte-identical to a saved one."""
    import io

    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, {"descr": np.lib.format.dtype_to_descr(np.dtype(dtype)),
                                               "fortran_order": False, "shape": tuple(int(x) for x in shape)})
    out = buf.getvalue()
    if len(out) != _HEADER:  # pragma: no cover - shapes with > 40 digits
        raise ValueError(f"npy header of {len(out)} bytes for shape {shape}, expected {_HEADER}")
    return out


class Column:
    """Rows of one dtype and trailing shape appended chunk by chunk: kept in RAM, or streamed to
    ``path`` as a .npy file (header written last) so a large build never holds them."""

    def __init__(self, dtype: Any, trailing: tuple, path: Optional[Path] = None) -> None:
        self.dtype, self.trailing, self.path, self.n = np.dtype(dtype), tuple(trailing), path, 0
        self._parts: List[np.ndarray] = []
        self._file = None
        if path is not None:
            self._file = open(path, "wb")
            self._file.write(b"\0" * _HEADER)

    def append(self, rows: np.ndarray) -> None:
        rows = np.ascontiguousarray(rows, dtype=self.dtype)
        rows = rows.reshape((rows.shape[0],) + self.trailing)
        self.n += rows.shape[0]
        if self._file is not None:
            self._file.write(rows.tobytes())
        else:
            self._parts.append(rows)

    def finish(self) -> np.ndarray:
        """The rows: an array (RAM), or a read-only memory map of the finished file."""
        shape = (self.n,) + self.trailing
        if self._file is None:
            out = np.concatenate(self._parts, axis=0) if self._parts else np.zeros(shape, self.dtype)
            self._parts = []
            return out
        self._file.seek(0)
        self._file.write(_npy_header(self.dtype, shape))
        self._file.flush()
        os.fsync(self._file.fileno())
        self._file.close()
        self._file = None
        return np.load(self.path, mmap_mode="r")

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None


def row_blocks(arr: np.ndarray, step: int) -> Iterator[Tuple[int, np.ndarray]]:
    """``(start, rows)`` blocks of ``arr``; a memory map is read with plain file reads, so a pass
    over a multi-GB file does not leave it resident in this process (RSS stays bounded)."""
    n = arr.shape[0]
    fn = getattr(arr, "filename", None)
    if isinstance(arr, np.memmap) and fn is not None and arr.flags.c_contiguous:
        row_bytes = int(np.prod(arr.shape[1:], dtype=np.int64)) * arr.dtype.itemsize
        with open(fn, "rb") as f:
            for s in range(0, n, step):
                e = min(n, s + step)
                f.seek(arr.offset + s * row_bytes)
                yield s, np.fromfile(f, dtype=arr.dtype, count=(e - s) * row_bytes // arr.dtype.itemsize
                                     ).reshape((e - s,) + arr.shape[1:])
        return
    for s in range(0, n, step):
        yield s, np.asarray(arr[s:s + step])


class Packer:
    """Collects accepted entries chunk by chunk; :meth:`finish` returns the packed arrays.

    storage: ``"exact"`` (float32 points) or ``"compact"`` (int16 xyz + float16 features,
      :func:`~simfuse.memory._codes.pack_points`).
    staging: a directory to stream the large columns (descriptors, points) into, or None (RAM).
    """

    def __init__(self, dim: int, storage: str = "exact", staging: Optional[Path] = None) -> None:
        self.dim, self.storage, self.staging = dim, storage, staging
        self.n = 0
        self.n_features: Optional[int] = None
        self.feature_source = ""
        self._cols: Dict[str, Column] = {}
        self._counts: List[np.ndarray] = []
        self._boxes: List[np.ndarray] = []
        self._labels: List[int] = []
        self._origins: List[np.ndarray] = []
        self._frames: List[str] = []
        self._box_index: List[int] = []
        self._scales: List[np.ndarray] = []

    def _col(self, name: str, dtype: Any, trailing: tuple, file: str) -> Column:
        if name not in self._cols:
            self._cols[name] = Column(dtype, trailing, None if self.staging is None else self.staging / file)
        return self._cols[name]

    def check_features(self, points: np.ndarray, where: str) -> None:
        c = points.shape[1] - 3
        if self.n_features is None:
            self.n_features, self.feature_source = c, where
        elif c != self.n_features:
            raise ValueError(f"{where}.points: expected {3 + self.n_features} columns (3 + C = {self.n_features} "
                             f"features, as in {self.feature_source}), got {points.shape[1]}; one memory holds "
                             f"one point layout")

    def add(self, descriptors: np.ndarray, entries: List[tuple]) -> None:
        m = len(entries)
        if m == 0:
            return
        c = self.n_features or 0
        # descriptors always stream to "descriptors.npy"; a compact build deletes it after coding
        self._col("descriptors", np.float32, (self.dim,), "descriptors.npy").append(descriptors)
        pts = np.concatenate([e[0] for e in entries], axis=0)
        counts = np.array([e[0].shape[0] for e in entries], np.int64)
        boxes = np.stack([e[1] for e in entries])
        if self.storage == "compact":
            from ._codes import pack_points

            off = np.zeros(m + 1, np.int64)
            np.cumsum(counts, out=off[1:])
            xyz, scale, feat = pack_points(pts, off, boxes[:, :3], where=f"entries {self.n}..{self.n + m - 1}")
            self._col("points_xyz", np.int16, (3,), "points_xyz.npy").append(xyz)
            self._col("points_feat", np.float16, (c,), "points_feat.npy").append(feat)
            self._scales.append(scale)
        else:
            self._col("points", np.float32, (3 + c,), "points.npy").append(pts)
        self._counts.append(counts)
        self._boxes.append(boxes)
        self._labels.extend(e[2] for e in entries)
        self._origins.append(np.stack([e[3] for e in entries]))
        self._frames.extend(e[4] for e in entries)
        self._box_index.extend(e[5] for e in entries)
        self.n += m

    def close(self) -> None:
        for col in self._cols.values():
            col.close()

    def finish(self) -> dict:
        n, c = self.n, (self.n_features or 0)
        self._col("descriptors", np.float32, (self.dim,), "descriptors.npy")
        if self.storage == "compact":
            self._col("points_xyz", np.int16, (3,), "points_xyz.npy")
            self._col("points_feat", np.float16, (c,), "points_feat.npy")
        else:
            self._col("points", np.float32, (3 + c,), "points.npy")
        out = {name: col.finish() for name, col in self._cols.items()}
        offsets = np.zeros(n + 1, np.int64)
        if n:
            np.cumsum(np.concatenate(self._counts), out=offsets[1:])
        width = max([len(f) for f in self._frames] + [1])
        out.update(
            offsets=offsets,
            boxes=np.concatenate(self._boxes, axis=0) if self._boxes else np.zeros((0, 7)),
            labels=np.array(self._labels, np.int64),
            origins=np.concatenate(self._origins, axis=0) if self._origins else np.zeros((0, 3)),
            frame_ids=np.array(self._frames, dtype=f"<U{width}"),
            box_index=np.array(self._box_index, np.int64),
        )
        if self.storage == "compact":
            out["points_scale"] = np.concatenate(self._scales, axis=0) if self._scales else np.zeros((0, 3), np.float32)
        return out
