"""The approximate candidate index of an Object Memory (private; docs/method.md §2.4, docs/decisions.md
D12 and D-15.5): :class:`HnswIndex`, HNSW graphs over round-robin shards of the entries
(:func:`shard_count`, :func:`shard_rows`). Re-exported by :mod:`simfuse.memory._retrieval`, the
step of the query it serves."""

from __future__ import annotations

import os

import numpy as np

__all__ = ["HnswIndex", "shard_count", "shard_rows"]

_HNSW_SPACES = ("l2_mips", "ip")
_HNSWLIB_SPACE = {"l2_mips": "l2", "ip": "ip"}


def shard_count(n: int, shard_size: int) -> int:
    """HNSW shards for ``n`` entries: ``ceil(n / shard_size)``, at least 1 (docs/decisions.md D-15.5)."""
    return max(1, -(-int(n) // int(shard_size)))


def shard_rows(n: int, shards: int, s: int) -> np.ndarray:
    """Entries of shard ``s`` of ``shards``: every ``shards``-th row from ``s`` (round robin, so each
    shard samples the whole memory and shards stay within one entry of the same size)."""
    return np.arange(s, int(n), int(shards), dtype=np.int64)


class HnswIndex:
    """HNSW over one or more shards, each a ``hnswlib.Index`` holding the rows :func:`shard_rows`
    gives it under their memory indices, ranking by inner product.

    ``space``: ``"l2_mips"`` (default since D-15.5) — maximum inner product search as exact
    Euclidean nearest neighbours: entry ``x`` is stored as ``[x, sqrt(phi^2 - |x|^2)]`` with ``phi``
    the largest entry norm, a query as ``[q, 0]``, so ``|q' - x'|^2 = |q|^2 + phi^2 - 2 q.x`` ranks
    by ``q.x`` and the graph lives in a metric space; ``"ip"`` — hnswlib's ``1 - dot`` (not a
    metric for projected vectors whose norms differ), the layout of memories written before.
    A query searches every shard with the same ``ef`` and merges their answers by distance.
    Measured at 351k entries (10,000 drone queries, D-15.5): one ``"ip"`` graph (M 12) missed the
    exact top-1 of 1.2 % of queries at ``ef = 192``, four ``"l2_mips"`` shards (M 16) at ``ef = 256``
    0.08 %.
    hnswlib needs ``ef >= k`` and does not store ``ef`` in its file, so the caller keeps it.
    """

    def __init__(self, shards, dim: int, *, space: str = "ip", phi: float = 1.0) -> None:
        if space not in _HNSW_SPACES:
            raise ValueError(f"space: expected one of {_HNSW_SPACES}, got {space!r}")
        self._shards = list(shards)
        self.dim = int(dim)
        self.space = space
        self.phi = float(phi)

    def _stored(self, x: np.ndarray) -> np.ndarray:
        """Entry vectors as the graph holds them: float32, augmented for ``"l2_mips"``."""
        x = np.asarray(x, dtype=np.float32)
        if self.space == "ip":
            return np.ascontiguousarray(x)
        sq = np.maximum(self.phi ** 2 - np.einsum("ij,ij->i", x, x, dtype=np.float64), 0.0)
        return np.ascontiguousarray(np.concatenate([x, np.sqrt(sq).astype(np.float32)[:, None]], axis=1))

    def _queried(self, x: np.ndarray) -> np.ndarray:
        x = np.asarray(x, dtype=np.float32)
        if self.space == "ip":
            return np.ascontiguousarray(x)
        return np.ascontiguousarray(np.concatenate([x, np.zeros((x.shape[0], 1), np.float32)], axis=1))

    @property
    def n_shards(self) -> int:
        return len(self._shards)

    @classmethod
    def build(cls, vectors: np.ndarray, *, m: int, ef_construction: int, seed: int, num_threads: int,
              shard_size: int, space: str = "l2_mips", progress=None) -> "HnswIndex":
        import hnswlib

        n, dim = vectors.shape
        phi = 1.0
        if space == "l2_mips" and n:  # float64 norms: phi must bound every stored norm
            phi = float(np.sqrt(max(np.einsum("ij,ij->i", vectors[s:s + 16384], vectors[s:s + 16384],
                                              dtype=np.float64).max() for s in range(0, n, 16384))))
        out = cls([], dim, space=space, phi=phi)
        n_shards = shard_count(n, shard_size)
        for s in range(n_shards):
            rows = shard_rows(n, n_shards, s)
            index = hnswlib.Index(space=_HNSWLIB_SPACE[space], dim=int(dim) + (space == "l2_mips"))
            index.init_index(max_elements=max(rows.size, 1), M=int(m), ef_construction=int(ef_construction),
                             random_seed=int(seed))
            index.set_num_threads(int(num_threads))
            step = 8192
            for a in range(0, rows.size, step):
                r = rows[a:a + step]
                index.add_items(out._stored(vectors[r]), r)
                if progress is not None:
                    progress.update(r.size)
            out._shards.append(index)
        return out

    def __len__(self) -> int:
        return int(sum(s.get_current_count() for s in self._shards))

    def knn(self, x: np.ndarray, k: int, *, ef: int, num_threads: int) -> np.ndarray:
        """``(Q, k) int64`` entry indices (nearest first by the index's own, approximate score;
        equal scores in shard order)."""
        x = self._queried(x)
        labels, dists = [], []
        for index in self._shards:
            kk = min(int(k), int(index.get_current_count()))
            index.set_ef(max(int(ef), kk))
            lab, dist = index.knn_query(x, k=kk, num_threads=int(num_threads))
            labels.append(lab)
            dists.append(dist)
        if len(self._shards) == 1:
            return labels[0].astype(np.int64)
        lab, dist = np.concatenate(labels, axis=1), np.concatenate(dists, axis=1)
        order = np.argsort(dist, axis=1, kind="stable")[:, :int(k)]
        return np.take_along_axis(lab, order, axis=1).astype(np.int64)

    def file_names(self, base: str) -> list:
        """File names of the shards: ``base`` for the first (the single-graph layout), then
        ``base`` with ``.1``, ``.2``, ... before its suffix."""
        stem, dot, ext = base.rpartition(".")
        if not dot:
            stem, ext = base, ""
        return [base] + [f"{stem}.{s}{dot}{ext}" for s in range(1, len(self._shards))]

    def save(self, directory: str, base: str) -> list:
        """Write every shard into ``directory``; returns the file names (:meth:`file_names`)."""
        names = self.file_names(base)
        for index, name in zip(self._shards, names):
            index.save_index(os.path.join(os.fspath(directory), name))
        return names

    @classmethod
    def load(cls, paths, *, dim: int, n: int, space: str = "ip", phi: float = 1.0) -> "HnswIndex":
        """Shards from ``paths`` (one per shard, in shard order) for a memory of ``n`` entries;
        ``space`` and ``phi`` as they were built (the manifest keeps them)."""
        import hnswlib

        if isinstance(paths, (str, os.PathLike)):
            paths = [paths]
        out = cls([], dim, space=space, phi=phi)
        for s, path in enumerate(paths):
            want = shard_rows(n, len(paths), s).size
            index = hnswlib.Index(space=_HNSWLIB_SPACE[space], dim=int(dim) + (space == "l2_mips"))
            index.load_index(os.fspath(path), max_elements=max(want, 1))
            if index.get_current_count() != want:
                raise ValueError(f"{os.fspath(path)}: index shard {s} of {len(paths)} holds "
                                 f"{index.get_current_count()} entries, the manifest implies {want}")
            out._shards.append(index)
        return out


# ------------------------------------------------------------------------------------ brute force
