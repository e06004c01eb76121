"""simfuse: repair target-domain pseudo labels for cross-platform LiDAR 3D object detection.

An implementation of SimFuse3D — Object Memory (gated retrieval of labeled source objects by a
non-parametric Point-NN descriptor), Target Simulation (view-aligned source geometry replacing
unreliable pseudo-object points) and CMLR (confidence-based weights for box regression). Every
convention is fixed in the project's method spec (``docs/method.md``), cited by section in the
docstrings; the box convention is documented once in :mod:`simfuse.boxes`.

The usual loop, at each pseudo-label refresh::

    memory = simfuse.ObjectMemory.build(source_instances)          # once, from source GT
    out = simfuse.repair_scan(points, boxes, labels, scores, memory)  # per target scan
    # ... train on out.points / out.boxes, weighting box regression by simfuse.cmlr_weights
"""

from . import boxes, gate, io, metrics, sampling, synthetic
from ._version import __version__
from .boxes import iou_3d, iou_bev, points_in_boxes, points_in_boxes_mask
from .cmlr import CMLRConfig, cmlr_weights, unit_weights, weighted_loss
from .repair.distributed import repair_frames_distributed
from .descriptor import DescriptorConfig, EncodedCrops, encode, encode_crops
from .repair.edit_store import EditStore, EditStoreError, memory_fingerprint
from .gate import PaperGate, VerifiedGate
from .memory import IndexConfig, MemoryConfig, MemoryFormatError, ObjectMemory, QueryResult, SourceInstance
from .repair.frames import Frame, FramesRepair, RepairedLabels, repair_frames
from .repair import RepairConfig, RepairedScan, ScanEdit, apply_edit, repair_scan
from .sampling import farthest_point_sampling, fixed_size_indices
from .simulation import SimulatedObject, SimulationConfig, simulate_target, simulation_preset

__all__ = [
    "__version__",
    # submodules
    "boxes",
    "gate",
    "io",
    "metrics",
    "sampling",
    "synthetic",
    # geometry
    "points_in_boxes",
    "points_in_boxes_mask",
    "iou_bev",
    "iou_3d",
    "farthest_point_sampling",
    "fixed_size_indices",
    # Object Memory (docs/method.md §2)
    "DescriptorConfig",
    "EncodedCrops",
    "encode",
    "encode_crops",
    "SourceInstance",
    "MemoryConfig",
    "IndexConfig",
    "ObjectMemory",
    "QueryResult",
    "MemoryFormatError",
    # the gate (docs/method.md §2.4; issue 11)
    "PaperGate",
    "VerifiedGate",
    # Target Simulation and repair (docs/method.md §3)
    "SimulationConfig",
    "SimulatedObject",
    "simulate_target",
    "simulation_preset",
    "RepairConfig",
    "RepairedScan",
    "ScanEdit",
    "repair_scan",
    "apply_edit",
    "Frame",
    "RepairedLabels",
    "FramesRepair",
    "repair_frames",
    "repair_frames_distributed",
    "EditStore",
    "EditStoreError",
    "memory_fingerprint",
    # CMLR (docs/method.md §4)
    "CMLRConfig",
    "cmlr_weights",
    "weighted_loss",
    "unit_weights",
]
