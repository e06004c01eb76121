"""A calibration that checks nothing is refused (issue 23 item 3, docs/decisions.md D-23.12): too
few positives to fit anything, thresholds that reject (almost) none of the negatives the candidate
filter passes; the message says per bin what data would fix it. A right setup stays silent."""

from __future__ import annotations

import re
import warnings

import numpy as np
import pytest

from simfuse.memory import MemoryConfig, ObjectMemory, SourceInstance
from simfuse.gate import calibrate
from simfuse.gate._calibrate import RESOLUTION, positives_needed
from simfuse.gate._verify import to_box_frame

from .helpers import TINY
from .helpers import surface_frames as _frames

OPEN = (-1.0, 1.0, -1.0)


def _setup(seed):
    frames = _frames(np.random.default_rng(seed), 6)
    inst = [SourceInstance(f.points[np.all(np.abs(to_box_frame(f.points, b)) <= b[3:6] / 2, axis=1)], b, 1,
                           np.zeros(3), f.frame_id, k) for f in frames for k, b in enumerate(f.boxes)]
    return ObjectMemory.build(inst, MemoryConfig(descriptor=TINY, index="exact", delta_n=0.5), progress=False), frames


def test_positives_needed_follows_the_objective():
    # one lost positive (1/n of TPR) may cost at most what rejecting RESOLUTION of the negatives gains (w RESOLUTION)
    for w in (0.25, 0.5, 1.0, 2.0):
        n = positives_needed(w)
        assert 1.0 / n <= w * RESOLUTION + 1e-12 < 1.0 / (n - 1)


def test_too_few_positives_to_fit_anything():
    memory, frames = _setup(4)
    with pytest.raises(ValueError, match=r"min_positives: expected more than 1 / negative_weight = 2 .*got 2"):
        calibrate(memory, frames, min_positives=2, progress=False)
    with pytest.raises(ValueError, match=r"more than 1 / negative_weight = 4 .*got 4"):
        calibrate(memory, frames, min_positives=4, negative_weight=0.25, progress=False)
    with pytest.raises(ValueError, match="negative_weight"):  # w = 0: accept-all always wins the fit
        calibrate(memory, frames, negative_weight=0.0, progress=False)


def test_accept_all_thresholds_are_refused_with_what_would_fix_them():
    memory, frames = _setup(6)
    with pytest.raises(ValueError) as exc:
        calibrate(memory, frames, min_positives=3, seed=0, progress=False)
    msg = str(exc.value)
    assert msg.startswith("frames: refusing a calibration that accepts (almost) everything")
    m = re.search(r"bin (\d+)-(\w+) pts: thresholds \(-1\.0, 1\.0, -1\.0\) reject 0% of the (\d+) negatives that pass "
                  r"the candidate filter and accept (\d+)% of its \d+ negatives \(fitted on (\d+) positives\); needs "
                  r"(\d+) more positives, about (\d+) more "
                  r"labelled source frames", msg)
    assert m, msg
    assert int(m.group(4)) >= 100 * RESOLUTION  # it lets a tenth or more of the bin's negatives through
    assert int(m.group(6)) == positives_needed(0.5) - int(m.group(5))
    assert "[per bin: 0-9 pts:" in msg and "100-inf pts:" in msg
    # strict=False gives the same calibration back, with the message as a warning; its thresholds in
    # that bin are indeed the open ones
    with pytest.warns(UserWarning, match=r"calibrate\(strict=False\): frames: refusing"):
        cal = calibrate(memory, frames, min_positives=3, seed=0, progress=False, strict=False).calibration
    lo = int(m.group(1))
    b = [0, 10, 30, 100].index(lo)
    assert cal.thresholds[b] == OPEN and not cal.inherited[b] and cal.counts[b][0] == int(m.group(5))
    assert cal.rates[b][1] >= RESOLUTION


def test_right_setup_calibrates_silently():
    memory, frames = _setup(4)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        cal = calibrate(memory, frames, min_positives=3, seed=0, progress=False).calibration
    fitted = [t for t, inh in zip(cal.thresholds, cal.inherited) if not inh]
    assert fitted and all(t != OPEN for t in fitted)
