"""Building blocks of :meth:`simfuse.ObjectMemory.build` (private): per-instance validation and the
accumulator that packs accepted entries into the arrays of method.md §2.3."""

from __future__ import annotations

from typing import Any, List, Optional

import numpy as np

from .._validation import check_box, check_int, check_points, check_vector

__all__ = ["UNIT_TOL", "check_instance", "Packer", "unit_rows"]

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
        raise ValueError(f"{name}: expected unit-norm rows (method.md §2.2: z = g / ||g||), row {r} has "
                         f"norm {norms[r]:.6g}")
    return nonzero


class Packer:
    """Collects accepted entries chunk by chunk; :meth:`finish` returns the packed arrays."""

    def __init__(self, dim: int, total: Optional[int]) -> None:
        self.dim = dim
        self.n = 0
        self.n_features: Optional[int] = None
        self.feature_source = ""
        self._prealloc = np.empty((total, dim), np.float32) if total else None
        self._desc: List[np.ndarray] = []
        self._points: List[np.ndarray] = []
        self._counts: List[np.ndarray] = []
        self._boxes: List[np.ndarray] = []
        self._labels: List[int] = []
        self._origins: List[np.ndarray] = []
        self._frames: List[str] = []
        self._box_index: List[int] = []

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
        if self._prealloc is not None and self.n + m <= self._prealloc.shape[0]:
            self._prealloc[self.n:self.n + m] = descriptors
        else:
            if self._prealloc is not None:  # more entries than announced: fall back to chunks
                self._desc.append(self._prealloc[:self.n].copy())
                self._prealloc = None
            self._desc.append(np.ascontiguousarray(descriptors, np.float32))
        self._points.append(np.concatenate([e[0] for e in entries], axis=0))
        self._counts.append(np.array([e[0].shape[0] for e in entries], np.int64))
        self._boxes.append(np.stack([e[1] for e in entries]))
        self._labels.extend(e[2] for e in entries)
        self._origins.append(np.stack([e[3] for e in entries]))
        self._frames.extend(e[4] for e in entries)
        self._box_index.extend(e[5] for e in entries)
        self.n += m

    def finish(self) -> dict:
        n, c = self.n, (self.n_features or 0)
        if self._prealloc is not None:
            desc = self._prealloc
            if desc.shape[0] != n:
                desc.resize((n, self.dim), refcheck=False)
        elif self._desc:
            desc = np.concatenate(self._desc, axis=0)
        else:
            desc = np.zeros((0, self.dim), np.float32)
        self._desc = []
        offsets = np.zeros(n + 1, np.int64)
        if n:
            np.cumsum(np.concatenate(self._counts), out=offsets[1:])
        width = max([len(f) for f in self._frames] + [1])
        return dict(
            descriptors=desc,
            points=np.concatenate(self._points, axis=0) if self._points else np.zeros((0, 3 + c), np.float32),
            offsets=offsets,
            boxes=np.concatenate(self._boxes, axis=0) if self._boxes else np.zeros((0, 7)),
            labels=np.array(self._labels, np.int64),
            origins=np.concatenate(self._origins, axis=0) if self._origins else np.zeros((0, 3)),
            frame_ids=np.array(self._frames, dtype=f"<U{width}"),
            box_index=np.array(self._box_index, np.int64),
        )
