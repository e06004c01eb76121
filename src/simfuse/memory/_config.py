"""Settings and result types of :mod:`simfuse.memory` (private; re-exported there)."""

from __future__ import annotations

import dataclasses
import functools
import warnings
from dataclasses import dataclass, field
from typing import Any, Mapping, NamedTuple, Sequence

import numpy as np

from .._validation import check_int
from ..descriptor import DescriptorConfig

__all__ = ["MemoryConfig", "IndexConfig", "SourceInstance", "QueryResult", "SearchResult", "QUERY_FIELDS",
           "config_diff", "replace_flat"]

_INDEX_KINDS = ("hnsw_pca", "hnsw", "exact")
_STORAGE = ("exact", "compact")
_HNSW_SPACES = ("l2_mips", "ip")
#: Names (in the flat :meth:`MemoryConfig.to_dict` layout) of the settings that only affect queries:
#: a loaded memory may take new values for them (:meth:`ObjectMemory.with_config`, ``load(config=)``).
QUERY_FIELDS = ("k", "delta_1", "delta_n", "ef_search", "index_candidates", "num_threads")


@dataclass(frozen=True)
class IndexConfig:
    """Index and storage tuning of an :class:`ObjectMemory` (``MemoryConfig.tuning``). Frozen;
    validated on construction. The defaults were measured (docs/decisions.md D12, D-15.1, D-15.5);
    none of them changes which entries exist, only how fast and how exactly they are found.

    >>> IndexConfig().ef_search, IndexConfig(ef_search=512).ef_search
    (256, 512)
    """

    pca_dim: int = 256
    """Dimensions of the ``index="hnsw_pca"`` projection (D12)."""
    pca_sample: int = 20000
    """Entries (a seeded sample) the projection and the compact code book are fitted on (D12)."""
    hnsw_m: int = 16
    """HNSW graph degree M (D-15.5)."""
    hnsw_space: str = "l2_mips"
    """How the graph measures the inner product: ``"l2_mips"`` (Euclidean on norm-augmented
    vectors: the same ranking, a metric graph) or ``"ip"`` (hnswlib's ``1 - dot``, the layout of
    memories saved before D-15.5, which still load)."""
    ef_construction: int = 200
    """HNSW build beam width (hnswlib's default)."""
    ef_search: int = 256
    """HNSW query beam width per shard; the effective value is ``max(ef_search, candidates)``.
    Query-time: hnswlib does not save it, the manifest does (D-15.5)."""
    shard_size: int = 100_000
    """Most entries per HNSW graph: N entries build ``ceil(N / shard_size)`` graphs of round-robin
    rows, and a query searches them all (D-15.5)."""
    index_candidates: int = 64
    """Entries the index returns per query for the exact re-rank, of which the best
    ``K' = max(4K, 32)`` are kept (docs/method.md §2.4; D-15.5). Query-time."""
    seed: int = 0
    """Seeds the index build (hnswlib ``random_seed``) and the projection's fitting sample."""
    chunk_size: int = 512
    """Instances encoded per call during :meth:`ObjectMemory.build` (bounds the build's memory)."""
    code_dim: int = 1024
    """PCA coefficients per entry in ``storage="compact"``: the first 128 as int16, the rest int8
    (1,152 bytes at 1024; :mod:`simfuse.memory._codes`, D-15.1)."""

    def __post_init__(self) -> None:
        for name, lo in (("pca_dim", 1), ("pca_sample", 1), ("hnsw_m", 2), ("ef_construction", 1),
                         ("ef_search", 1), ("shard_size", 1), ("index_candidates", 1), ("seed", 0),
                         ("chunk_size", 1), ("code_dim", 1)):
            object.__setattr__(self, name, check_int(getattr(self, name), f"config.tuning.{name}", minimum=lo))
        if not isinstance(self.hnsw_space, str) or self.hnsw_space not in _HNSW_SPACES:
            raise ValueError(f"config.tuning.hnsw_space: expected one of {_HNSW_SPACES}, got {self.hnsw_space!r}")


_TUNING = tuple(f.name for f in dataclasses.fields(IndexConfig))


@dataclass(frozen=True)
class MemoryConfig:
    """Settings of an :class:`ObjectMemory`. Frozen; validated on construction.

    >>> cfg = MemoryConfig(k=3, index="exact")
    >>> cfg.k, cfg.delta_1, cfg.descriptor.dim, cfg.tuning.ef_search
    (3, 0.98, 2304, 256)
    >>> MemoryConfig.from_dict(cfg.to_dict()) == cfg
    True

    The index / storage tuning lives in ``tuning`` (:class:`IndexConfig`). The 0.1 flat keywords
    (``MemoryConfig(ef_search=128)``) and attributes (``cfg.ef_search``) still work with a
    ``DeprecationWarning`` and are removed in 0.3 (D-26.10).
    """

    descriptor: DescriptorConfig = field(default_factory=DescriptorConfig)
    """Crop and descriptor settings, shared by entries and queries (docs/method.md §2.1, §2.2)."""
    k: int = 5
    """Neighbours K voting in the gate: paper §IV ("Object Memory retrieves K = 5 neighbors")."""
    delta_1: float = 0.98
    """Top-1 acceptance threshold of the gate (docs/method.md §2.4; the paper gives no value): the
    Youden-optimal cut between real cars and false positives, floored (docs/decisions.md D10)."""
    delta_n: float = 0.95
    """Minimum similarity of a voting neighbour (docs/method.md §2.4): the 5 % quantile of the K-th
    leave-one-out neighbour's similarity, floored (docs/decisions.md D10)."""
    index: str = "hnsw_pca"
    """Candidate search: ``"hnsw_pca"`` (HNSW on a ``tuning.pca_dim`` projection, then the exact
    re-rank), ``"hnsw"`` (HNSW on the full descriptors) or ``"exact"`` (brute force) (D12)."""
    storage: str = "exact"
    """What the memory keeps: ``"exact"`` — float32 descriptors and points, the gate is the
    paper's exact cosine; ``"compact"`` — ``tuning.code_dim`` PCA codes and int16 xyz / float16
    feature points, candidates re-ranked on the codes (docs/decisions.md D-15.1, D-15.2)."""
    num_threads: int = 2
    """Threads for index build and query (the default suits the 2-core machines the defaults were
    measured on). With more than one build thread the graph can depend on scheduling;
    ``num_threads=1`` builds bit-reproducibly. Query-time."""
    tuning: IndexConfig = field(default_factory=IndexConfig)
    """Index and storage tuning (:class:`IndexConfig`)."""

    def __post_init__(self) -> None:
        if not isinstance(self.descriptor, DescriptorConfig):
            raise TypeError(f"config.descriptor: expected a DescriptorConfig, got {type(self.descriptor).__name__}")
        if not isinstance(self.tuning, IndexConfig):
            raise TypeError(f"config.tuning: expected an IndexConfig, got {type(self.tuning).__name__}")
        for name, lo in (("k", 1), ("num_threads", 1)):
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
        if not isinstance(self.storage, str) or self.storage not in _STORAGE:
            raise ValueError(f"config.storage: expected one of {_STORAGE}, got {self.storage!r}")
        t = self.tuning
        if self.storage == "compact" and t.code_dim > self.descriptor.dim:
            raise ValueError(f"config.tuning.code_dim: expected <= descriptor dim {self.descriptor.dim}, got {t.code_dim}")
        if self.index == "hnsw_pca" and t.pca_dim >= self.descriptor.dim:
            raise ValueError(f"config.tuning.pca_dim: expected < descriptor dim {self.descriptor.dim}, got {t.pca_dim}")

    def __getattr__(self, name: str) -> Any:
        # only reached for names the instance lacks: the 0.1 flat spelling of a tuning field
        if name in _TUNING:
            warnings.warn(f"MemoryConfig.{name} is deprecated and removed in 0.3; read "
                          f"MemoryConfig.tuning.{name}", DeprecationWarning, stacklevel=2)
            return getattr(self.tuning, name)
        raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")

    def to_dict(self) -> dict:
        """Plain JSON-able dict, inverse of :meth:`from_dict`: the descriptor config nested, the
        tuning fields flat beside the others — the 0.1 layout, which saved manifests hold and
        :func:`~simfuse.repair.memory_fingerprint` hashes, so stores written by 0.1 keep their ids
        (D-26.10)."""
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name != "tuning"}
        d["descriptor"] = self.descriptor.to_dict()
        d.update(dataclasses.asdict(self.tuning))
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "MemoryConfig":
        """Config from :meth:`to_dict` output (missing fields take the defaults); unknown fields are
        an error."""
        if not isinstance(d, Mapping):
            raise TypeError(f"d: expected a mapping, got {type(d).__name__}")
        names = {f.name for f in dataclasses.fields(cls) if f.name != "tuning"} | set(_TUNING)
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"d: unknown MemoryConfig fields {unknown}; expected a subset of {sorted(names)}")
        kw = {k: v for k, v in d.items() if k not in _TUNING}
        if "descriptor" in kw:
            kw["descriptor"] = DescriptorConfig.from_dict(kw["descriptor"])
        return cls(**kw, tuning=IndexConfig(**{k: v for k, v in d.items() if k in _TUNING}))


_dataclass_init = MemoryConfig.__init__


@functools.wraps(_dataclass_init)
def _init_accepting_flat_tuning(self: MemoryConfig, *args: Any, **kwargs: Any) -> None:
    flat = {name: kwargs.pop(name) for name in _TUNING if name in kwargs}
    if flat:
        spelled = ", ".join(f"{n}=..." for n in flat)
        warnings.warn(f"MemoryConfig({spelled}) is deprecated and removed in 0.3; write "
                      f"MemoryConfig(tuning=IndexConfig({spelled}))", DeprecationWarning, stacklevel=2)
        given = kwargs.get("tuning", args[7] if len(args) > 7 else IndexConfig())
        if not isinstance(given, IndexConfig):
            raise TypeError(f"config.tuning: expected an IndexConfig, got {type(given).__name__}")
        tuning = dataclasses.replace(given, **flat)
        if len(args) > 7:
            args = args[:7] + (tuning,) + args[8:]
        else:
            kwargs["tuning"] = tuning
    _dataclass_init(self, *args, **kwargs)


MemoryConfig.__init__ = _init_accepting_flat_tuning


def replace_flat(config: MemoryConfig, changes: Mapping[str, Any]) -> MemoryConfig:
    """``config`` with ``changes`` given by their flat :meth:`~MemoryConfig.to_dict` names (a tuning
    field or a top-level one), without the deprecation warning (the store's and
    :meth:`ObjectMemory.with_config`'s spelling).

    >>> replace_flat(MemoryConfig(), {"ef_search": 64, "k": 3}).tuning.ef_search
    64
    """
    return MemoryConfig.from_dict(dict(config.to_dict(), **changes))


class SourceInstance(NamedTuple):
    """One labelled source object (docs/method.md §2.3).

    >>> import numpy as np
    >>> inst = SourceInstance(np.zeros((5, 4), np.float32), np.array([10.0, 0, 0, 4, 2, 1.5, 0]), 1,
    ...                       np.zeros(3), "000001", 0)
    >>> inst.points.shape, inst.label, inst.context is None
    ((5, 4), 1, True)
    """

    points: Any
    """(P, 3+C) float32 — all points inside the source box, source sensor frame, then C features."""
    box: Any
    """(7,) float — the source GT box ``[x, y, z, dx, dy, dz, yaw]`` (docs/method.md §1)."""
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
    box grown by ``sparse_margin``. Only a sparse crop (docs/method.md §2.1 step 2) looks past the box; with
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
