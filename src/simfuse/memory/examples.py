"""A tiny, seeded Object Memory for docstring examples and quick experiments (D-27.1): one car
box of 50 points, a 48-dimensional descriptor and the brute-force index, built in well under a
second. The examples of :mod:`simfuse.repair` and :mod:`simfuse.integrations` start from it, so
the set-up is written once and every example stays copy-and-paste runnable.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from ..descriptor import DescriptorConfig

__all__ = ["TinyMemory", "tiny_memory"]


class TinyMemory(NamedTuple):
    """What :func:`tiny_memory` returns.

    >>> memory, box, points = tiny_memory()
    >>> len(memory), box.tolist(), points.shape
    (1, [10.0, 0.0, 0.0, 4.0, 2.0, 1.5, 0.0], (50, 3))
    """

    memory: "ObjectMemory"  # noqa: F821  (imported lazily: memory/__init__ imports this package)
    """An :class:`~simfuse.memory.ObjectMemory` of one entry (class 1, frame ``"src"``, origin 0)."""
    box: np.ndarray
    """(7,) float64 — the entry's box ``[x, y, z, dx, dy, dz, yaw]`` in metres / radians (docs/method.md §1)."""
    points: np.ndarray
    """(50, 3) float32 — xyz in metres, uniform inside ``box`` (seed 0)."""


def tiny_memory() -> TinyMemory:
    """One 4 x 2 x 1.5 m car at (10, 0, 0) in a memory with a tiny descriptor
    (``DescriptorConfig(n_points=16, embed_dim=12, n_stages=2, k=4)``, 48 dims) and
    ``index="exact"``; every other setting is the library default. Deterministic.

    >>> memory, box, points = tiny_memory()
    >>> memory.config.descriptor.dim, memory.config.index
    (48, 'exact')
    >>> memory.query(points, box[None]).accepted.tolist()  # the same object seen again
    [True]
    """
    from . import MemoryConfig, ObjectMemory, SourceInstance

    tiny = DescriptorConfig(n_points=16, embed_dim=12, n_stages=2, k=4)
    box = np.array([10.0, 0, 0, 4, 2, 1.5, 0])
    points = (np.random.default_rng(0).uniform(-0.5, 0.5, (50, 3)) * box[3:6] + box[:3]).astype(np.float32)
    memory = ObjectMemory.build([SourceInstance(points, box, 1, np.zeros(3), "src", 0)],
                                MemoryConfig(descriptor=tiny, index="exact"), progress=False)
    return TinyMemory(memory, box, points)
