"""Object Memory: labelled source instances, their descriptors, and gated retrieval
(docs/method.md §2.3, §2.4; paper §III-B).

- :class:`MemoryConfig` — frozen, validated settings (descriptor, ``k``, ``delta_1``, ``delta_n``, index,
  storage, threads); the index / storage tuning grouped in its ``tuning`` (:class:`IndexConfig`).
- :class:`SourceInstance` — one labelled source object: the points inside its box, in its sensor frame.
- :class:`ObjectMemory` — ``ObjectMemory.build(instances, config)`` encodes and indexes;
  :meth:`~ObjectMemory.query` / :meth:`~ObjectMemory.query_descriptors` apply the §2.4 gate and
  return a :class:`QueryResult`; :meth:`~ObjectMemory.search` gives the raw re-ranked neighbours;
  :meth:`~ObjectMemory.save` / :meth:`~ObjectMemory.load` persist it (memory-mappable directory,
  :mod:`simfuse.memory._store`).
- :func:`similarity_study` / :func:`apply_gate` — threshold studies on a memory
  (:mod:`simfuse.memory.thresholds`).
- :func:`size_residual` / :func:`normalize_sizes` / :func:`normalize_instances` — SN of the source
  objects to the target's car size before a cross-dataset build (:mod:`simfuse.memory.sizes`, D-25.12).

Retrieval (docs/method.md §2.4): ``K' = max(4K, 32)`` candidates from an HNSW index over a PCA projection
of the descriptors (``index="hnsw_pca"``, default), over the full descriptors (``"hnsw"``) or from
blocked numpy brute force (``"exact"``, and ``exact=True`` on any query), then exact full-dimension
cosine re-ranking (float32 values, float64 accumulation; ties to the smaller entry index) and the
gate (:mod:`simfuse.memory._retrieval`). The approximate modes answer exactly like the brute force whenever
the index's ``K'`` candidates contain the exact top ``K`` (docs/decisions.md D12, D-15.5).

``ObjectMemory`` is defined in :mod:`simfuse.memory._object_memory`; its methods live by concern in
private modules it inherits from: the queries
in :mod:`simfuse.memory._queries`, the class names in :mod:`simfuse.memory._classes`, the verified
gate's calibration record in :mod:`simfuse.memory._verified_api` (the gate itself is
:mod:`simfuse.gate`).

"No match" (``accepted=False, index=-1, label=0, similarity=-1.0, neighbours all -1``): a query
crop with no points (docs/method.md §2.1 step 4), and every query to an empty memory. An empty memory
is legal (built from no encodable instance; it saves and loads).
"""

from __future__ import annotations

from typing import Any

from ._config import QUERY_FIELDS, IndexConfig, MemoryConfig, QueryResult, SearchResult, SourceInstance
from ._object_memory import ObjectMemory
from ._store import MemoryFormatError
from .sizes import normalize_instances, normalize_sizes, size_residual
from .thresholds import SimilarityStudy, apply_gate, similarity_study

from ._calibration import GateCalibration

__all__ = ["MemoryConfig", "IndexConfig", "SourceInstance", "QueryResult", "SearchResult", "SimilarityStudy",
           "ObjectMemory", "MemoryFormatError", "GateCalibration", "similarity_study", "apply_gate",
           "size_residual", "normalize_sizes", "normalize_instances"]

#: names that moved to :mod:`simfuse.gate` (issue 26); they resolve here until 0.3 with a warning
_MOVED_TO_GATE = ("VerifyConfig", "VerifiedMatch", "BUILTIN_THRESHOLDS", "BUILTIN_LOGISTIC")


def __getattr__(name: str) -> Any:
    if name in _MOVED_TO_GATE:
        import warnings

        from .. import gate  # the deprecated path only; memory/ itself never uses the gate (D-26.1)

        warnings.warn(f"simfuse.memory.{name} moved to simfuse.gate.{name}; the old path is removed in 0.3",
                      DeprecationWarning, stacklevel=2)
        return getattr(gate, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
