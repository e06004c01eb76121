"""Checks of ``simfuse repair`` / ``simfuse report`` inputs whose wrong setting would change the
results silently (private; docs/decisions.md D-23.20, D-23.21). The repair-side frame check is
``cli/_repair_checks.check_boxes_meet_points`` (an error there); ``report`` warns with
:func:`frame_mismatch`; both count with ``_repair_checks.box_point_counts``."""

from __future__ import annotations

from pathlib import Path
from typing import Callable, Dict, Iterable, Optional

import numpy as np

__all__ = ["FEW_POINTS", "FRAME_SAMPLE", "frame_mismatch", "check_epoch", "single_class_mismatch"]

FEW_POINTS = 5
"""A positive pseudo box holding fewer scan points than this counts as (nearly) empty."""
FRAME_SAMPLE = 20
"""Frames with positive boxes that :func:`frame_mismatch` reads (the first ones, in pkl order)."""


def frame_mismatch(ps: Dict[str, dict], load: Callable[[str], np.ndarray], *, option: str = "--points") -> Optional[str]:
    """A warning text when most positive pseudo boxes (label > 0) of the first
    :data:`FRAME_SAMPLE` frames hold fewer than :data:`FEW_POINTS` scan points — the scans are not
    in the frame the boxes were predicted in (ST3D's ``SHIFT_COOR``, a cropped or other scan) —
    else ``None``. Needs at least 5 positive boxes to say anything.

    ps: ST3D records ``frame_id -> {'gt_boxes': (M, 9)}``; load: ``frame_id -> (N, 3+C)`` points

    The threshold and the sample are set in docs/decisions.md D-23.21.

    >>> box = np.array([[10.0, 0, 0, 4, 2, 1.5, 0, 1, 0.9]])
    >>> ps = {str(i): {"gt_boxes": box} for i in range(5)}
    >>> car = np.random.default_rng(0).uniform(-0.5, 0.5, (50, 3)) * [4, 2, 1.5] + [10, 0, 0]
    >>> frame_mismatch(ps, lambda f: car) is None, frame_mismatch(ps, lambda f: car + [0, 0, -1.6])[:36]
    (True, '5 of 5 pseudo boxes (label > 0) in t')
    """
    from ._repair_checks import box_point_counts

    counts, frames = box_point_counts(ps, load, FRAME_SAMPLE)
    n_pos, n_few = int(counts.shape[0]), int((counts < FEW_POINTS).sum())
    if n_pos < 5 or 2 * n_few <= n_pos:
        return None
    return (f"{n_few} of {n_pos} pseudo boxes (label > 0) in the first {frames} frames hold fewer than {FEW_POINTS} "
            f"points of the {option} scans: the scans are probably not in the frame the boxes were predicted in "
            f"(ST3D's SHIFT_COOR moves the points, e.g. by 0 0 1.6, before predicting: give scans shifted the same "
            f"way, or the scans the detector saw); the results are not meaningful as they stand")


def check_epoch(epoch: Optional[int], path: Path) -> Optional[int]:
    """``--epoch`` checked against the E of an ST3D ``ps_label_e{E}.pkl`` name: the edit store is
    named and keyed by it, and ST3D's resume pairs ``simfuse_e{E}.npz`` with ``ps_label_e{E}.pkl``.
    Returns the epoch to use (``None``: neither says).

    >>> check_epoch(None, Path("ps_label_e4.pkl")), check_epoch(2, Path("labels.pkl"))
    (4, 2)
    >>> check_epoch(2, Path("ps_label_e4.pkl"))
    Traceback (most recent call last):
    ...
    ValueError: --epoch 2: the file name ps_label_e4.pkl says epoch 4 (the edit store would be simfuse_e2.npz and resume with another refresh's labels); drop --epoch or pass 4
    """
    from ._io import epoch_from_name

    named = epoch_from_name(path)
    if epoch is not None and named is not None and epoch != named:
        raise ValueError(f"--epoch {epoch}: the file name {Path(path).name} says epoch {named} (the edit store would be "
                         f"simfuse_e{epoch}.npz and resume with another refresh's labels); drop --epoch or pass "
                         f"{named}")
    return named if epoch is None else epoch


def single_class_mismatch(ps: Dict[str, dict], gt_names: Iterable[str]) -> Optional[str]:
    """A warning text when the pseudo labels have one class (one positive label id) but the GT,
    read without ``--gt-classes``, has several: recall and the matches then count the other
    classes' boxes as missed targets.

    >>> ps = {"0": {"gt_boxes": np.array([[0, 0, 0, 4, 2, 1.5, 0, 1, 0.9]])}}
    >>> single_class_mismatch(ps, ["Car"]) is None, single_class_mismatch(ps, ["Car", "Pedestrian"])[:18]
    (True, 'the GT has classes')
    """
    names = sorted(set(str(n) for n in gt_names))
    if len(names) < 2:
        return None
    ids = set()
    for rec in ps.values():
        lab = np.asarray(rec["gt_boxes"], np.float64).reshape(-1, 9)[:, 7]
        ids.update(int(v) for v in lab[lab > 0])
    if len(ids) != 1:
        return None
    return (f"the GT has classes {names} and --gt-classes is not given, the pseudo labels one class (label "
            f"{ids.pop()}): every GT box of the other classes counts as missed (recall, matches); pass "
            f"--gt-classes with the pseudo labels' class, e.g. --gt-classes Car")
