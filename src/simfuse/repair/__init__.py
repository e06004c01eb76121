"""Repair of target scans at a pseudo-label refresh (docs/method.md §2.4 + §3, Eq. 6).

- :func:`repair_scan` / :func:`apply_edit` / :class:`ScanEdit` — one scan (``_scan``).
- :func:`scan_stamp` / :func:`check_scan` — what scan an edit was made on (``_stamp``).
- :class:`ClearReplacement` — the optional clearing inside replacement boxes (``_clear``).
- :mod:`simfuse.repair.frames` — :func:`repair_frames`, a whole refresh batched over frames.
- :mod:`simfuse.repair.edit_store` — :class:`EditStore`, the on-disk record of a refresh's edits.
- :mod:`simfuse.repair.distributed` — :func:`repair_frames_distributed`, the same over
  ``torch.distributed`` ranks.
"""

from ._clear import ClearReplacement, clear_mask, clear_mask_naive, clear_regions
from ._scan import RepairConfig, RepairedScan, ScanEdit, adapt_features, apply_edit, empty_edit, repair_scan
from .distributed import DistributedRepairError, dist_info, repair_frames_distributed
from ._stamp import STAMP_ROWS, ScanCountWarning, ScanMismatchError, ScanStamp, check_scan, scan_stamp
from .edit_store import EditStore, EditStoreError, ProvenanceWarning, memory_fingerprint
from .frames import Frame, FramesRepair, RepairedLabels, repair_frames

__all__ = [
    # one scan
    "RepairConfig",
    "ScanEdit",
    "RepairedScan",
    "repair_scan",
    "apply_edit",
    "empty_edit",
    "adapt_features",
    "ClearReplacement",
    "clear_regions",
    "clear_mask",
    "clear_mask_naive",
    # what scan an edit was made on (docs/decisions.md D-23.1)
    "STAMP_ROWS",
    "ScanStamp",
    "scan_stamp",
    "check_scan",
    "ScanMismatchError",
    "ScanCountWarning",
    # a whole refresh
    "Frame",
    "RepairedLabels",
    "FramesRepair",
    "repair_frames",
    "repair_frames_distributed",
    "dist_info",
    "DistributedRepairError",
    "EditStore",
    "EditStoreError",
    "ProvenanceWarning",
    "memory_fingerprint",
]
