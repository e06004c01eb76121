"""Angle wrapping (docs/method.md §1: angles in radians, differences wrapped to ``(-pi, pi]``): the one
implementation every module uses (private foundation; :func:`simfuse.simulation.wrap_angle` and
:func:`simfuse.boxes.wrap_angle` re-export it; issue 26)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

__all__ = ["wrap_angle", "wrap_angle1"]


def wrap_angle(a: Any) -> Any:
    """Wrap angles (radians) to ``(-pi, pi]`` (docs/method.md §1).

    a: array-like float — angles in radians, any shape. Returns float64 of the same shape.

    >>> import numpy as np
    >>> np.round(wrap_angle([np.pi, -np.pi, 3 * np.pi / 2, 0.5]), 6).tolist()
    [3.141593, 3.141593, -1.570796, 0.5]
    """
    a = np.asarray(a, dtype=np.float64)
    w = np.mod(a + np.pi, 2.0 * np.pi) - np.pi  # [-pi, pi)
    return np.where(w == -np.pi, np.pi, w)


def wrap_angle1(a: float) -> float:
    """``float(wrap_angle(a))`` of one angle in Python floats, for per-object scalars: the same IEEE
    operations (Python's float ``%`` is ``np.mod``: fmod, then the divisor's sign) without numpy's
    per-call overhead (tests/test_python_fast_paths.py compares the two).

    >>> wrap_angle1(-math.pi) == math.pi, round(wrap_angle1(7.0), 6)
    (True, 0.716815)
    """
    w = (float(a) + math.pi) % (2.0 * math.pi) - math.pi
    return math.pi if w == -math.pi else w
