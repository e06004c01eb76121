"""simfuse._median.median against np.median, bit for bit (issue 11 "Cost", docs/decisions.md D-11.19)."""

import numpy as np
import pytest

from simfuse._median import median


def _same(a, b):
    a, b = np.asarray(a), np.asarray(b)
    assert a.dtype == b.dtype and a.shape == b.shape
    assert a.tobytes() == b.tobytes()  # the same bits: NaN payloads and signs of zero included


@pytest.mark.parametrize("n", [1, 2, 3, 4, 5, 8, 9, 16, 17, 100, 101, 1000, 1001])
def test_random_1d_and_columns(n):
    rng = np.random.default_rng(n)
    for _ in range(20):
        v = rng.normal(0, 10, n)
        _same(median(v), np.median(v))
        assert isinstance(median(v), type(np.median(v)))
        m = rng.normal(0, 10, (n, 3))
        _same(median(m, axis=0), np.median(m, axis=0))
        _same(median(v, axis=0), np.median(v, axis=0))


@pytest.mark.parametrize("n", [2, 3, 4, 7, 10, 33, 64])
def test_ties_and_signed_zeros(n):
    rng = np.random.default_rng(100 + n)
    for _ in range(50):
        v = rng.choice(np.array([-0.0, 0.0, 1.0, -1.0, 2.5]), n)
        _same(median(v), np.median(v))
        m = rng.choice(np.array([-0.0, 0.0, 0.1, 0.1, -3.0]), (n, 3))
        _same(median(m, axis=0), np.median(m, axis=0))
        q = np.round(rng.normal(0, 2, (n, 3)), 1)  # many exact ties
        _same(median(q, axis=0), np.median(q, axis=0))


def test_hand_made():
    for v in ([1.0], [2.0, 1.0], [1.0, 1.0, 1.0, 1.0], [-0.0, 0.0], [0.0, -0.0], [-0.0, -0.0],
              [1e308, 1e308], [-1e308, 1e308, 1.0], [np.inf, 1.0], [-np.inf, np.inf], [np.inf, np.inf, 1.0],
              [5e-324, 5e-324], [0.1, 0.2], [3.0, 1.0, 2.0, 10.0]):
        a = np.array(v, np.float64)
        with np.errstate(over="ignore", invalid="ignore"):  # 1e308 + 1e308 and inf - inf warn in both, as intended
            _same(median(a), np.median(a))
            _same(median(a[:, None].repeat(3, 1), axis=0), np.median(a[:, None].repeat(3, 1), axis=0))
    assert float(median(np.array([3.0, 1.0, 2.0, 10.0]))) == 2.5


def test_nan_policy_matches_numpy():
    rng = np.random.default_rng(7)
    for n in (1, 2, 5, 6, 50):
        for _ in range(10):
            v = rng.normal(0, 1, n)
            v[rng.integers(0, n, rng.integers(1, 3))] = np.nan
            assert np.isnan(median(v)) and np.isnan(np.median(v))
            _same(median(v), np.median(v))
            m = rng.normal(0, 1, (n, 3))
            m[rng.integers(0, n), rng.integers(0, 3)] = np.nan
            _same(median(m, axis=0), np.median(m, axis=0))


def test_views_and_layouts():
    rng = np.random.default_rng(3)
    big = rng.normal(0, 1, (40, 6))
    for m in (big[:, :3], big[::2, 1:4], np.asfortranarray(big)[:, 2:5], big.T.copy().T[:, :3]):
        _same(median(m, axis=0), np.median(m, axis=0))
    v = big[::3, 2]
    _same(median(v), np.median(v))


def test_input_untouched_and_fallbacks():
    rng = np.random.default_rng(4)
    m = rng.normal(0, 1, (11, 3))
    keep = m.copy()
    median(m, axis=0)
    assert np.array_equal(m, keep)
    # outside the fast path the answer is np.median's own
    f32 = m.astype(np.float32)
    _same(median(f32, axis=0), np.median(f32, axis=0))
    _same(median(m), np.median(m))  # 2-D, axis None
    _same(median(m, axis=1), np.median(m, axis=1))
    with pytest.warns(RuntimeWarning):
        assert np.isnan(median(np.zeros(0)))
