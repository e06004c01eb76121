"""The object descriptor g: Point-NN's non-parametric encoder, 256 points -> 2,304 dims (docs/method.md §2.2),
and the crop step that feeds it (docs/method.md §2.1).

- :func:`encode` — ``(B, n_points, 3)`` centred point sets -> ``(B, D)`` float32 unit vectors.
  numpy input runs the fused numba kernel (:mod:`simfuse.descriptor._kernels`, parallel over
  objects); torch input returns a tensor on its device (CUDA tensors run the chunked torch
  implementation on the GPU, :mod:`simfuse.descriptor._torch`).
- :func:`encode_crops` / :func:`encode_crops_packed` — crop, enlarge-if-sparse, centre (and
  optionally the "ray" rotation), fixed-size resample and encode many boxes at once.
- :func:`encode_naive` — the literal numpy reference (:mod:`simfuse.descriptor._naive`).

All implementations make the same discrete choices (FPS centres, kNN sets with ties to the lowest
index: both depend only on the float32 xyz) and differ only by float32 rounding; a descriptor
never depends on its batch-mates (per-object std's, docs/method.md §2.2 step 3).
"""

from __future__ import annotations

from ._config import DescriptorConfig
from ._encode import EncodedCrops, _encode_scans, encode, encode_crops, encode_crops_packed, encode_naive

__all__ = [
    "DescriptorConfig",
    "EncodedCrops",
    "encode",
    "encode_naive",
    "encode_crops",
    "encode_crops_packed",
]
