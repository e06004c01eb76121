"""The record of one scan's repair: :class:`ScanEdit`, its validation and its replay (private;
re-exported by :mod:`simfuse.repair`; docs/method.md §3 step 9, Eq. 6).

:func:`apply_edit` replays an edit on the raw scan: the points inside the cleared boxes (and
regions) go, the inserted points are appended; an edit that records its scan (``ScanEdit.scan``,
:mod:`simfuse.repair._stamp`) is checked against the scan first (docs/decisions.md D-23.1).
:func:`check_edit_arrays` validates an edit read from disk (:mod:`simfuse.repair.edit_store`).
"""

from __future__ import annotations

from typing import Any, NamedTuple, Optional

import numpy as np

from .._validation import check_array, check_boxes, check_points
from ..boxes import _points_in_boxes_checked
from ._clear import check_regions, clear_mask
from ._stamp import check_scan

__all__ = ["ScanEdit", "with_scan", "empty_edit", "apply_edit", "check_edit_arrays"]


class ScanEdit(NamedTuple):
    """What a repair did to one scan; :func:`apply_edit` replays it on the raw scan.

    E edited objects, P inserted points, C_t target feature columns.

    >>> import numpy as np
    >>> box = np.array([[10.0, 0, 0, 4, 2, 1.5, 0]])
    >>> edit = ScanEdit(np.array([0]), box, box, np.array([1]), np.array([3]),
    ...                 np.float32([[10, 0, 0, 0.5], [11, 0, 0, 0.2]]), np.array([0, 2]))
    >>> edit.n_objects, edit.points.shape
    (1, (2, 4))
    """

    rows: np.ndarray
    """(E,) int64 — rows of the replaced pseudo boxes in the frame's pseudo-label array."""
    clear_boxes: np.ndarray
    """(E, 7) float64 — the original pseudo boxes: raw points inside any of them are removed."""
    boxes: np.ndarray
    """(E, 7) float64 — the replacement boxes (docs/method.md §3 step 6)."""
    labels: np.ndarray
    """(E,) int64 — the voted classes (docs/method.md §2.4)."""
    memory_index: np.ndarray
    """(E,) int64 — the memory entry simulated for each edited object."""
    points: np.ndarray
    """(P, 3+C_t) float32 — inserted points in the scan's frame, objects one after another."""
    offsets: np.ndarray
    """(E+1,) int64 — object e's points are ``points[offsets[e]:offsets[e+1]]``."""
    clear_regions: Optional[np.ndarray] = None
    """(E, 8) float64 or None — beyond Eq. 6 (``RepairConfig.clear_replacement``): per object a
    box (7 values, docs/method.md §1: its replacement box) and a floor z; raw points inside the box
    and above the floor are removed too. None: only the ``clear_boxes`` (the paper; every edit
    store of format version 1)."""
    scan: Optional[np.ndarray] = None
    """(9,) float64 or None — the stamp of the scan the edit was computed on
    (:func:`~simfuse.repair._stamp.scan_stamp`: point count, checksum of the first rows, origin);
    :func:`apply_edit` checks the scan it replays on against it. None: unknown (edit stores before
    format version 3, edits built by hand)."""

    @property
    def n_objects(self) -> int:
        """E, the number of edited objects."""
        return int(self.rows.shape[0])


def with_scan(edit: ScanEdit, scan: Optional[np.ndarray]) -> ScanEdit:
    """``edit`` with its ``scan`` stamp set (ScanEdit is a NamedTuple; this names the intent).

    >>> e = with_scan(empty_edit(4), np.zeros(9))
    >>> e.scan.shape, e.n_objects
    ((9,), 0)
    """
    return ScanEdit(*tuple(edit)[:8], scan)


def empty_edit(n_columns: int) -> ScanEdit:
    """A :class:`ScanEdit` that changes nothing, for scans of ``n_columns`` (= 3 + C) columns.

    >>> e = empty_edit(4)
    >>> e.n_objects, e.points.shape, e.offsets.tolist()
    (0, (0, 4), [0])
    """
    return ScanEdit(np.zeros(0, np.int64), np.zeros((0, 7)), np.zeros((0, 7)), np.zeros(0, np.int64),
                    np.zeros(0, np.int64), np.zeros((0, n_columns), np.float32), np.zeros(1, np.int64))


def _check_edit(edit: Any, n_columns: int) -> None:
    if not isinstance(edit, ScanEdit):
        raise TypeError(f"edit: expected a ScanEdit, got {type(edit).__name__}")
    if edit.points.ndim != 2 or edit.points.shape[1] != n_columns:
        raise ValueError(f"edit: its points have {edit.points.shape[1] if edit.points.ndim == 2 else '?'} columns, "
                         f"the scan has {n_columns}")
    e = edit.rows.shape[0]
    if edit.clear_boxes.shape != (e, 7) or edit.offsets.shape != (e + 1,) or int(edit.offsets[-1]) != edit.points.shape[0]:
        raise ValueError("edit: inconsistent ScanEdit (rows, clear_boxes, offsets and points disagree)")
    if edit.clear_regions is not None and np.shape(edit.clear_regions) != (e, 8):
        raise ValueError(f"edit.clear_regions: expected shape ({e}, 8) or None, got {np.shape(edit.clear_regions)}")
    if edit.scan is not None and np.shape(edit.scan) != (9,):
        raise ValueError(f"edit.scan: expected a (9,) scan stamp or None, got shape {np.shape(edit.scan)}")
    if e:  # finite boxes with positive sizes: the replay's in-box test does not check them again
        check_boxes(edit.clear_boxes, "edit.clear_boxes")


def apply_edit(points: Any, edit: ScanEdit) -> np.ndarray:
    """Replay a :class:`ScanEdit` on a raw scan (Eq. 6): drop the points inside any cleared box
    (and, when the edit has ``clear_regions``, those inside a region above its floor), append the
    inserted points.

    points: (N, 3+C) float32 — the raw scan, in the frame the edit was made in
    returns (N', 3+C) float32; the same array :func:`repair_scan` returned for that scan.

    An edit that records its scan (``edit.scan``, every edit :func:`repair_scan` makes) is checked
    against ``points`` first: another scan or point frame raises
    :class:`~simfuse.repair.ScanMismatchError` (docs/decisions.md D-23.1).

    >>> import numpy as np
    >>> scan = np.float32([[10, 0, 0], [10.5, 0.5, 0], [0, 10, 0]])
    >>> box = np.array([[10.0, 0, 0, 4, 2, 1.5, 0]])
    >>> edit = ScanEdit(np.array([0]), box, box, np.array([1]), np.array([0]), np.float32([[11, 0, 0]]),
    ...                 np.array([0, 1]))
    >>> apply_edit(scan, edit).tolist()  # the two points in the box are replaced by the inserted one
    [[0.0, 10.0, 0.0], [11.0, 0.0, 0.0]]
    """
    pts = check_points(points, "points")
    _check_edit(edit, pts.shape[1])
    check_scan(pts, edit.scan, frame="(unnamed)", where="apply_edit")
    return _apply_checked(pts, edit)


def _apply_checked(pts: np.ndarray, edit: ScanEdit) -> np.ndarray:
    """:func:`apply_edit` on a validated scan and a consistent edit (:func:`repair_scan`'s own)."""
    if edit.n_objects == 0:
        return pts
    keep = _points_in_boxes_checked(pts, edit.clear_boxes) < 0
    if edit.clear_regions is not None:
        keep &= ~clear_mask(pts, edit.clear_regions)
    return np.concatenate([pts[keep], edit.points], axis=0)


def check_edit_arrays(edit: ScanEdit, name: str = "edit") -> ScanEdit:
    """Validate and normalise the arrays of a :class:`ScanEdit` read from disk."""
    rows = check_array(edit.rows, f"{name}.rows", shape=(None,), dtype=np.int64, kind="int")
    e = rows.shape[0]
    pts = check_points(edit.points, f"{name}.points")
    off = check_array(edit.offsets, f"{name}.offsets", shape=(e + 1,), dtype=np.int64, kind="int")
    if off[0] != 0 or np.any(np.diff(off) < 0) or off[-1] != pts.shape[0]:
        raise ValueError(f"{name}.offsets: expected non-decreasing offsets from 0 to {pts.shape[0]}, got {off.tolist()[:8]}")
    return ScanEdit(rows, check_boxes(edit.clear_boxes, f"{name}.clear_boxes") if e else np.zeros((0, 7)),
                    check_boxes(edit.boxes, f"{name}.boxes") if e else np.zeros((0, 7)),
                    check_array(edit.labels, f"{name}.labels", shape=(e,), dtype=np.int64, kind="int"),
                    check_array(edit.memory_index, f"{name}.memory_index", shape=(e,), dtype=np.int64, kind="int"),
                    pts, off,
                    None if edit.clear_regions is None else check_regions(edit.clear_regions, e, f"{name}.clear_regions"),
                    None if edit.scan is None else check_array(edit.scan, f"{name}.scan", shape=(9,)))
