"""``np.median`` of small float64 arrays without its Python overhead (private; issue 11 "Cost").

The verified repair takes thousands of medians of a few hundred values per refresh (the surface
tolerance, the gate's in-box median, the viewpoint medians of Target Simulation); ``np.median``
spends most of its ~20 us per call in dispatch, ``mean`` and the NaN check, not in the
selection. :func:`median` performs the same steps as numpy's ``_median`` (numpy 1.22 - 2.x): the
same ``partition`` with the same ``kth`` (so the same element lands in the middle, also the sign
of a zero among ties), the same ``add.reduce`` and true division of the one or two middle values
that ``mean`` does, and the same NaN rule (NaN where the input holds one). The result is the same
bits (tests/test_median.py compares it with ``np.median``); anything but a non-empty float64
array of one or two dimensions goes to ``np.median`` itself.
"""

from __future__ import annotations

from typing import Optional, Union

import numpy as np

__all__ = ["median"]


def median(a: np.ndarray, axis: Optional[int] = None) -> Union[np.float64, np.ndarray]:
    """``np.median(a, axis=axis)``, bit for bit. a: float64 array, 1-D (``axis`` None or 0) or 2-D
    (``axis=0``: the median of every column). Other input is handed to ``np.median``.

    >>> import numpy as np
    >>> float(median(np.array([3.0, 1.0, 2.0, 10.0]))), median(np.array([[1.0, 5.0], [3.0, 4.0], [2.0, 9.0]]), axis=0)
    (2.5, array([2., 5.]))
    """
    if (not isinstance(a, np.ndarray) or a.dtype != np.float64 or a.size == 0
            or not (a.ndim == 1 and axis in (None, 0) or a.ndim == 2 and axis == 0)):
        return np.median(a, axis=axis)
    sz = a.shape[0]
    if sz % 2 == 0:
        kth = [sz // 2 - 1, sz // 2, -1]
        middle = slice(sz // 2 - 1, sz // 2 + 1)
    else:
        kth = [(sz - 1) // 2, -1]  # -1: the largest value (or a NaN, sorted last) goes to the end
        middle = slice(sz // 2, sz // 2 + 1)
    part = a.copy(order="K")  # what np.partition copies
    part.partition(kth, axis=0)
    # numpy's mean of the middle slice: add.reduce, then true division by the count
    total = np.add.reduce(part[middle], axis=0)
    count = middle.stop - middle.start
    last = part[-1]
    if a.ndim == 1:
        out = total / count  # np.float64 scalar, as mean returns for a 1-D input
        return last if np.isnan(last) else out
    out = np.true_divide(total, count, out=total, casting="unsafe")
    nan = np.isnan(last)
    if nan.any():
        np.copyto(out, last, where=nan)
    return out
