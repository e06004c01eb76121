"""The validation helpers used at every public boundary (simfuse._validation)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from simfuse import _validation as v


def test_check_points_copies_and_casts():
    pts = np.arange(12, dtype=np.float64).reshape(4, 3)
    pts.setflags(write=False)
    out = v.check_points(pts)
    assert out.dtype == np.float32 and out.shape == (4, 3)
    assert not np.shares_memory(out, pts)
    out[0, 0] = 99.0  # the copy is ours to modify
    assert pts[0, 0] == 0.0


@pytest.mark.parametrize(
    "bad, exc, msg",
    [
        (np.zeros((4, 2)), ValueError, r"points: expected shape \(\*, >=3\), got \(4, 2\)"),
        (np.zeros(4), ValueError, r"points: expected shape"),
        (np.array([[0, 0, np.nan]]), ValueError, "points: expected finite values, got 1 NaN/inf"),
        (np.array([[0, 0, np.inf]]), ValueError, "NaN/inf"),
        (np.array([["a", "b", "c"]]), TypeError, "points: expected a numeric array"),
        ("xyz", TypeError, "points"),
    ],
)
def test_check_points_rejects(bad, exc, msg):
    with pytest.raises(exc, match=msg):
        v.check_points(bad)


def test_check_boxes():
    boxes = np.array([[0, 0, 0, 4, 2, 1.5, 0.1]])
    assert v.check_boxes(boxes).dtype == np.float64
    with pytest.raises(ValueError, match=r"boxes: expected shape \(\*, 7\), got \(7,\)"):
        v.check_boxes(boxes[0])
    bad = boxes.copy()
    bad[0, 4] = 0.0
    with pytest.raises(ValueError, match=r"boxes: expected positive sizes .* rows \[0\]"):
        v.check_boxes(bad)
    nine = np.c_[boxes, [[1.0, 2.0]]]
    with pytest.raises(ValueError):
        v.check_boxes(nine)
    assert v.check_boxes(nine, allow_extra=True).shape == (1, 7)
    assert v.check_boxes(np.zeros((0, 7))).shape == (0, 7)


def test_check_box_and_vector():
    with pytest.raises(ValueError, match=r"box: expected positive sizes"):
        v.check_box([0, 0, 0, 1, -1, 1, 0])
    with pytest.raises(ValueError, match=r"origin: expected shape \(3,\), got \(2,\)"):
        v.check_vector([0, 0], "origin")


def test_labels_scores_scalars():
    assert v.check_labels([1, 2]).dtype == np.int64
    with pytest.raises(ValueError, match="labels: expected class labels >= 1, got minimum 0"):
        v.check_labels([0, 1])
    with pytest.raises(TypeError, match="labels: expected integer values"):
        v.check_labels([1.5])
    with pytest.raises(ValueError, match=r"scores: expected values in \[0, 1\]"):
        v.check_scores([0.2, 1.2])
    with pytest.raises(ValueError, match="NaN"):
        v.check_scores([np.nan])
    assert v.check_positive(2, "gamma") == 2.0
    with pytest.raises(ValueError, match="gamma"):
        v.check_positive(0, "gamma")
    with pytest.raises(TypeError, match="gamma"):
        v.check_positive(True, "gamma")
    assert v.check_fraction(1, "beta") == 1.0
    with pytest.raises(ValueError, match="beta"):
        v.check_fraction(1.01, "beta")
    with pytest.raises(TypeError, match="k"):
        v.check_int(2.0, "k")
    with pytest.raises(ValueError, match="k: expected an int >= 1, got 0"):
        v.check_int(0, "k", minimum=1)


def test_make_rng_needs_explicit_seed():
    a = v.make_rng(3).random(4)
    b = v.make_rng(np.random.default_rng(3)).random(4)
    np.testing.assert_array_equal(a, b)
    with pytest.raises(TypeError, match="seed"):
        v.make_rng(None)
    with pytest.raises(ValueError, match="seed"):
        v.make_rng(-1)


def test_torch_round_trip():
    t = torch.arange(6, dtype=torch.float32).reshape(2, 3)
    arr, restore = v.to_numpy(t, "points")
    assert isinstance(arr, np.ndarray)
    back = restore(arr * 2)
    assert isinstance(back, torch.Tensor) and back.device == t.device
    torch.testing.assert_close(back, t * 2)
    assert v.is_torch_tensor(t) and not v.is_torch_tensor(arr)
