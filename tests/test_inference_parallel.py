"""Parallel-in-time (associative scan) filter and smoother == the sequential ones."""

import jax
import numpy as np
import pytest

from hybrid_ppl import inference as inf
from test_inference import Brute, draw, lognorm, ragged_batch


def assert_posteriors_close(a, b, atol=1e-8):
    for name, x, y in zip(a._fields, a, b, strict=True):
        x, y = np.asarray(x), np.asarray(y)
        assert x.shape == y.shape, name
        fin = np.isfinite(y)
        np.testing.assert_array_equal(np.isfinite(x), fin, err_msg=name)
        np.testing.assert_allclose(x[fin], y[fin], rtol=0, atol=atol, err_msg=name)


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("stationary", [False, True])
def test_parallel_equals_sequential(seed, stationary):
    K, T = 4, 37
    lp, lt, ll = draw(K, T, seed, stationary, zeros=seed == 2, scale=5.0)
    for sum_pairwise in (False, True):
        par = inf.parallel_smoother(lp, lt, ll, sum_pairwise=sum_pairwise)
        seq = inf.smoother(lp, lt, ll, sum_pairwise=sum_pairwise)
        assert_posteriors_close(par, seq)
    assert_posteriors_close(inf.parallel_forward_filter(lp, lt, ll), inf.forward_filter(lp, lt, ll))


@pytest.mark.parametrize("K,T", [(2, 4), (3, 5)])
def test_parallel_matches_brute_force(K, T):
    lp, lt, ll = draw(K, T, 3)
    bf = Brute(lp, lt, ll)
    post = inf.parallel_smoother(lp, lt, ll)
    np.testing.assert_allclose(post.log_marginal, bf.log_marginal, atol=1e-10)
    np.testing.assert_allclose(post.smoothed, bf.smoothed, atol=1e-10)
    np.testing.assert_allclose(post.pairwise, bf.pairwise, atol=1e-10)
    np.testing.assert_allclose(np.exp(post.log_filtered), bf.filtered, atol=1e-10)


def test_parallel_masked_and_truncated():
    K, T = 3, 9
    lp, lt, ll = draw(K, T, 4)
    mask = np.ones(T, bool)
    mask[[0, 4, 8]] = False
    for length in (None, 6, 1):
        par = inf.parallel_smoother(lp, lt, ll, mask, length)
        seq = inf.smoother(lp, lt, ll, mask, length)
        assert_posteriors_close(par, seq)


def test_parallel_ragged_batch_equals_sequential_batch():
    lp, lt, ll, lengths = ragged_batch()
    N, T, K = ll.shape
    mask = np.random.default_rng(5).random((N, T)) > 0.2
    par = inf.parallel_smoother_batch(lp, lt, ll, lengths, mask)
    seq = inf.smoother_batch(lp, lt, ll, lengths, mask)
    assert_posteriors_close(par, seq)
    assert_posteriors_close(
        inf.parallel_filter_batch(lp, lt, ll, lengths, mask),
        inf.filter_batch(lp, lt, ll, lengths, mask),
    )
    for n, L in enumerate(lengths):
        assert np.all(np.asarray(par.smoothed[n, L:]) == 0.0)
        assert np.all(np.asarray(par.pairwise[n, L - 1 :]) == 0.0)


def test_parallel_long_extreme_sequence():
    K, T = 5, 20_000
    rng = np.random.default_rng(6)
    lp = np.full(K, -np.log(K))
    lt = lognorm(rng.normal(size=(T - 1, K, K)))
    ll = -1e4 * rng.random(size=(T, K))
    par = inf.parallel_smoother(lp, lt, ll)
    seq = inf.smoother(lp, lt, ll)
    assert np.isfinite(par.log_marginal)
    np.testing.assert_allclose(par.log_marginal, seq.log_marginal, rtol=1e-12)
    np.testing.assert_allclose(par.smoothed, seq.smoothed, atol=1e-8)
    np.testing.assert_allclose(par.pairwise, seq.pairwise, atol=1e-8)


def test_parallel_gradient_matches_sequential():
    K, T = 3, 11
    lp, lt, ll = draw(K, T, 7)

    def logZ(f):
        return jax.grad(lambda lt, ll: f(lp, lt, ll).log_marginal, argnums=(0, 1))(lt, ll)

    for g_par, g_seq in zip(
        logZ(inf.parallel_forward_filter), logZ(inf.forward_filter), strict=True
    ):
        np.testing.assert_allclose(g_par, g_seq, atol=1e-10)
