"""The §2.4 queries of an :class:`~simfuse.memory.ObjectMemory` (private; docs/method.md §2.3-§2.4).

:class:`QueryMethods` is a base of ``ObjectMemory``: users call ``memory.query(...)``,
``memory.query_descriptors(...)`` and ``memory.search(...)`` there (the threshold studies are
functions of :mod:`simfuse.memory.thresholds`). Candidates come from the index or the brute force, the
exact re-rank and the gate from :mod:`simfuse.memory._retrieval`; a ``storage="compact"`` memory
answers from its codes (:mod:`simfuse.memory._codes`). The methods read the memory's state
(``_config``, ``_a``, ``_index``, ``_projection``, ``_book``) that ``ObjectMemory`` sets up.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Optional

import numpy as np

from . import _retrieval as _r
from . import _codes
from ._build import unit_rows
from ._config import QueryResult, SearchResult, config_diff
from .._validation import check_array, check_boxes, check_int, check_points, check_vector, to_numpy
from ..descriptor import DescriptorConfig, EncodedCrops, encode_crops

__all__ = ["QueryMethods"]


class QueryMethods:
    """The query methods of :class:`~simfuse.memory.ObjectMemory` (a base class; not used alone)."""

    def _check_queries(self, z: Any, valid: Any, descriptor_config: Any):
        if descriptor_config is not None:
            if not isinstance(descriptor_config, DescriptorConfig):
                raise TypeError(f"descriptor_config: expected a DescriptorConfig, got {type(descriptor_config).__name__}")
            if descriptor_config != self._config.descriptor:
                diff = config_diff(dataclasses.replace(self._config, descriptor=descriptor_config), self._config)
                raise ValueError(f"descriptor_config: the queries were encoded with another descriptor config than "
                                 f"the memory's ({'; '.join(diff)}); their similarities would be meaningless")
        if isinstance(z, EncodedCrops):
            z, valid = z.descriptors, z.valid if valid is None else valid
        arr, restore = to_numpy(z, "z")
        if np.ndim(arr) == 2 and arr.shape[1] != self.dim:
            raise ValueError(f"z: expected shape (Q, {self.dim}) (the memory's descriptor dim), got {tuple(arr.shape)}")
        q = check_array(arr, "z", shape=(None, self.dim), dtype=np.float32)
        ok = unit_rows(q, "z", allow_zero=True)
        if valid is not None:
            v, _ = to_numpy(valid, "valid")
            v = check_array(v, "valid", shape=(q.shape[0],), dtype=bool, kind="int")
            ok &= v
        return q, ok, restore

    def _candidates(self, q: np.ndarray, kc: int, exact: bool) -> np.ndarray:
        n = len(self)
        kc = min(kc, n)
        if kc == 0 or q.shape[0] == 0:
            return np.full((q.shape[0], kc), -1, np.int64)
        if exact or self._index is None:
            return self._brute_force(q, kc)
        x = _r.project(q, self._projection)
        kf = min(max(kc, self._config.tuning.index_candidates), n)  # more than K' for the re-rank: D-15.5
        try:
            return self._index.knn(x, kf, ef=max(self._config.tuning.ef_search, kf), num_threads=self._config.num_threads)
        except RuntimeError as exc:  # hnswlib could not return kc results: answer exactly instead
            import warnings

            warnings.warn(f"ObjectMemory: HNSW search failed ({exc}); falling back to exact search", RuntimeWarning)
            return self._brute_force(q, kc)

    def _brute_force(self, q: np.ndarray, kc: int, exclude: Any = None) -> np.ndarray:
        if self._book is None:
            return _r.exact_candidates(self._a["descriptors"], q, kc, exclude=exclude)
        qp = np.asarray(q, np.float64) @ self._book.basis  # the mean's term is the same for every entry
        return _r.exact_candidates(_codes.CodeMatrix(self._a["codes_hi"], self._a["codes_lo"], self._book), qp, kc,
                                   exclude=exclude)

    def _rerank(self, q: np.ndarray, cand: np.ndarray):
        if self._book is None:
            return _r.rerank(self._a["descriptors"], q, cand)
        cand = np.ascontiguousarray(cand, np.int64)
        _r._check_rerank(self._a["codes_hi"], q[:, :self._a["codes_hi"].shape[1]], cand)
        sims = _codes.code_rerank(self._a["codes_hi"], self._a["codes_lo"], _codes.code_queries(q, self._book), cand)
        return _r._sort_ranked(cand, sims)

    def _ranked(self, q: np.ndarray, ok: np.ndarray, k: int, exact: bool):
        width = min(_r.candidate_count(k), len(self))
        idx = np.full((q.shape[0], width), -1, np.int64)
        sim = np.full((q.shape[0], width), -np.inf)
        rows = np.nonzero(ok)[0]
        if rows.size and width:
            cand = self._candidates(q[rows], width, exact)  # the index may return more than width
            i, s = self._rerank(q[rows], cand)
            idx[rows], sim[rows] = i[:, :width], s[:, :width]
        return idx, sim

    def search(self, z: Any, k: Optional[int] = None, *, exact: bool = False, valid: Any = None,
               descriptor_config: Optional[DescriptorConfig] = None) -> SearchResult:
        """The top ``k`` (default ``config.k``) re-ranked entries per query, no gate: the input of
        a similarity study (e.g. true vs false pseudo boxes). Arguments as :meth:`query_descriptors`."""
        k = self._config.k if k is None else check_int(k, "k", minimum=1)
        q, ok, restore = self._check_queries(z, valid, descriptor_config)
        idx, sim = self._ranked(q, ok, k, exact)
        out_i = np.full((q.shape[0], k), -1, np.int64)
        out_s = np.full((q.shape[0], k), -np.inf, np.float32)
        w = min(k, idx.shape[1])
        out_i[:, :w], out_s[:, :w] = idx[:, :w], sim[:, :w]
        return SearchResult(restore(out_i), restore(out_s))

    def query_descriptors(self, z: Any, *, exact: bool = False, valid: Any = None,
                          descriptor_config: Optional[DescriptorConfig] = None) -> QueryResult:
        """The §2.4 gate for precomputed query descriptors.

        z: (Q, D) float32 unit rows (zero rows = unencodable crop -> no match), or an
          :class:`~simfuse.descriptor.EncodedCrops` (its ``valid`` is used).
        exact: brute-force candidates instead of the index (the reference answer).
        valid: optional (Q,) bool; False rows are "no match".
        descriptor_config: the config the queries were encoded with; must equal the memory's.
        numpy in -> numpy out; torch in -> torch out on the same device.
        """
        q, ok, restore = self._check_queries(z, valid, descriptor_config)
        return self._gate(q, ok, exact, restore)

    def _gate(self, q: np.ndarray, ok: np.ndarray, exact: bool, restore: Any) -> QueryResult:
        c = self._config
        idx, sim = self._ranked(q, ok, c.k, exact)
        g = _r.gate(idx, sim, np.asarray(self._a["labels"]), c.k, c.delta_1, c.delta_n)
        return QueryResult(*(restore(a) for a in g))

    def query(self, points: Any, boxes: Any, *, origin: Any = None, exact: bool = False) -> QueryResult:
        """Crop, encode (``config.descriptor``, docs/method.md §2.1-§2.2) and gate (§2.4) Q boxes of one scan.

        points: (N, 3+C) float32 — the target scan, xyz in metres in its sensor frame, then C features.
        boxes: (Q, 7) float — pseudo boxes ``[x, y, z, dx, dy, dz, yaw]`` (docs/method.md §1).
        origin: (3,) float — the scan's sensor position (default zeros; used by ``frame="ray"``).
        A box whose crop has no points is "no match". numpy in -> numpy out, torch in -> torch out.
        """
        arr, restore = to_numpy(points, "points")
        pts = check_points(arr, "points")
        bx = check_boxes(boxes, "boxes")
        org = None if origin is None else check_vector(origin, "origin", 3)
        enc = encode_crops(pts, bx, origin=org, config=self._config.descriptor)
        return self._gate(np.asarray(enc.descriptors), np.asarray(enc.valid, bool), exact, restore)
