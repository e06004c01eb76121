"""The :class:`ObjectMemory` class of :mod:`simfuse.memory` (private; re-exported there): build,
load / save, entries, query-time settings. Its queries, class names and verified-gate entry points
are the bases it inherits from (:mod:`simfuse.memory._queries`, :mod:`simfuse.memory._classes`,
:mod:`simfuse.memory._verified_api`)."""

from __future__ import annotations

from typing import Any, Dict, Iterable, Optional, Sequence, Tuple

import numpy as np

from . import _codes
from ._classes import ClassNamesMethods, check_class_names
from ._assemble import assemble, build_index
from ._build import row_blocks, unit_rows
from ._config import QUERY_FIELDS, MemoryConfig, SourceInstance, replace_flat
from ._queries import QueryMethods
from ._verified_api import VerifiedGateMethods
from .._validation import check_array, check_int
from ..descriptor import DescriptorConfig  # noqa: F401 (the class docstring's example uses it)

__all__ = ["ObjectMemory"]


def _moved(old: str, new: str) -> None:
    import warnings

    warnings.warn(f"{old} is deprecated and removed in 0.3; use {new}", DeprecationWarning, stacklevel=3)


class ObjectMemory(QueryMethods, ClassNamesMethods, VerifiedGateMethods):
    """The Object Memory of docs/method.md §2.3-§2.4. Make one with :meth:`build`, :meth:`from_descriptors`
    or :meth:`load`; it is immutable afterwards.

    Example (a tiny descriptor and brute-force index, to stay fast):
        >>> import numpy as np
        >>> cfg = MemoryConfig(descriptor=DescriptorConfig(n_points=16, embed_dim=12, n_stages=2, k=4),
        ...                    index="exact")
        >>> box = np.array([10.0, 0, 0, 4, 2, 1.5, 0])
        >>> pts = (np.random.default_rng(0).uniform(-0.5, 0.5, (50, 3)) * box[3:6] + box[:3]).astype(np.float32)
        >>> instances = [SourceInstance(pts, box, 1, np.zeros(3), f"frame{i}", 0) for i in range(3)]
        >>> memory = ObjectMemory.build(instances, config=cfg, progress=False)
        >>> len(memory), memory.config.descriptor.dim
        (3, 48)
        >>> res = memory.query(pts, box[None])  # the same object seen again: accepted, voted label 1
        >>> res.accepted.tolist(), res.label.tolist(), res.neighbours.tolist()
        ([True], [1], [[0, 1, 2, -1, -1]])
        >>> memory.instance(int(res.index[0])).frame_id
        'frame0'
    """

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        raise TypeError("ObjectMemory is made with ObjectMemory.build(...), ObjectMemory.from_descriptors(...) "
                        "or ObjectMemory.load(...)")

    # ------------------------------------------------------------------------------ construction
    @classmethod
    def _from_state(cls, config: MemoryConfig, arrays: Dict[str, np.ndarray], *, n_skipped: int,
                    n_features: int, projection: Optional[np.ndarray], index: Any, info: dict,
                    book: Optional[_codes.CodeBook] = None) -> "ObjectMemory":
        self = object.__new__(cls)
        self._config = config
        for name, arr in arrays.items():
            if isinstance(arr, np.ndarray) and arr.flags.writeable:
                arr.setflags(write=False)
        self._a = arrays
        self._n_skipped = int(n_skipped)
        self._n_features = int(n_features)
        self._projection = projection
        self._index = index
        self._book = book
        self._info = dict(info)
        self._class_names = None
        return self

    @classmethod
    def build(cls, instances: Iterable[Any], config: Optional[MemoryConfig] = None, *,
              progress: bool = True, path: Any = None, overwrite: bool = True,
              class_names: Optional[Sequence[str]] = None) -> "ObjectMemory":
        """Encode ``instances`` (an iterable of :class:`SourceInstance`) and index them.

        Entries whose crop is empty (no points) or that the encoder marks invalid are skipped and
        counted (:attr:`n_skipped`, :attr:`build_info`); bad input (NaN points, label < 1,
        non-positive box sizes, differing feature columns) raises ``ValueError`` naming the instance.
        Encodes ``config.tuning.chunk_size`` instances per call with a tqdm bar (``progress=False`` hides it).

        path: build straight into this memory directory (as :meth:`save` writes it) and return the
          memory memory-mapped from there. Descriptors and points stream to disk chunk by chunk,
          the index projection is fitted on ``config.tuning.pca_sample`` entries, so memory stays bounded
          (a nuScenes-sized memory builds in a few GB). Atomic: everything goes into a hidden
          sibling directory that replaces ``path`` only when complete; an error or an interrupt
          (Ctrl-C) removes it and leaves ``path`` as it was. ``overwrite`` as in :meth:`save`.
        class_names: ``class_names[i - 1]`` names class id ``i`` (OpenPCDet ``CLASS_NAMES`` order);
          non-empty unique strs, and every instance's label must be in ``1..len(class_names)``
          (``ValueError`` naming the instance otherwise). Recorded in the manifest (:attr:`class_names`)
          so that adapters can :meth:`check_classes` against the dataset's (D-23.10). Default None:
          no names (a loud warning at every check).
        """
        config = cls._check_config(config)
        return cls._assemble(instances, config, None, progress, path, overwrite, class_names)

    @classmethod
    def from_descriptors(cls, descriptors: Any, instances: Sequence[Any], config: Optional[MemoryConfig] = None,
                         *, progress: bool = True, path: Any = None, overwrite: bool = True,
                         class_names: Optional[Sequence[str]] = None) -> "ObjectMemory":
        """Like :meth:`build` with precomputed descriptors (e.g. encoded on a GPU).

        descriptors: (N, D) float32 — unit rows, row j for ``instances[j]``, computed with
          ``config.descriptor`` (the caller vouches for that); zero rows mark unencodable entries.
        path, overwrite, class_names: as in :meth:`build`.
        """
        config = cls._check_config(config)
        dim = config.descriptor.dim
        if (isinstance(descriptors, np.ndarray) and descriptors.dtype == np.float32 and descriptors.ndim == 2
                and descriptors.shape[1] == dim):
            z = descriptors  # no copy of a large input (rows are copied into the memory below)
            for _, block in row_blocks(z, 16384):  # plain reads: a memory map stays on disk
                if not np.all(np.isfinite(block)):
                    raise ValueError("descriptors: expected finite values, got NaN/inf entries")
                unit_rows(block, "descriptors", allow_zero=True)
        else:
            z = check_array(descriptors, "descriptors", shape=(None, dim), dtype=np.float32)
            unit_rows(z, "descriptors", allow_zero=True)
        if z.shape[0] != len(instances):
            raise ValueError(f"descriptors: expected one row per instance ({len(instances)}), got {z.shape[0]}")
        return cls._assemble(instances, config, z, progress, path, overwrite, class_names)

    @staticmethod
    def _check_config(config: Any) -> MemoryConfig:
        if config is None:
            return MemoryConfig()
        if not isinstance(config, MemoryConfig):
            raise TypeError(f"config: expected a MemoryConfig, got {type(config).__name__}")
        return config

    @classmethod
    def _assemble(cls, instances: Iterable[Any], config: MemoryConfig, given: Optional[np.ndarray],
                  progress: bool, path: Any = None, overwrite: bool = True,
                  class_names: Optional[Sequence[str]] = None) -> "ObjectMemory":
        import shutil

        from ._store import load_memory, save_memory, staging_dir

        names = None if class_names is None else check_class_names(class_names, "class_names")
        if path is None:
            return cls._assemble_into(instances, config, given, progress, None, names)
        target, tmp = staging_dir(path, overwrite=overwrite)
        try:
            memory = cls._assemble_into(instances, config, given, progress, tmp, names)
            staged = tuple(name for name, arr in memory._a.items() if isinstance(arr, np.memmap))
            save_memory(memory, None, staging=(target, tmp), staged=staged)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        return load_memory(cls, target, mmap=True, verify=False, config=None)

    @classmethod
    def _assemble_into(cls, instances: Iterable[Any], config: MemoryConfig, given: Optional[np.ndarray],
                       progress: bool, staging: Any, names: Optional[Tuple[str, ...]] = None) -> "ObjectMemory":
        a = assemble(instances, config, given, progress, staging, class_names=names)
        memory = cls._from_state(config, a.arrays, n_skipped=a.n_skipped, n_features=a.n_features,
                                 projection=a.projection, index=a.index, info=a.info, book=a.book)
        memory._class_names = names
        return memory

    _build_index = staticmethod(build_index)  # benchmarks/memory_340k_reindex.py rebuilds an index with it

    # -------------------------------------------------------------------------------- accessors
    def __len__(self) -> int:
        return int(self._a["labels"].shape[0])

    def __repr__(self) -> str:
        names = "" if self.class_names is None else f"classes={list(self.class_names)}, "
        return (f"ObjectMemory({len(self)} entries, {names}D={self.dim}, C={self._n_features} features, "
                f"index={self._config.index!r}, k={self._config.k}, delta_1={self._config.delta_1}, "
                f"delta_n={self._config.delta_n})")

    config = property(lambda self: self._config, doc="The :class:`MemoryConfig`.")
    n_skipped = property(lambda self: self._n_skipped, doc="Instances skipped at build (empty or unencodable).")
    n_features = property(lambda self: self._n_features, doc="Feature columns C of the stored points.")
    dim = property(lambda self: self._config.descriptor.dim, doc="Descriptor length D.")
    build_info = property(lambda self: dict(self._info), doc="Counts and timings of the build.")

    @property
    def descriptors(self) -> Any:
        """(N, D) float32 unit descriptors (read-only); for ``storage="compact"`` an array-like view
        that reconstructs rows from the codes on access (approximate, not unit-norm)."""
        if self._book is None:
            return self._a["descriptors"]
        return _codes.ReconstructedRows(self._a["codes_hi"], self._a["codes_lo"], self._book)
    boxes = property(lambda self: self._a["boxes"], doc="(N, 7) float64 source boxes (read-only).")
    labels = property(lambda self: self._a["labels"], doc="(N,) int64 class ids (read-only).")
    origins = property(lambda self: self._a["origins"], doc="(N, 3) float64 source origins (read-only).")
    frame_ids = property(lambda self: self._a["frame_ids"], doc="(N,) unicode source frame ids (read-only).")
    box_index = property(lambda self: self._a["box_index"], doc="(N,) int64 box index in the frame (read-only).")

    @property
    def points_per_entry(self) -> np.ndarray:
        """(N,) int64 — stored points per entry."""
        return np.diff(np.asarray(self._a["offsets"]))

    def instance(self, j: int) -> SourceInstance:
        """Entry ``j`` as a :class:`SourceInstance` (points: a read-only view, all feature columns)."""
        j = check_int(j, "j")
        if not 0 <= j < len(self):
            raise IndexError(f"j: entry index out of range [0, {len(self)}), got {j}")
        off = self._a["offsets"]
        a, b = int(off[j]), int(off[j + 1])
        if self._book is None and "points" in self._a:
            points = self._a["points"][a:b]
        else:  # compact: int16 offsets from the box centre
            points = _codes.unpack_points(self._a["points_xyz"][a:b], self._a["points_scale"][j],
                                          self._a["points_feat"][a:b], self._a["boxes"][j, :3])
            points.setflags(write=False)
        return SourceInstance(points=points,
                              box=np.array(self._a["boxes"][j]), label=int(self._a["labels"][j]),
                              origin=np.array(self._a["origins"][j]), frame_id=str(self._a["frame_ids"][j]),
                              box_index=int(self._a["box_index"][j]))

    # ------------------------------------------------------------------------------ query settings
    # queries: _queries.QueryMethods; class names (D-23.10): _classes.ClassNamesMethods;
    # verified gate (issue 11): _verified_api.VerifiedGateMethods
    def with_config(self, **changes: Any) -> "ObjectMemory":
        """The same memory (arrays shared) with new query-time settings, e.g. for a threshold sweep:
        ``k``, ``delta_1``, ``delta_n``, ``num_threads`` and the tuning's ``ef_search`` and
        ``index_candidates``, each named flat (``memory.with_config(ef_search=512)``)."""
        bad = sorted(set(changes) - set(QUERY_FIELDS))
        if bad:
            raise ValueError(f"with_config: only query-time fields {QUERY_FIELDS} can change, got {bad}")
        new = object.__new__(type(self))
        new.__dict__.update(self.__dict__)
        new._config = replace_flat(self._config, changes)
        return new

    # ------------------------------------------------------------- deprecated (removed in 0.3)
    @property
    def storage(self) -> str:
        """Deprecated (removed in 0.3): ``config.storage``."""
        _moved("ObjectMemory.storage", "ObjectMemory.config.storage")
        return self._config.storage

    def similarity_study(self, *args: Any, **kwargs: Any) -> Any:
        """Deprecated (removed in 0.3): :func:`simfuse.memory.thresholds.similarity_study`."""
        from .thresholds import similarity_study

        _moved("ObjectMemory.similarity_study(...)", "simfuse.memory.similarity_study(memory, ...)")
        return similarity_study(self, *args, **kwargs)

    def apply_gate(self, *args: Any, **kwargs: Any) -> Any:
        """Deprecated (removed in 0.3): :func:`simfuse.memory.thresholds.apply_gate`."""
        from .thresholds import apply_gate

        _moved("ObjectMemory.apply_gate(...)", "simfuse.memory.apply_gate(memory, ...)")
        return apply_gate(self, *args, **kwargs)

    # ---------------------------------------------------------------------------------- storage
    def save(self, path: Any, *, overwrite: bool = True) -> None:
        """Write the memory to directory ``path`` atomically (:mod:`simfuse.memory._store`).

        Saved back into the directory it was loaded from (whose files are still the ones loaded),
        only ``manifest.json`` is rewritten (atomically): what :meth:`with_config`,
        :meth:`calibrate` and :meth:`with_class_names` change lives there (D-23.16)."""
        from ._manifest import save_in_place
        from ._store import save_memory

        if overwrite and save_in_place(self, path):
            return
        save_memory(self, path, overwrite=overwrite)

    @classmethod
    def load(cls, path: Any, *, mmap: bool = True, verify: bool = True,
             config: Optional[MemoryConfig] = None) -> "ObjectMemory":
        """Open a memory directory written by :meth:`save`.

        mmap: memory-map the ``.npy`` files (read-only) instead of reading them into RAM.
        verify: check every file's sha256 (sizes and npy headers are always checked, the index
          file always hashed).
        config: when given, must match the stored build-time settings (else
          :class:`MemoryFormatError` naming manifest.json); its query-time fields (``k``,
          ``delta_1``, ``delta_n``, ``ef_search``, ``num_threads``) replace the stored ones.
        Raises :class:`MemoryFormatError` (a ``ValueError``) naming the offending file for a
        missing, corrupt, truncated, foreign or newer-format directory.
        """
        from ._store import load_memory

        return load_memory(cls, path, mmap=mmap, verify=verify, config=config)
