"""Input validation used at every public boundary.

Every check raises ``ValueError`` (bad shape, value, NaN/inf, non-positive size) or ``TypeError``
(not an array, wrong dtype kind) whose message names the argument, what was expected and what was
received. Every function returns a *new* array (or a read-only view nobody else owns is never
handed back): callers' arrays are never modified by simfuse.

Torch tensors are accepted where documented: :func:`to_numpy` turns one into a numpy array and
returns a function that converts a result back to a tensor on the input's device, so public
functions can be "numpy in -> numpy out, torch in -> torch out" without importing torch at
``import simfuse`` time.
"""

from __future__ import annotations

import sys
from typing import Any, Callable, Optional, Sequence, Tuple, Union

import numpy as np

__all__ = [
    "is_torch_tensor",
    "to_numpy",
    "check_array",
    "check_points",
    "check_boxes",
    "check_box",
    "check_vector",
    "check_labels",
    "check_scores",
    "check_positive",
    "check_fraction",
    "check_int",
    "make_rng",
]

Restore = Callable[[np.ndarray], Any]


def is_torch_tensor(x: Any) -> bool:
    """True when ``x`` is a ``torch.Tensor`` (checked without importing torch)."""
    torch = sys.modules.get("torch")
    return torch is not None and isinstance(x, torch.Tensor)


def _identity(a: np.ndarray) -> np.ndarray:
    return a


def to_numpy(x: Any, name: str) -> Tuple[np.ndarray, Restore]:
    """Return ``(array, restore)``: a numpy copy-free view of ``x`` and a function mapping numpy
    results back to the input's kind (a tensor on the same device for torch input)."""
    if is_torch_tensor(x):
        import torch

        device = x.device
        arr = x.detach().cpu().numpy()

        def restore(a: np.ndarray) -> Any:
            return torch.from_numpy(np.ascontiguousarray(a)).to(device)

        return arr, restore
    if isinstance(x, np.ndarray):
        return x, _identity
    if isinstance(x, (list, tuple)) or np.isscalar(x):
        try:
            return np.asarray(x), _identity
        except Exception as exc:  # ragged lists and the like
            raise TypeError(f"{name}: expected an array-like, got {type(x).__name__} ({exc})") from None
    raise TypeError(f"{name}: expected a numpy array or torch tensor, got {type(x).__name__}")


def _shape_str(shape: Sequence[Optional[int]]) -> str:
    parts = ["*" if s is None else str(s) for s in shape]
    return "(" + parts[0] + ",)" if len(parts) == 1 else "(" + ", ".join(parts) + ")"


_KINDS: dict = {}


def _dtype_kinds(dt: np.dtype) -> Tuple[bool, bool, bool]:
    """``(numeric or bool, floating, integer or bool)`` of a dtype: the ``np.issubdtype`` answers,
    looked up once per dtype (check_array runs thousands of times per refresh, on a few dtypes)."""
    kinds = _KINDS.get(dt)
    if kinds is None:
        is_bool = dt == np.bool_
        kinds = (dt != object and bool(np.issubdtype(dt, np.number) or is_bool), bool(np.issubdtype(dt, np.floating)),
                 bool(np.issubdtype(dt, np.integer) or is_bool))
        _KINDS[dt] = kinds
    return kinds


def check_array(
    x: Any,
    name: str,
    *,
    shape: Optional[Sequence[Optional[int]]] = None,
    min_last: Optional[int] = None,
    dtype: Any = np.float64,
    finite: bool = True,
    kind: str = "float",
) -> np.ndarray:
    """Validate ``x`` and return a fresh, C-contiguous array of ``dtype``.

    shape: expected shape with ``None`` for free dimensions (ndim is checked too).
    min_last: when given, the last dimension must be at least this (``shape[-1]`` is then ignored).
    kind: ``"float"`` accepts ints, bools and floats; ``"int"`` accepts integer (or integral
    float) values only.
    """
    arr, _ = to_numpy(x, name)
    numeric, floating, integer = _dtype_kinds(arr.dtype)
    if not numeric:
        raise TypeError(f"{name}: expected a numeric array, got dtype {arr.dtype}")
    if shape is not None:
        if min_last is None:
            want = _shape_str(shape)
        else:
            want = "(" + ", ".join(["*" if v is None else str(v) for v in shape[:-1]] + [f">={min_last}"]) + ")"
        if arr.ndim != len(shape):
            raise ValueError(f"{name}: expected shape {want}, got {tuple(arr.shape)}")
        for i, s in enumerate(shape):
            if min_last is not None and i == len(shape) - 1:
                if arr.shape[i] < min_last:
                    raise ValueError(f"{name}: expected shape {want}, got {tuple(arr.shape)}")
            elif s is not None and arr.shape[i] != s:
                raise ValueError(f"{name}: expected shape {want}, got {tuple(arr.shape)}")
    if kind == "int":
        if floating:
            if arr.size and (not np.all(np.isfinite(arr)) or np.any(arr != np.round(arr))):
                raise TypeError(f"{name}: expected integer values, got non-integral {arr.dtype} values")
        elif not integer:
            raise TypeError(f"{name}: expected an integer array, got dtype {arr.dtype}")
    out = np.array(arr, dtype=dtype, order="C", copy=True)
    if finite and kind == "float" and out.size and not np.isfinite(out).all():
        bad = int(np.size(out) - np.count_nonzero(np.isfinite(out)))
        raise ValueError(f"{name}: expected finite values, got {bad} NaN/inf entries")
    return out


def check_points(points: Any, name: str = "points", *, min_cols: int = 3, dtype: Any = np.float32) -> np.ndarray:
    """``points: (N, 3+C)`` -> validated float32 copy (finite; N may be 0)."""
    return check_array(points, name, shape=(None, None), min_last=min_cols, dtype=dtype)


def check_boxes(boxes: Any, name: str = "boxes", *, cols: int = 7, allow_extra: bool = False) -> np.ndarray:
    """``boxes: (M, 7)`` (``(M, >=7)`` with ``allow_extra``) -> float64 copy, finite, sizes > 0.

    Only the first ``cols`` columns are returned; a single ``(7,)`` box is *not* promoted, so a
    caller cannot silently mix up one box and a list of boxes.
    """
    arr = check_array(boxes, name, shape=(None, cols) if not allow_extra else (None, None),
                      min_last=cols if allow_extra else None)
    arr = np.ascontiguousarray(arr[:, :cols])
    if arr.shape[0] and np.any(arr[:, 3:6] <= 0):
        rows = np.nonzero(np.any(arr[:, 3:6] <= 0, axis=1))[0]
        raise ValueError(
            f"{name}: expected positive sizes dx, dy, dz (columns 3-5), got non-positive sizes in rows "
            f"{rows[:5].tolist()}{'...' if rows.size > 5 else ''} (e.g. {arr[rows[0], 3:6].tolist()})"
        )
    return arr


def check_box(box: Any, name: str = "box") -> np.ndarray:
    """``box: (7,)`` -> float64 copy, finite, sizes > 0."""
    arr = check_array(box, name, shape=(7,))
    if np.any(arr[3:6] <= 0):
        raise ValueError(f"{name}: expected positive sizes dx, dy, dz, got {arr[3:6].tolist()}")
    return arr


def check_vector(x: Any, name: str, length: int = 3) -> np.ndarray:
    """A finite ``(length,)`` float64 vector (e.g. a sensor origin)."""
    return check_array(x, name, shape=(length,))


def check_labels(labels: Any, name: str = "labels", *, n: Optional[int] = None, min_value: int = 1) -> np.ndarray:
    """``labels: (M,)`` integer class ids ``>= min_value`` -> int64 copy."""
    arr = check_array(labels, name, shape=(n,), dtype=np.int64, kind="int")
    if arr.size and arr.min() < min_value:
        raise ValueError(f"{name}: expected class labels >= {min_value}, got minimum {int(arr.min())}")
    return arr


def check_scores(scores: Any, name: str = "scores", *, n: Optional[int] = None) -> np.ndarray:
    """``scores: (M,)`` in [0, 1] -> float64 copy (NaN rejected)."""
    arr = check_array(scores, name, shape=(n,))
    if arr.size and (arr.min() < 0.0 or arr.max() > 1.0):
        raise ValueError(f"{name}: expected values in [0, 1], got range [{arr.min():.6g}, {arr.max():.6g}]")
    return arr


def check_positive(value: Any, name: str, *, allow_zero: bool = False) -> float:
    """A finite scalar ``> 0`` (``>= 0`` with ``allow_zero``)."""
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise TypeError(f"{name}: expected a number, got {type(value).__name__}")
    v = float(value)
    if not np.isfinite(v) or v < 0 or (v == 0 and not allow_zero):
        raise ValueError(f"{name}: expected a finite value {'>= 0' if allow_zero else '> 0'}, got {value!r}")
    return v


def check_fraction(value: Any, name: str) -> float:
    """A finite scalar in [0, 1]."""
    v = check_positive(value, name, allow_zero=True)
    if v > 1:
        raise ValueError(f"{name}: expected a value in [0, 1], got {value!r}")
    return v


def check_int(value: Any, name: str, *, minimum: Optional[int] = None) -> int:
    """A Python int (numpy integers accepted, bools and floats rejected)."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise TypeError(f"{name}: expected an int, got {type(value).__name__}")
    v = int(value)
    if minimum is not None and v < minimum:
        raise ValueError(f"{name}: expected an int >= {minimum}, got {v}")
    return v


def make_rng(seed: Union[None, int, np.random.Generator], name: str = "seed") -> np.random.Generator:
    """A ``numpy.random.Generator`` from an int seed or an existing generator.

    ``None`` is rejected: randomness in simfuse only ever comes from an explicit seed or rng.
    """
    if isinstance(seed, np.random.Generator):
        return seed
    if isinstance(seed, (int, np.integer)) and not isinstance(seed, bool):
        if int(seed) < 0:
            raise ValueError(f"{name}: expected a non-negative int seed, got {seed}")
        return np.random.default_rng(int(seed))
    raise TypeError(f"{name}: expected an int seed or numpy.random.Generator, got {type(seed).__name__}")
