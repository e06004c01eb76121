"""Encoding and cropping of :mod:`simfuse.descriptor` (private; re-exported there): :func:`encode`,
:func:`encode_naive`, :func:`encode_crops`, :func:`encode_crops_packed` and their result
:class:`EncodedCrops` (docs/method.md §2.1, §2.2)."""

from __future__ import annotations

from typing import Any, NamedTuple, Sequence, Tuple

import numpy as np

from ._config import BACKENDS, DescriptorConfig
from .._validation import check_array, check_boxes, check_int, check_points, is_torch_tensor, to_numpy

__all__ = ["EncodedCrops", "encode", "encode_naive", "encode_crops", "encode_crops_packed"]


class EncodedCrops(NamedTuple):
    """Result of :func:`encode_crops` / :func:`encode_crops_packed` for M boxes.

    >>> import numpy as np
    >>> r = EncodedCrops(np.zeros((2, 48), np.float32), np.array([True, False]), np.array([20, 0]))
    >>> r.descriptors.shape, r.valid.tolist(), r.n_points.tolist()
    ((2, 48), [True, False], [20, 0])
    """

    descriptors: Any
    """(M, D) float32 — unit descriptors; rows of invalid crops are zeros."""
    valid: Any
    """(M,) bool — False for an empty crop, which cannot be encoded (docs/method.md §2.1 step 4)."""
    n_points: Any
    """(M,) int64 — points in the crop actually used (after the sparse enlargement)."""


# --------------------------------------------------------------------------------------------
# encode


def _check_config(config: Any) -> DescriptorConfig:
    if not isinstance(config, DescriptorConfig):
        raise TypeError(f"config: expected a DescriptorConfig, got {type(config).__name__}")
    return config


def _check_objects(points: Any, config: DescriptorConfig) -> np.ndarray:
    """``points: (B, n_points, 3)`` -> validated float32 C-contiguous copy."""
    arr, _ = to_numpy(points, "points")
    if arr.dtype == object or not (np.issubdtype(arr.dtype, np.number) or arr.dtype == np.bool_):
        raise TypeError(f"points: expected a numeric array, got dtype {arr.dtype}")
    _check_object_shape(tuple(arr.shape), config)
    return check_array(arr, "points", shape=(None, config.n_points, 3), dtype=np.float32)


def _check_object_shape(shape: tuple, config: DescriptorConfig) -> None:
    if len(shape) != 3 or shape[1] != config.n_points or shape[2] != 3:
        hint = " (one object? use points[None])" if len(shape) == 2 else ""
        raise ValueError(f"points: expected shape (B, n_points={config.n_points}, 3) of centred point sets, "
                         f"got {tuple(shape)}{hint}")


def _encode_numba(pts: np.ndarray, config: DescriptorConfig) -> np.ndarray:
    from ._kernels import _encode_batch, dim_table

    out = np.zeros((pts.shape[0], config.dim), dtype=np.float32)
    if pts.shape[0]:
        table = dim_table(config.embed_dim, config.n_stages, config.alpha)
        _encode_batch(pts, config.embed_dim, config.n_stages, config.k, np.float32(config.beta), table, out)
    return out


def _encode_torch_tensor(x: Any, config: DescriptorConfig, chunk: Any = None) -> Any:
    from ._torch import default_chunk, encode_torch

    chunk = default_chunk(x.device) if chunk is None else check_int(chunk, "chunk", minimum=1)
    return encode_torch(x, config.embed_dim, config.n_stages, config.k, config.alpha, config.beta, chunk)


def _check_torch_points(points: Any, config: DescriptorConfig) -> Any:
    import torch

    _check_object_shape(tuple(points.shape), config)
    if points.dtype.is_complex or points.dtype == torch.bool:
        raise TypeError(f"points: expected a real numeric tensor, got dtype {points.dtype}")
    x = points.detach().to(torch.float32).contiguous()
    if x.numel() and not bool(torch.isfinite(x).all()):
        bad = int((~torch.isfinite(x)).sum())
        raise ValueError(f"points: expected finite values, got {bad} NaN/inf entries")
    return x


def encode(points: Any, *, config: DescriptorConfig = DescriptorConfig(), backend: str = "auto",
           _chunk: Any = None) -> Any:
    """Descriptors of B already-centred point sets (docs/method.md §2.2).

    points: (B, n_points, 3) float — each object's xyz in metres, centred (docs/method.md §2.1 step 3);
      numpy array or torch tensor.
    config: :class:`DescriptorConfig` (``n_points``, ``embed_dim``, ``n_stages``, ``k``, ``alpha``,
      ``beta`` are used).
    backend: ``"auto"`` (numba for numpy and CPU tensors, the faster on a CPU
      (benchmarks/bench_descriptor.py); torch for tensors on other devices), ``"numba"``
      (fused CPU kernel) or ``"torch"`` (chunked torch, on the tensor's device; numpy input runs it
      on the CPU).
    _chunk: private — objects per torch chunk (default 32 on CPU, 256 on CUDA), for tests.
    Returns (B, D) float32, unit rows (D = ``config.dim``): numpy for numpy input, a tensor on the
    input's device for torch input. A row never depends on the other rows.

    >>> import numpy as np
    >>> cfg = DescriptorConfig(n_points=16, embed_dim=12, n_stages=2, k=4)  # tiny; the default D is 2,304
    >>> pts = np.random.default_rng(0).normal(size=(2, 16, 3)).astype(np.float32)
    >>> d = encode(pts, config=cfg)
    >>> d.shape, d.dtype, np.allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-5)
    ((2, 48), dtype('float32'), True)
    >>> bool(np.array_equal(encode(pts[1:], config=cfg)[0], d[1]))  # rows do not depend on batch-mates
    True
    """
    config = _check_config(config)
    if backend not in BACKENDS:
        raise ValueError(f"backend: expected one of {BACKENDS}, got {backend!r}")
    if is_torch_tensor(points):
        on_cpu = points.device.type == "cpu"
        if backend == "torch" or (backend == "auto" and not on_cpu):
            return _encode_torch_tensor(_check_torch_points(points, config), config, _chunk)
    _, restore = to_numpy(points, "points")
    pts = _check_objects(points, config)
    if backend == "torch":
        import torch

        return _encode_torch_tensor(torch.from_numpy(pts), config, _chunk).numpy()
    return restore(_encode_numba(pts, config))


def encode_naive(points: Any, config: DescriptorConfig = DescriptorConfig(), *, dtype: Any = np.float32) -> Any:
    """The literal reference of :func:`encode`: plain numpy, one object at a time, docs/method.md §2.2
    word by word (see :mod:`simfuse.descriptor._naive` for its arithmetic). Slow (it materialises
    every (G, K, 2C) tensor); for tests and benchmarks.

    points: (B, n_points, 3) float — centred point sets (numpy or torch).
    dtype: ``np.float32`` (the spec) or ``np.float64`` (every step in float64, for error studies).
    Returns (B, D) float32 unit rows (torch in -> torch out on the same device).

    >>> import numpy as np
    >>> cfg = DescriptorConfig(n_points=16, embed_dim=12, n_stages=2, k=4)
    >>> pts = np.random.default_rng(0).normal(size=(2, 16, 3)).astype(np.float32)
    >>> bool(np.allclose(encode_naive(pts, cfg), encode(pts, config=cfg), atol=1e-4))
    True
    """
    from ._naive import encode_one_naive

    config = _check_config(config)
    if dtype not in (np.float32, np.float64):
        raise ValueError(f"dtype: expected np.float32 or np.float64, got {dtype!r}")
    _, restore = to_numpy(points, "points")
    pts = _check_objects(points, config)
    out = np.zeros((pts.shape[0], config.dim), dtype=np.float32)
    for b in range(pts.shape[0]):
        out[b] = encode_one_naive(pts[b], config.embed_dim, config.n_stages, config.k, config.alpha,
                                  config.beta, dtype)
    return restore(out)


# --------------------------------------------------------------------------------------------
# crops


def _check_origin(origin: Any, m: int, per_box: bool) -> np.ndarray:
    """``origin`` (3,) — or (M, 3) when ``per_box`` — -> (M, 3) float64; zeros for None."""
    if origin is None:
        return np.zeros((m, 3))
    arr, _ = to_numpy(origin, "origin")
    if per_box and np.ndim(arr) == 2:
        return check_array(arr, "origin", shape=(m, 3))
    return np.tile(check_array(arr, "origin", shape=(3,)), (m, 1))


def _encode_selected(pts: np.ndarray, rows: np.ndarray, counts: np.ndarray, boxes: np.ndarray,
                     origins: np.ndarray, config: DescriptorConfig, device: Any) -> EncodedCrops:
    """Crops given as ``pts[i]`` belonging to box ``rows[i]`` (grouped by box, scan order within a
    box; ``counts`` per box): centre, rotate ("ray"), resample, encode."""
    from ..sampling import fixed_size_indices

    m = boxes.shape[0]
    local = pts[:, :3].astype(np.float64) - boxes[rows, :3]
    if config.frame == "ray":
        rel = boxes[:, :3] - origins
        az = np.arctan2(rel[:, 1], rel[:, 0])[rows]
        c, s = np.cos(az), np.sin(az)
        lx = local[:, 0] * c + local[:, 1] * s
        ly = local[:, 1] * c - local[:, 0] * s
        local[:, 0] = lx
        local[:, 1] = ly
    local = local.astype(np.float32)
    offsets = np.zeros(m + 1, dtype=np.int64)
    np.cumsum(counts, out=offsets[1:])
    valid = counts > 0
    desc = np.zeros((m, config.dim), dtype=np.float32)
    if np.any(valid):
        idx = fixed_size_indices(local, offsets, config.n_points)[valid]  # (M', n_points) local
        objs = local[offsets[:-1][valid, None] + idx]  # (M', n_points, 3)
        if device is not None and device.type != "cpu":
            import torch

            desc_v = encode(torch.from_numpy(objs).to(device), config=config).cpu().numpy()
        else:
            desc_v = _encode_numba(objs, config)
        desc[valid] = desc_v
    return EncodedCrops(desc, valid, counts.astype(np.int64))


def _restore_crops(res: EncodedCrops, restore: Any) -> EncodedCrops:
    return EncodedCrops(restore(res.descriptors), restore(res.valid), restore(res.n_points))


def _device_of(points: Any) -> Any:
    return points.device if is_torch_tensor(points) else None


def encode_crops(points: Any, boxes: Any, *, origin: Any = None,
                 config: DescriptorConfig = DescriptorConfig()) -> EncodedCrops:
    """Crop and encode every box of one scan (docs/method.md §2.1 then §2.2), all boxes at once.

    points: (N, 3+C) float32 — the scan, xyz in metres in the sensor frame, then C feature columns
      (ignored). Coordinates are rounded to float32 first (docs/method.md §1).
    boxes: (M, 7) float — ``[x, y, z, dx, dy, dz, yaw]``, docs/method.md §1.
    origin: (3,) float — sensor position (only the "ray" frame uses it); default zeros.
    config: :class:`DescriptorConfig`.
    Per box: the points inside it (closed in-box test, :func:`simfuse.boxes.points_in_boxes_mask`,
    one call for the boxes and their enlarged versions);
    fewer than ``config.sparse_threshold``: the points inside the box enlarged by
    ``config.sparse_margin`` instead; xyz minus the box centre (and rotated for ``frame="ray"``);
    resampled to ``config.n_points`` (:func:`simfuse.sampling.fixed_size_indices`, FPS starting at
    the crop's first point in scan order); encoded. Returns :class:`EncodedCrops` (numpy, or
    tensors on the points' device for torch input; CUDA points are encoded on the GPU).

    >>> import numpy as np
    >>> cfg = DescriptorConfig(n_points=16, embed_dim=12, n_stages=2, k=4, sparse_threshold=4)
    >>> xyz = np.random.default_rng(0).uniform(-0.9, 0.9, size=(40, 3))
    >>> scan = np.hstack([xyz, np.zeros((40, 1))]).astype(np.float32)  # xyz + intensity
    >>> boxes = np.array([[0, 0, 0, 2, 2, 2, 0], [9, 9, 0, 1, 1, 1, 0]], dtype=np.float64)
    >>> r = encode_crops(scan, boxes, config=cfg)
    >>> r.descriptors.shape, r.valid.tolist(), r.n_points.tolist()  # the second box is empty
    ((2, 48), [True, False], [40, 0])
    """
    config = _check_config(config)
    _, restore = to_numpy(points, "points")
    pts = check_points(points, "points")
    bx = check_boxes(boxes, "boxes")
    origins = _check_origin(origin, bx.shape[0], per_box=False)
    res = _encode_selected(*_crop_selection(pts, bx, config), bx, origins, config, _device_of(points))
    return _restore_crops(res, restore)


def _crop_selection(pts: np.ndarray, bx: np.ndarray, config: DescriptorConfig):
    """The crops of :func:`encode_crops` on a validated scan: ``(points (S, 3+C), rows (S,),
    counts (M,))`` as :func:`_encode_selected` takes them."""
    from ..boxes import _points_in_boxes_mask_checked, enlarge_boxes

    m = bx.shape[0]
    # one scan for the boxes and their enlarged versions: (2M, N); the scan is validated already
    both = _points_in_boxes_mask_checked(pts, np.concatenate([bx, enlarge_boxes(bx, config.sparse_margin)]))
    sparse = both[:m].sum(axis=1) < config.sparse_threshold
    mask = np.where(sparse[:, None], both[m:], both[:m])  # (M, N)
    hit = np.flatnonzero(mask.any(axis=0))  # points in some crop (few)
    rows, cols = np.nonzero(mask[:, hit])  # grouped by box, scan order within each box
    counts = np.bincount(rows, minlength=m)
    return pts[hit[cols]], rows, counts


def _encode_scans(scans: Sequence[Tuple[np.ndarray, np.ndarray, np.ndarray]], config: DescriptorConfig) -> EncodedCrops:
    """:func:`encode_crops` of several validated scans ``(points, boxes (M_s, 7), origin (3,))``
    in one resampling and one encoder call (a row never depends on the other rows, so each row
    is the one :func:`encode_crops` gives for its scan); rows in scan order, then box order.
    numpy only (:func:`simfuse.repair_frames`' chunks)."""
    parts, rows, counts, boxes, origins, base = [], [], [], [], [], 0
    for pts, bx, org in scans:
        sel, r, c = _crop_selection(pts, bx, config)
        parts.append(sel[:, :3])
        rows.append(r + base)
        counts.append(c)
        boxes.append(bx)
        origins.append(np.tile(np.asarray(org, np.float64), (bx.shape[0], 1)))
        base += bx.shape[0]
    if not scans:
        return EncodedCrops(np.zeros((0, config.dim), np.float32), np.zeros(0, bool), np.zeros(0, np.int64))
    return _encode_selected(np.concatenate(parts), np.concatenate(rows).astype(np.int64),
                            np.concatenate(counts), np.concatenate(boxes), np.concatenate(origins), config, None)


def _in_own_box(xyz: np.ndarray, seg: np.ndarray, boxes: np.ndarray, margin: float) -> np.ndarray:
    """Point i inside box ``seg[i]`` grown by ``margin``: the in-box test of
    :func:`simfuse.boxes.points_in_boxes_mask` (same float64 operations in the same order, so the
    same answer on boundaries), paired instead of all-pairs."""
    b = boxes[seg]
    x = xyz[:, 0].astype(np.float64)
    y = xyz[:, 1].astype(np.float64)
    z = xyz[:, 2].astype(np.float64)
    cos = np.cos(b[:, 6])
    sin = np.sin(b[:, 6])
    sizes = b[:, 3:6] + 2.0 * margin if margin else b[:, 3:6]
    ddx = x - b[:, 0]
    ddy = y - b[:, 1]
    lx = ddx * cos + ddy * sin
    ly = ddy * cos - ddx * sin
    lz = z - b[:, 2]
    return (np.abs(lx) <= 0.5 * sizes[:, 0]) & (np.abs(ly) <= 0.5 * sizes[:, 1]) & (np.abs(lz) <= 0.5 * sizes[:, 2])


def encode_crops_packed(points: Any, offsets: Any, boxes: Any, *, origin: Any = None,
                        config: DescriptorConfig = DescriptorConfig()) -> EncodedCrops:
    """:func:`encode_crops` for boxes whose candidate points are stored separately (e.g. memory
    entries that keep only their in-box points).

    points: (N, 3+C) float32 — all boxes' candidate points concatenated (xyz used).
    offsets: (M+1,) int64 — box b's candidates are ``points[offsets[b]:offsets[b+1]]``.
    boxes: (M, 7) float — ``[x, y, z, dx, dy, dz, yaw]``, docs/method.md §1.
    origin: (3,) or (M, 3) float — sensor position(s) ("ray" frame only); default zeros.
    config: :class:`DescriptorConfig`.
    Box b's crop is taken from its own candidates only (in-box test, then the sparse enlargement),
    then centred, resampled and encoded as in :func:`encode_crops`. Returns :class:`EncodedCrops`.

    >>> import numpy as np
    >>> cfg = DescriptorConfig(n_points=16, embed_dim=12, n_stages=2, k=4, sparse_threshold=4)
    >>> xyz = np.random.default_rng(0).uniform(-0.9, 0.9, size=(40, 3))
    >>> scan = np.hstack([xyz, np.zeros((40, 1))]).astype(np.float32)
    >>> box = np.array([[0, 0, 0, 2, 2, 2, 0]], dtype=np.float64)
    >>> r = encode_crops_packed(scan, np.array([0, 40]), box, config=cfg)
    >>> bool(np.allclose(r.descriptors, encode_crops(scan, box, config=cfg).descriptors))
    True
    """
    from ..sampling import _check_offsets

    config = _check_config(config)
    _, restore = to_numpy(points, "points")
    pts = check_points(points, "points")
    bx = check_boxes(boxes, "boxes")
    m = bx.shape[0]
    off = _check_offsets(offsets, pts.shape[0])
    if off.shape[0] != m + 1:
        raise ValueError(f"offsets: expected shape (M+1,) = ({m + 1},) for M = {m} boxes, got {tuple(off.shape)}")
    origins = _check_origin(origin, m, per_box=True)
    seg = np.repeat(np.arange(m), np.diff(off))
    inside = _in_own_box(pts, seg, bx, 0.0)
    counts = np.bincount(seg[inside], minlength=m)
    sparse = counts < config.sparse_threshold
    if np.any(sparse):
        grown = _in_own_box(pts, seg, bx, config.sparse_margin)
        inside = np.where(sparse[seg], grown, inside)
        counts = np.bincount(seg[inside], minlength=m)
    res = _encode_selected(pts[inside], seg[inside], counts, bx, origins, config, _device_of(points))
    return _restore_crops(res, restore)
