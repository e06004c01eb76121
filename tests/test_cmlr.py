"""CMLR weights, the weighted loss and unit mapping (method.md §4)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from simfuse.cmlr import (DEFAULT_BETA, DEFAULT_GAMMA, DEFAULT_OMEGA_MIN, CMLRConfig, cmlr_weights, unit_weights,
                          weighted_loss)


def _reference(s, gamma, omega_min, beta):
    """method.md §4, written out per object."""
    return np.array([beta * max(x ** gamma, omega_min) + (1 - beta) for x in s])


# ------------------------------------------------------------------------------ cmlr_weights
def test_formula_and_simulated():
    s = np.array([0.0, 0.05, 0.3, 0.7, 1.0])
    w = cmlr_weights(s, gamma=2.0, omega_min=0.2, beta=0.8)
    np.testing.assert_allclose(w, _reference(s, 2.0, 0.2, 0.8), rtol=0, atol=1e-15)
    sim = np.array([True, False, False, True, False])
    w2 = cmlr_weights(s, simulated=sim, gamma=2.0, omega_min=0.2, beta=0.8)
    assert np.all(w2[sim] == 1.0)
    np.testing.assert_array_equal(w2[~sim], w[~sim])
    assert w.dtype == np.float64


def test_defaults_documented_and_bounds():
    assert CMLRConfig() == CMLRConfig(DEFAULT_GAMMA, DEFAULT_OMEGA_MIN, DEFAULT_BETA)
    s = np.linspace(0, 1, 101)
    w = cmlr_weights(s)
    lo = 1 - DEFAULT_BETA + DEFAULT_BETA * DEFAULT_OMEGA_MIN
    assert w.min() == pytest.approx(lo) and w.max() == pytest.approx(1.0)
    assert np.all(np.diff(w) >= 0)  # monotone in the score
    np.testing.assert_array_equal(CMLRConfig().weights(s), w)
    # beta = 0 switches CMLR off
    np.testing.assert_array_equal(cmlr_weights(s, beta=0.0), np.ones_like(s))


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(0, 1), min_size=0, max_size=20), st.floats(0.05, 5), st.floats(0, 1), st.floats(0, 1))
def test_property_matches_reference_and_bounded(s, gamma, omega_min, beta):
    s = np.asarray(s, np.float64)
    w = cmlr_weights(s, gamma=gamma, omega_min=omega_min, beta=beta)
    np.testing.assert_allclose(w, _reference(s, gamma, omega_min, beta).reshape(s.shape), rtol=1e-12, atol=1e-12)
    assert np.all(w <= 1.0 + 1e-12) and np.all(w >= 1 - beta + beta * omega_min - 1e-12)


def test_torch_in_torch_out():
    s = torch.tensor([[0.2, 0.9], [0.0, 1.0]], dtype=torch.float32, requires_grad=True)
    sim = torch.tensor([[False, True], [False, False]])
    w = cmlr_weights(s, simulated=sim, gamma=1.5, omega_min=0.1, beta=0.7)
    assert isinstance(w, torch.Tensor) and w.dtype == torch.float32 and w.device == s.device
    assert not w.requires_grad
    ref = _reference(s.detach().numpy().ravel(), 1.5, 0.1, 0.7).reshape(2, 2)
    ref[0, 1] = 1.0
    np.testing.assert_allclose(w.numpy(), ref, rtol=1e-6)
    # numpy simulated mask with tensor scores is fine
    w2 = cmlr_weights(s, simulated=sim.numpy(), gamma=1.5, omega_min=0.1, beta=0.7)
    assert torch.equal(w, w2)


@pytest.mark.parametrize("to", [np.asarray, torch.tensor])
def test_bad_scores(to):
    with pytest.raises(ValueError, match=r"scores: expected values in \[0, 1\], got range"):
        cmlr_weights(to([0.5, 1.2]))
    with pytest.raises(ValueError, match=r"scores: expected values in \[0, 1\], got range \[-0.1"):
        cmlr_weights(to([-0.1, 0.2]))
    with pytest.raises(ValueError, match="NaN"):
        cmlr_weights(to([0.5, float("nan")]))
    with pytest.raises(ValueError, match="simulated: expected shape"):
        cmlr_weights(to([0.5, 0.2]), simulated=np.array([True]))


@pytest.mark.parametrize("kw, msg", [
    ({"gamma": 0.0}, "gamma"), ({"gamma": -1.0}, "gamma"), ({"gamma": float("nan")}, "gamma"),
    ({"omega_min": 1.5}, "omega_min"), ({"omega_min": -0.1}, "omega_min"),
    ({"beta": 1.01}, "beta"), ({"beta": -0.5}, "beta"),
])
def test_bad_parameters(kw, msg):
    with pytest.raises(ValueError, match=msg):
        cmlr_weights(np.array([0.5]), **kw)
    with pytest.raises(ValueError, match=msg):
        CMLRConfig(**kw)
    with pytest.raises(TypeError, match="beta"):
        CMLRConfig(beta="0.5")


# ------------------------------------------------------------------------------ weighted_loss
def test_weighted_loss_numpy_formula():
    rng = np.random.default_rng(0)
    L = rng.uniform(0, 2, (10, 7))
    w = rng.uniform(0, 1, 10)
    want = (w[:, None] * L).sum() / max(1.0, w.sum())
    assert weighted_loss(L, w) == pytest.approx(want, rel=1e-14)
    w_big = w * 10
    assert weighted_loss(L, w_big) == pytest.approx((w_big[:, None] * L).sum() / w_big.sum(), rel=1e-14)
    L1 = rng.uniform(0, 2, 10)
    assert weighted_loss(L1, w) == pytest.approx((w * L1).sum() / max(1.0, w.sum()), rel=1e-14)


def test_all_ones_equals_mean_over_positives():
    """With unit weights, Σ w L / max(1, Σ w) is the detector's usual mean over positives."""
    rng = np.random.default_rng(1)
    L = rng.uniform(0, 3, (50, 7))
    pos = rng.uniform(size=50) < 0.3
    assigned = np.where(pos, rng.integers(0, 4, 50), -1)
    w = unit_weights(np.ones(4), assigned, pos)
    upstream = (L * pos[:, None]).sum() / max(pos.sum(), 1)  # OpenPCDet: sum(L * fg) / max(fg_sum, 1)
    assert weighted_loss(L, w) == pytest.approx(upstream, rel=1e-13)
    assert weighted_loss(L, w) == pytest.approx(L[pos].sum() / pos.sum(), rel=1e-13)
    # torch too
    Lt = torch.tensor(L, requires_grad=True)
    out = weighted_loss(Lt, unit_weights(torch.ones(4, dtype=torch.float64), torch.tensor(assigned), torch.tensor(pos)))
    ref = (Lt * torch.tensor(pos)[:, None].double()).sum() / max(int(pos.sum()), 1)
    assert torch.allclose(out, ref, rtol=1e-13, atol=0)


def test_weighted_loss_torch_autograd_and_zero_positives():
    L = torch.tensor([[1.0, 2.0], [3.0, float("inf")], [float("nan"), 0.5]], requires_grad=True)
    w = torch.tensor([0.5, 0.0, 0.0])
    out = weighted_loss(L, w)
    assert torch.isfinite(out) and out.item() == pytest.approx((0.5 * 1 + 0.5 * 2) / 1.0)
    out.backward()
    np.testing.assert_array_equal(L.grad.numpy(), [[0.5, 0.5], [0, 0], [0, 0]])
    # nothing positive: exactly 0, defined zero gradient
    L2 = torch.rand(5, 7, requires_grad=True)
    z = weighted_loss(L2, torch.zeros(5))
    assert z.item() == 0.0
    z.backward()
    assert torch.all(L2.grad == 0) and torch.isfinite(L2.grad).all()
    # empty
    L3 = torch.zeros(0, 7, requires_grad=True)
    assert weighted_loss(L3, torch.zeros(0)).item() == 0.0
    assert weighted_loss(np.zeros((0, 7)), np.zeros(0)) == 0.0


def test_weighted_loss_batched_and_numpy_weights_for_tensor_losses():
    rng = np.random.default_rng(2)
    L = rng.uniform(0, 1, (2, 6, 3))
    w = rng.uniform(0, 2, (2, 6))
    want = (w[..., None] * L).sum() / max(1.0, w.sum())
    assert weighted_loss(L, w) == pytest.approx(want)
    out = weighted_loss(torch.tensor(L, dtype=torch.float32), w)
    assert isinstance(out, torch.Tensor) and out.dtype == torch.float32
    assert out.item() == pytest.approx(want, rel=1e-5)


@pytest.mark.parametrize("to", [np.asarray, torch.tensor])
def test_weighted_loss_bad_input(to):
    with pytest.raises(ValueError, match=r"weights: expected shape \(5,\)"):
        weighted_loss(to(np.ones((5, 7))), to(np.ones(4)))
    with pytest.raises(ValueError, match="weights: expected shape"):
        weighted_loss(to(np.ones(5)), to(np.ones((5, 2))))
    with pytest.raises(ValueError, match="weights: expected finite values >= 0"):
        weighted_loss(to(np.ones(3)), to(np.array([1.0, -1.0, 0.0])))
    with pytest.raises(ValueError, match="weights: expected finite values >= 0"):
        weighted_loss(to(np.ones(3)), to(np.array([1.0, np.nan, 0.0])))


# ------------------------------------------------------------------------------ unit_weights
def test_unit_weights_flat_and_batched():
    ow = np.array([0.2, 0.7, 1.0])
    idx = np.array([2, -1, 0, 1, 7])
    pos = np.array([True, False, True, True, False])
    np.testing.assert_array_equal(unit_weights(ow, idx, pos), [1.0, 0.0, 0.2, 0.7, 0.0])
    # batched: per-sample weights padded to G_max
    owb = np.array([[0.2, 0.7, 1.0], [0.5, 0.0, 0.0]])
    idxb = np.array([[2, 0, -1], [0, 0, 1]])
    posb = np.array([[True, True, False], [True, False, False]])
    np.testing.assert_array_equal(unit_weights(owb, idxb, posb), [[1.0, 0.2, 0.0], [0.5, 0.0, 0.0]])
    t = unit_weights(torch.tensor(owb), torch.tensor(idxb), torch.tensor(posb))
    assert isinstance(t, torch.Tensor)
    np.testing.assert_array_equal(t.numpy(), [[1.0, 0.2, 0.0], [0.5, 0.0, 0.0]])
    # no objects, no positives
    np.testing.assert_array_equal(unit_weights(np.zeros(0), np.full(3, -1), np.zeros(3, bool)), np.zeros(3))
    assert unit_weights(torch.zeros(0), torch.full((3,), -1), torch.zeros(3, dtype=torch.bool)).sum() == 0


@pytest.mark.parametrize("to", [np.asarray, torch.tensor])
def test_unit_weights_bad_input(to):
    with pytest.raises(ValueError, match=r"assigned_gt: positive units must be assigned to rows in \[0, 2\)"):
        unit_weights(to(np.ones(2)), to(np.array([0, 2])), to(np.array([True, True])))
    with pytest.raises(ValueError, match="assigned_gt: positive units"):
        unit_weights(to(np.ones(2)), to(np.array([-1, 0])), to(np.array([True, True])))
    with pytest.raises(ValueError, match="positive: expected shape"):
        unit_weights(to(np.ones(2)), to(np.array([0, 1])), to(np.array([True])))
    with pytest.raises(ValueError, match=r"assigned_gt: expected shape \(2, U\)"):
        unit_weights(to(np.ones((2, 3))), to(np.zeros((3, 4), np.int64)), to(np.zeros((3, 4), bool)))
