"""Settings and result types of :mod:`simfuse.memory` (private; re-exported there)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, Mapping, NamedTuple, Sequence

import numpy as np

from .._validation import check_int
from ..descriptor import DescriptorConfig

__all__ = ["MemoryConfig", "SourceInstance", "QueryResult", "SearchResult", "SimilarityStudy",
           "QUERY_FIELDS", "config_diff"]

_INDEX_KINDS = ("hnsw_pca", "hnsw", "exact")
_STORAGE = ("exact", "compact")
_HNSW_SPACES = ("l2_mips", "ip")
#: MemoryConfig fields that only affect queries; a loaded memory may take new values for them.
QUERY_FIELDS = ("k", "delta_1", "delta_n", "ef_search", "index_candidates", "num_threads")


@dataclass(frozen=True)
class MemoryConfig:
    """Settings of an :class:`ObjectMemory`. Frozen; validated on construction.

    >>> cfg = MemoryConfig(k=3, index="exact")
    >>> cfg.k, cfg.delta_1, cfg.descriptor.dim
    (3, 0.98, 2304)
    >>> MemoryConfig.from_dict(cfg.to_dict()) == cfg
    True
    """

    descriptor: DescriptorConfig = field(default_factory=DescriptorConfig)
    """Crop and descriptor settings, shared by entries and queries (method.md §2.1, §2.2)."""
    k: int = 5
    """Neighbours K voting in the gate: paper §IV ("Object Memory retrieves K = 5 neighbors")."""
    delta_1: float = 0.98
    """Top-1 acceptance threshold of the gate (method.md §2.4; the paper gives no value). Measured
    by ``python studies/similarity/similarity_study.py`` (docs/decisions.md D10): on the synthetic
    vehicle -> drone transfer (200 source scenes, 4,766 entries; 80 target scenes, 1,772 teacher
    pseudo objects) the Youden-optimal cut between real cars and false positives on clutter is
    0.9825 (J = 0.64), floored to 0.98: it accepts 97 % of well-localised cars (IoU >= 0.5), 69 % of
    poorly localised ones and 21 % of false positives. vehicle -> quadruped gives the same value
    (0.9815), and so does the ``frame="ray"`` descriptor (0.9822)."""
    delta_n: float = 0.95
    """Minimum similarity of a voting neighbour (method.md §2.4): the 5 % quantile (0.9565) of the
    K-th leave-one-out neighbour's similarity in the same study, floored to 0.01 — a voter must be
    as similar as the source's own neighbours usually are."""
    index: str = "hnsw_pca"
    """Candidate search: ``"hnsw_pca"`` (HNSW on a ``pca_dim`` projection, then exact re-ranking),
    ``"hnsw"`` (HNSW on the full descriptors) or ``"exact"`` (brute force). Chosen by
    benchmarks/bench_retrieval.py: the projection makes the index ~10x smaller and faster to build
    at the same recall on structured descriptors (docs/decisions.md)."""
    pca_dim: int = 256
    """Dimensions of the index projection (``"hnsw_pca"``); benchmarks/bench_retrieval.py."""
    pca_sample: int = 20000
    """Entries (seeded sample) the projection is fitted on."""
    hnsw_m: int = 16
    """HNSW graph degree M. First chosen as 12 on 100k structured descriptors
    (benchmarks/bench_retrieval.py: M = 8/12/16 all reach recall@5 1.0 at ef 192-256 there); raised
    to 16 with the ``"l2_mips"`` space and shards (D-15.5): on the 351k nuScenes-like memory at
    ef 192, one M-12 ``"ip"`` graph missed 1.2 % of drone queries' exact top-1, one M-16 ``"ip"``
    graph 0.9 %, one M-16 ``"l2_mips"`` graph 0.5 %."""
    hnsw_space: str = "l2_mips"
    """How the graph measures the inner product (:class:`~simfuse.memory._retrieval.HnswIndex`):
    ``"l2_mips"`` (Euclidean on norm-augmented vectors: the same ranking, a metric graph) or
    ``"ip"`` (hnswlib's ``1 - dot``, the layout before D-15.5; memories saved so still load)."""
    ef_construction: int = 200
    """HNSW build beam width (hnswlib default)."""
    ef_search: int = 256
    """HNSW query beam width per shard; the effective value is ``max(ef_search, candidates)``.
    hnswlib does not save it, the manifest does. 192 until D-15.5 (ef = 128 missed exact top-5
    neighbours of outlying queries in tests/test_memory.py's structured set and gave recall@5
    0.9998 at 100k; 192 found all there); 256 since: at 351k entries in 4 ``"l2_mips"`` M-16
    shards it takes the gate to 99.92 % identical to exact search on 10,000 drone queries
    (192: 99.87 %) at 12.6x the speed of brute force (benchmarks/memory_340k_reindex.py)."""
    shard_size: int = 100_000
    """Most entries per HNSW graph: a memory of N entries builds ``ceil(N / shard_size)`` graphs
    (round-robin rows) and a query searches them all (docs/decisions.md D-15.5). Measured on the
    351k nuScenes-like memory with 10,000 drone queries: one graph missed the exact top-1 of
    0.5 % of queries (M 16, ``"l2_mips"``, ef 192) and 1.2 % as first shipped (M 12, ``"ip"``);
    4 graphs of 88k at ef 256 0.08 % at 12.6x brute force, 8 graphs of 44k at ef 192 0.07 % at
    only 9.6x. Memories up to 100k entries (every test) keep one graph."""
    index_candidates: int = 64
    """Entries the index returns per query for the exact re-rank, of which the best ``K'`` are
    kept (so answers stay the §2.4 ``K' = max(4K, 32)`` re-ranked entries). Measured: with exact
    search on the PCA-256 projection itself, 32 candidates contain the exact top-1 of 99.87 % of
    10,000 cross-platform queries at 351k entries, 64 of 99.96 % (D-15.5)."""
    num_threads: int = 2
    """Threads for index build and query (the 2-core machines here). With more than one build
    thread the graph can depend on scheduling; ``num_threads=1`` builds bit-reproducibly."""
    seed: int = 0
    """Seeds the index build (hnswlib ``random_seed``) and the projection's fitting sample."""
    chunk_size: int = 512
    """Instances encoded per call during :meth:`ObjectMemory.build`."""
    storage: str = "exact"
    """What the memory keeps (docs/decisions.md D-15.1): ``"exact"`` — float32 descriptors and
    points (9.2 kB of descriptor per entry), the gate is the paper's exact cosine; ``"compact"`` —
    ``code_dim`` PCA codes (1.15 kB) and int16/float16 points, candidates re-ranked on the codes.
    Measured on real nuscenes_hdl32 descriptors (benchmarks/memory_340k.py): the compact gate
    takes the same accept decision for >= 99.9 % of cross-platform queries but not always the
    same top-1 entry, because near-ties between entries are closer (median top-1/top-2 gap
    3e-4 at 7k entries) than any ~1 kB code reproduces; hence exact is the default."""
    code_dim: int = 1024
    """PCA coefficients per entry in ``storage="compact"``: the first 128 as float16, the rest
    int8 (1,152 bytes at 1024; :mod:`simfuse.memory._codes`)."""

    def __post_init__(self) -> None:
        if not isinstance(self.descriptor, DescriptorConfig):
            raise TypeError(f"config.descriptor: expected a DescriptorConfig, got {type(self.descriptor).__name__}")
        for name, lo in (("k", 1), ("pca_dim", 1), ("pca_sample", 1), ("hnsw_m", 2), ("ef_construction", 1),
                         ("ef_search", 1), ("shard_size", 1), ("index_candidates", 1), ("num_threads", 1),
                         ("seed", 0), ("chunk_size", 1), ("code_dim", 1)):
            object.__setattr__(self, name, check_int(getattr(self, name), f"config.{name}", minimum=lo))
        for name in ("delta_1", "delta_n"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)):
                raise TypeError(f"config.{name}: expected a number, got {type(v).__name__}")
            if not np.isfinite(v) or not -1.0 <= float(v) <= 1.0:
                raise ValueError(f"config.{name}: expected a cosine similarity in [-1, 1], got {v!r}")
            object.__setattr__(self, name, float(v))
        if not isinstance(self.index, str) or self.index not in _INDEX_KINDS:
            raise ValueError(f"config.index: expected one of {_INDEX_KINDS}, got {self.index!r}")
        if not isinstance(self.hnsw_space, str) or self.hnsw_space not in _HNSW_SPACES:
            raise ValueError(f"config.hnsw_space: expected one of {_HNSW_SPACES}, got {self.hnsw_space!r}")
        if not isinstance(self.storage, str) or self.storage not in _STORAGE:
            raise ValueError(f"config.storage: expected one of {_STORAGE}, got {self.storage!r}")
        if self.storage == "compact" and self.code_dim > self.descriptor.dim:
            raise ValueError(f"config.code_dim: expected <= descriptor dim {self.descriptor.dim}, got {self.code_dim}")
        if self.index == "hnsw_pca" and self.pca_dim >= self.descriptor.dim:
            raise ValueError(f"config.pca_dim: expected < descriptor dim {self.descriptor.dim}, got {self.pca_dim}")

    def to_dict(self) -> dict:
        """Plain JSON-able dict (the descriptor config nested), inverse of :meth:`from_dict`."""
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        d["descriptor"] = self.descriptor.to_dict()
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "MemoryConfig":
        """Config from :meth:`to_dict` output; unknown fields are an error."""
        if not isinstance(d, Mapping):
            raise TypeError(f"d: expected a mapping, got {type(d).__name__}")
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"d: unknown MemoryConfig fields {unknown}; expected a subset of {sorted(names)}")
        kw = dict(d)
        if "descriptor" in kw:
            kw["descriptor"] = DescriptorConfig.from_dict(kw["descriptor"])
        return cls(**kw)


class SourceInstance(NamedTuple):
    """One labelled source object (method.md §2.3).

    >>> import numpy as np
    >>> inst = SourceInstance(np.zeros((5, 4), np.float32), np.array([10.0, 0, 0, 4, 2, 1.5, 0]), 1,
    ...                       np.zeros(3), "000001", 0)
    >>> inst.points.shape, inst.label, inst.context is None
    ((5, 4), 1, True)
    """

    points: Any
    """(P, 3+C) float32 — all points inside the source box, source sensor frame, then C features."""
    box: Any
    """(7,) float — the source GT box ``[x, y, z, dx, dy, dz, yaw]`` (method.md §1)."""
    label: int
    """Class id >= 1."""
    origin: Any
    """(3,) float — source sensor position in the frame of ``points``."""
    frame_id: str
    """Source frame (scan) id."""
    box_index: int
    """Index of the box in its frame's GT."""
    context: Any = None
    """Optional (P', 3+C) float32 — candidate points for the descriptor crop, e.g. the points in the
    box grown by ``sparse_margin``. Only a sparse crop (method.md §2.1 step 2) looks past the box; with
    ``None`` it is encoded from ``points`` alone (queries are cropped from the whole scan). Not
    stored. Always ``None`` on instances returned by :meth:`ObjectMemory.instance`."""


class QueryResult(NamedTuple):
    """Outcome of the §2.4 gate for Q queries.

    >>> import numpy as np
    >>> r = QueryResult(np.array([True]), np.array([7]), np.float32([0.99]), np.array([1]),
    ...                 np.array([[7, 3, -1]]))
    >>> r.accepted.tolist(), r.index.tolist(), r.neighbours.shape
    ([True], [7], (1, 3))
    """

    accepted: Any
    """(Q,) bool — the gate accepted (top-1 similarity >= delta_1 and N_i not empty)."""
    index: Any
    """(Q,) int64 — the top-1 entry (goes to Target Simulation) when accepted, else -1."""
    similarity: Any
    """(Q,) float32 — a_top1, the best exact cosine (also for rejected queries); -1.0 when the query
    had no candidate (unencodable crop, empty memory)."""
    label: Any
    """(Q,) int64 — the voted class when accepted, else 0."""
    neighbours: Any
    """(Q, K) int64 — N_i (top-K re-ranked entries with similarity >= delta_n), best first, padded
    with -1 (reported for rejected queries too)."""


class SearchResult(NamedTuple):
    """Raw re-ranked neighbours, no gate.

    >>> import numpy as np
    >>> r = SearchResult(np.array([[4, -1]]), np.float32([[0.97, -np.inf]]))
    >>> r.index.tolist(), bool(np.isinf(r.similarity[0, 1]))
    ([[4, -1]], True)
    """

    index: Any
    """(Q, k) int64 — entries by decreasing exact cosine, -1 padded."""
    similarity: Any
    """(Q, k) float32 — their cosines, -inf where padded."""


class SimilarityStudy(NamedTuple):
    """Leave-one-out similarities of a memory against itself (:meth:`ObjectMemory.similarity_study`).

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
    """(S, K) int64 — those entries."""
    same_label: np.ndarray
    """(S, K) bool — neighbour has the query's label."""
    quantiles: tuple
    """The quantile levels used in :meth:`as_dict`."""

    def as_dict(self) -> dict:
        """``{"top1": {q: v}, "topK": {q: v}, "n_queries": S, "k": K}`` (JSON-able)."""
        top1 = self.similarity[:, 0] if self.similarity.shape[1] else np.zeros(0)
        topk = self.similarity[:, -1] if self.similarity.shape[1] else np.zeros(0)

        def qs(v):
            v = v[np.isfinite(v)]
            return {f"{q:g}": (float(np.quantile(v, q)) if v.size else None) for q in self.quantiles}

        return {"n_queries": int(self.query_index.size), "k": int(self.similarity.shape[1]),
                "top1": qs(top1), f"top{self.similarity.shape[1]}": qs(topk),
                "top1_same_label": float(self.same_label[:, 0].mean()) if self.same_label.size else None}


def config_diff(a: MemoryConfig, b: MemoryConfig, skip: Sequence[str] = ()) -> list:
    """``["field: a_value vs b_value", ...]`` for the fields (descriptor fields as
    ``descriptor.name``) where ``a`` and ``b`` differ, except those in ``skip``.

    >>> config_diff(MemoryConfig(), MemoryConfig(k=3, descriptor=DescriptorConfig(k=16)))
    ['descriptor.k: 24 vs 16', 'k: 5 vs 3']
    >>> config_diff(MemoryConfig(), MemoryConfig(k=3), skip=("k",))
    []
    """
    da, db = a.to_dict(), b.to_dict()
    out = []
    for key in da:
        if key in skip or da[key] == db[key]:
            continue
        if key == "descriptor":
            out += [f"descriptor.{k}: {da[key][k]!r} vs {db[key][k]!r}" for k in da[key] if da[key][k] != db[key][k]]
        else:
            out.append(f"{key}: {da[key]!r} vs {db[key]!r}")
    return out
