"""Studies of the §2.4 gate's thresholds on an :class:`~simfuse.memory.ObjectMemory` (docs/method.md §2.4;
how the defaults were set: docs/decisions.md D10).

- :func:`similarity_study` — leave-one-out similarities of a memory against itself, the
  calibration input for ``delta_1`` / ``delta_n`` (:class:`SimilarityStudy`).
- :func:`apply_gate` — the gate on a :meth:`~simfuse.memory.ObjectMemory.search` result at other
  thresholds, so a sweep searches once.

Both were ``ObjectMemory`` methods until 0.2 (``memory.similarity_study(...)``,
``memory.apply_gate(...)``); those spellings warn and are removed in 0.3 (D-26.11).
"""

from __future__ import annotations

from typing import Any, NamedTuple, Optional, Sequence

import numpy as np

from . import _retrieval as _r
from ._config import QueryResult, SearchResult
from .._validation import check_int, make_rng

__all__ = ["SimilarityStudy", "similarity_study", "apply_gate"]

_QUANTILES = (0.01, 0.05, 0.1, 0.25, 0.5, 0.75, 0.9, 0.95, 0.99)


class SimilarityStudy(NamedTuple):
    """Leave-one-out similarities of a memory against itself (:func:`similarity_study`); S sampled
    entries, K = ``config.k`` neighbours each.

    >>> import numpy as np
    >>> s = SimilarityStudy(np.array([0, 1]), np.float32([[0.99, 0.9], [0.97, 0.95]]),
    ...                     np.array([[1, 2], [0, 2]]), np.array([[True, False], [True, True]]), (0.5,))
    >>> d = s.as_dict()
    >>> d["n_queries"], d["k"], round(d["top1"]["0.5"], 3), d["top1_same_label"]
    (2, 2, 0.98, 1.0)
    """

    query_index: np.ndarray
    """(S,) int64 — the sampled entries used as queries."""
    similarity: np.ndarray
    """(S, K) float32 — their top-K exact cosines to other entries (other frames), -inf padded."""
    neighbours: np.ndarray
    """(S, K) int64 — those entries, -1 padded."""
    same_label: np.ndarray
    """(S, K) bool — neighbour has the query's label."""
    quantiles: tuple
    """The quantile levels (fractions in [0, 1]) used in :meth:`as_dict`."""

    def as_dict(self) -> dict:
        """``{"top1": {q: v}, "topK": {q: v}, "n_queries": S, "k": K, "top1_same_label": fraction}``
        (JSON-able; a quantile of no finite value is None)."""
        top1 = self.similarity[:, 0] if self.similarity.shape[1] else np.zeros(0)
        topk = self.similarity[:, -1] if self.similarity.shape[1] else np.zeros(0)

        def qs(v):
            v = v[np.isfinite(v)]
            return {f"{q:g}": (float(np.quantile(v, q)) if v.size else None) for q in self.quantiles}

        return {"n_queries": int(self.query_index.size), "k": int(self.similarity.shape[1]),
                "top1": qs(top1), f"top{self.similarity.shape[1]}": qs(topk),
                "top1_same_label": float(self.same_label[:, 0].mean()) if self.same_label.size else None}


def _check_memory(memory: Any) -> None:
    from ._object_memory import ObjectMemory

    if not isinstance(memory, ObjectMemory):
        raise TypeError(f"memory: expected an ObjectMemory, got {type(memory).__name__}")


def similarity_study(memory: Any, n_queries: int = 2000, *, seed: Any = 0, exclude_same_frame: bool = True,
                     quantiles: Sequence[float] = _QUANTILES) -> SimilarityStudy:
    """Leave-one-out similarities of ``memory`` against itself: ``n_queries`` seeded entries, each
    against all entries except itself and (``exclude_same_frame``) the entries of its own frame,
    exact brute force (``O(n_queries N D)``), top ``memory.config.k``. The calibration input for
    ``delta_1`` / ``delta_n`` (docs/method.md §2.4, docs/decisions.md D10).

    >>> import numpy as np
    >>> from simfuse.descriptor import DescriptorConfig
    >>> from simfuse.memory import MemoryConfig, ObjectMemory, SourceInstance
    >>> cfg = MemoryConfig(descriptor=DescriptorConfig(n_points=16, embed_dim=12, n_stages=2, k=4),
    ...                    index="exact", k=2)
    >>> box = np.array([10.0, 0, 0, 4, 2, 1.5, 0])
    >>> pts = (np.random.default_rng(0).uniform(-0.5, 0.5, (50, 3)) * box[3:6] + box[:3]).astype(np.float32)
    >>> memory = ObjectMemory.build([SourceInstance(pts, box, 1, np.zeros(3), f"f{i % 2}", 0) for i in range(4)],
    ...                             cfg, progress=False)
    >>> study = similarity_study(memory, 3, seed=0)
    >>> study.neighbours.shape, bool(study.same_label.all()), round(float(study.similarity[0, 0]), 4)
    ((3, 2), True, 1.0)
    """
    _check_memory(memory)
    n = len(memory)
    s = min(check_int(n_queries, "n_queries", minimum=1), n)
    rng = make_rng(seed)
    rows = np.sort(rng.choice(n, size=s, replace=False)) if s else np.zeros(0, np.int64)
    if exclude_same_frame:
        _, groups = np.unique(np.asarray(memory.frame_ids), return_inverse=True)
    else:
        groups = np.arange(n)
    q = np.asarray(memory.descriptors[rows], np.float32)
    k = memory.config.k
    cand = memory._brute_force(q, _r.candidate_count(k), exclude=(groups[rows], groups))
    idx, sim = memory._rerank(q, cand)
    out_i = np.full((s, k), -1, np.int64)
    out_s = np.full((s, k), -np.inf, np.float32)
    w = min(k, idx.shape[1])
    out_i[:, :w], out_s[:, :w] = idx[:, :w], sim[:, :w]
    labels = np.asarray(memory.labels)
    same = (out_i >= 0) & (labels[np.maximum(out_i, 0)] == labels[rows][:, None])
    return SimilarityStudy(rows.astype(np.int64), out_s, out_i, same, tuple(float(x) for x in quantiles))


def apply_gate(memory: Any, search: SearchResult, *, delta_1: Optional[float] = None,
               delta_n: Optional[float] = None) -> QueryResult:
    """The §2.4 gate of ``memory`` on ``search`` (a :meth:`~simfuse.memory.ObjectMemory.search`
    result with ``k >= memory.config.k`` columns), at ``delta_1`` / ``delta_n`` (cosines in
    [-1, 1]; default the memory's), e.g. a threshold sweep that searches once. Equals
    ``memory.with_config(delta_1=..., delta_n=...).query_descriptors(z)`` up to the float32 rounding
    of a :class:`~simfuse.memory.SearchResult`'s similarities (one within ~1e-7 of a threshold may
    fall on the other side).

    >>> import numpy as np
    >>> from simfuse.descriptor import DescriptorConfig
    >>> from simfuse.memory import MemoryConfig, ObjectMemory, SourceInstance
    >>> cfg = MemoryConfig(descriptor=DescriptorConfig(n_points=16, embed_dim=12, n_stages=2, k=4), index="exact")
    >>> box = np.array([10.0, 0, 0, 4, 2, 1.5, 0])
    >>> pts = (np.random.default_rng(0).uniform(-0.5, 0.5, (50, 3)) * box[3:6] + box[:3]).astype(np.float32)
    >>> memory = ObjectMemory.build([SourceInstance(pts, box, 1, np.zeros(3), "f", 0)], cfg, progress=False)
    >>> z = np.asarray(memory.descriptors[:1])
    >>> found = memory.search(z)
    >>> apply_gate(memory, found).accepted.tolist() == memory.query_descriptors(z).accepted.tolist()
    True
    >>> apply_gate(memory, found, delta_n=1.5)
    Traceback (most recent call last):
    ...
    ValueError: config.delta_n: expected a cosine similarity in [-1, 1], got 1.5
    """
    _check_memory(memory)
    c = memory.config
    d1 = c.delta_1 if delta_1 is None else delta_1
    dn = c.delta_n if delta_n is None else delta_n
    if delta_1 is not None or delta_n is not None:  # validated as a config would validate them
        checked = memory.with_config(delta_1=d1, delta_n=dn).config
        d1, dn = checked.delta_1, checked.delta_n
    idx = np.asarray(search.index)
    sim = np.asarray(search.similarity, np.float64)
    if idx.ndim != 2 or idx.shape[1] < c.k or sim.shape != idx.shape:
        raise ValueError(f"search: expected a SearchResult with k >= {c.k} columns, got {idx.shape}")
    return QueryResult(*_r.gate(idx, sim, np.asarray(memory.labels), c.k, d1, dn))
