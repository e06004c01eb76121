"""Settings of :mod:`simfuse.descriptor` (private; re-exported there): :class:`DescriptorConfig`."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Mapping

from .._validation import check_int, check_positive

__all__ = ["DescriptorConfig", "BACKENDS"]

_FRAMES = ("box_center", "ray")
#: ``encode(backend=...)`` values
BACKENDS = ("auto", "numba", "torch")


@dataclass(frozen=True)
class DescriptorConfig:
    """Descriptor and crop settings (docs/method.md §2.1, §2.2). Frozen; validated on construction.

    >>> cfg = DescriptorConfig()
    >>> cfg.n_points, cfg.dim
    (256, 2304)
    >>> DescriptorConfig(n_points=16, embed_dim=12, n_stages=2, k=4).dim
    48
    >>> DescriptorConfig.from_dict(cfg.to_dict()) == cfg
    True
    """

    n_points: int = 256
    """Points per object after resampling: docs/method.md §2.1 step 4 (paper: 256)."""
    embed_dim: int = 144
    """Raw PosE channels, a multiple of 6: docs/method.md §2.2 (gives the paper's 2,304 dims)."""
    n_stages: int = 4
    """Point-NN stages, each halving the points and doubling the channels: docs/method.md §2.2."""
    k: int = 24
    """Neighbours per centre (``min(k, n)`` are used): docs/method.md §2.2."""
    alpha: float = 1000.0
    """PosE frequency base, ``a = beta * u / alpha**(i/F)``: docs/method.md §2.2 (Point-NN default)."""
    beta: float = 100.0
    """PosE scale: docs/method.md §2.2 (Point-NN default)."""
    sparse_threshold: int = 32
    """Crops with fewer points are re-cropped from the enlarged box: docs/method.md §2.1 step 2."""
    sparse_margin: float = 0.3
    """Metres added on every side of a sparse crop's box: docs/method.md §2.1 step 2."""
    frame: str = "box_center"
    """``"box_center"`` (translate by the box centre, paper default) or ``"ray"`` (also rotate
    about z by ``-azimuth(centre - origin)``): docs/method.md §2.1 step 3."""

    def __post_init__(self) -> None:
        for name in ("n_points", "embed_dim", "n_stages", "k"):
            check_int(getattr(self, name), f"config.{name}", minimum=1)
        check_int(self.sparse_threshold, "config.sparse_threshold", minimum=0)
        for name in ("n_points", "embed_dim", "n_stages", "k", "sparse_threshold"):
            object.__setattr__(self, name, int(getattr(self, name)))
        object.__setattr__(self, "alpha", check_positive(self.alpha, "config.alpha"))
        object.__setattr__(self, "beta", check_positive(self.beta, "config.beta"))
        object.__setattr__(self, "sparse_margin",
                           check_positive(self.sparse_margin, "config.sparse_margin", allow_zero=True))
        if self.embed_dim % 6:
            raise ValueError(f"config.embed_dim: expected a multiple of 6 (PosE uses embed_dim // 6 "
                             f"frequencies for each of sin/cos of x, y, z), got {self.embed_dim}")
        step = 1 << self.n_stages
        if self.n_points % step:
            raise ValueError(f"config.n_points: expected a multiple of 2**n_stages = {step} (every stage "
                             f"halves the points), got {self.n_points}")
        if not isinstance(self.frame, str) or self.frame not in _FRAMES:
            raise ValueError(f"config.frame: expected one of {_FRAMES}, got {self.frame!r}")

    @property
    def dim(self) -> int:
        """Descriptor length D = ``embed_dim * 2**n_stages`` (2,304 by default)."""
        return self.embed_dim << self.n_stages

    def to_dict(self) -> dict:
        """Plain ``{field: value}`` (JSON-able), the inverse of :meth:`from_dict`."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "DescriptorConfig":
        """Config from :meth:`to_dict` output; missing fields take the defaults, unknown ones are
        an error (a manifest from a different simfuse must not be silently misread)."""
        if not isinstance(d, Mapping):
            raise TypeError(f"d: expected a mapping, got {type(d).__name__}")
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"d: unknown DescriptorConfig fields {unknown}; expected a subset of {sorted(names)}")
        return cls(**dict(d))
