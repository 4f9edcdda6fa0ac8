"""Posterior predictive forecasts (hybrid_ppl.predictive): the sampled 1-step predictive is the
analytic Gaussian mixture, bands from the true parameters are calibrated at h=1 and h=10,
posterior (NUTS) and plug-in (EM) bands, bad input. The K=3 model, its data, EM fit and NUTS
posterior are the session fixture ``three_regimes`` (tests/conftest.py)."""

import json

import numpy as np
import pytest

import hybrid_ppl as hp
from hybrid_ppl.components import Linear
from hybrid_ppl.data import standardization
from hybrid_ppl.predictive import coverage, forecast_bands, forecast_draws


@pytest.fixture(scope="module")
def recurrent():
    """A K=2, D=2, U=1 rAR-HMM with a linear link (input-dependent switching, standardised
    inputs, actions) and random data of two lengths, 16 and 11 steps."""
    spec = hp.RARHMM(2, 2, 1, transitions=Linear())
    params = {
        "init_probs": np.array([0.5, 0.5]), "init_weights": np.zeros((2, 2, 1)),
        "init_cov": np.stack([np.eye(2)] * 2),
        "trans_logits": np.array([[1.0, -1.0], [-0.5, 0.5]]),
        "trans_weights": np.array([[0.8, -0.6, 0.5], [-0.8, 0.6, -0.5]]),
        "dyn_weights": np.array([[[0.9, 0.2, 0.5, 0.3], [-0.1, 0.8, 0.0, -0.2]],
                                 [[0.5, -0.4, -0.3, -0.5], [0.3, 0.6, 0.8, 0.4]]]),
        "dyn_cov": np.array([[[0.5, 0.2], [0.2, 0.4]], [[0.8, -0.3], [-0.3, 0.6]]]),
    }
    rng = np.random.default_rng(0)
    obs = np.cumsum(rng.normal(scale=0.7, size=(2, 16, 2)), 1)
    act = rng.uniform(-1, 1, size=(2, 16, 1))
    lengths = np.array([16, 11])
    stats = standardization(spec.batch(obs, act, lengths))
    fit = hp.FitResult(spec=spec, params=params, history=np.zeros(1), input_stats=stats)
    return fit, obs, act, lengths


def test_one_step_samples_match_the_analytic_mixture(recurrent):
    fit, obs, act, lengths = recurrent
    S = 4000
    samples = forecast_draws(fit, obs, act, lengths=lengths, horizon=1, seed=3,
                             num_samples_per_draw=S, clip=None)
    assert samples.shape == (S, 2, 16, 1, 2)
    # undefined exactly where the target x_{t+1} lies past the sequence's end
    defined = ~np.isnan(samples[0, :, :, 0, 0])
    np.testing.assert_array_equal(defined, np.arange(16)[None] < lengths[:, None] - 1)
    assert not np.isnan(samples[:, defined]).any()
    # the analytic 1-step predictive: filtered belief at t, propagated by the transitions
    # p(z_{t+1} | z_t, x_t, u_t), times the regimes' Gaussians N(W_j [x_t, u_t, 1], Lambda_j)
    p = fit.params
    belief = np.exp(np.asarray(fit.filter(obs, act, lengths).log_filtered))  # (N, T, K)
    stats = fit.input_stats
    worst, mixed = 0.0, 0
    for n in range(2):
        for t in range(lengths[n] - 1):
            xu = np.concatenate([obs[n, t], act[n, t]])
            v = (xu - np.asarray(stats.loc)) / np.asarray(stats.scale)
            logits = p["trans_logits"] + (p["trans_weights"] @ v)[None, :]
            P = np.exp(logits - logits.max(1, keepdims=True))
            w = belief[n, t] @ (P / P.sum(1, keepdims=True))  # (K,)
            mu = p["dyn_weights"] @ np.append(xu, 1.0)  # (K, D)
            mean = w @ mu
            cov = np.einsum("k,kij->ij", w, p["dyn_cov"] + mu[:, :, None] * mu[:, None, :])
            cov -= np.outer(mean, mean)
            x = samples[:, n, t, 0]  # (S, D)
            m = x.mean(0)
            c = x - m
            prods = c[:, :, None] * c[:, None, :]  # (S, D, D): sample covariance terms
            z_mean = (m - mean) / (x.std(0) / np.sqrt(S))
            z_cov = (prods.mean(0) - cov) / (prods.std(0) / np.sqrt(S))
            worst = max(worst, np.abs(z_mean).max(), np.abs(z_cov).max())
            mixed += w.min() > 0.15
    assert worst < 4.5, worst  # 5 moments x 25 starts, each within Monte-Carlo error
    assert mixed >= 8, mixed  # the mixture is exercised, not one regime per start
    # a point estimate given as a FitResult, its DataTree or a dict of (chain, draw) draws is
    # the same single draw: the same samples; another seed gives others
    tree = fit.to_arviz()
    draws = {k: np.asarray(v)[None, None] for k, v in fit.params.items()}
    for alt in (fit, tree, draws):
        again = forecast_draws(fit.spec, obs, act, lengths=lengths, horizon=1, seed=3,
                               draws=alt, num_samples_per_draw=S, clip=None,
                               input_stats=fit.input_stats)
        np.testing.assert_array_equal(again, samples)
    other = forecast_draws(fit, obs, act, lengths=lengths, horizon=1, seed=4,
                           num_samples_per_draw=S, clip=None)
    assert not np.allclose(other[:, defined], samples[:, defined])


def test_bands_from_the_true_parameters_are_calibrated(three_regimes):
    truth = three_regimes["truth"]
    obs = np.concatenate([three_regimes["train"], three_regimes["test"]])  # 8 x 100 steps
    samples = forecast_draws(truth, obs, horizon=10, num_samples_per_draw=200, seed=0)
    bands = forecast_bands(samples)  # 5, 50, 95 %
    assert bands.shape == (3, 8, 100, 10, 1)
    assert np.all(bands[0] <= bands[1], where=~np.isnan(bands[0]))
    cov = coverage(bands, obs)
    assert cov.shape == (10,)
    # 792 targets at h=1 (binomial sd 0.011 around 0.9), 720 at h=10
    assert 0.85 <= cov[0] <= 0.95 and 0.85 <= cov[9] <= 0.95, cov
    # the 50 % band covers about half
    half = coverage(forecast_bands(samples, (0.25, 0.75)), obs)
    assert 0.44 <= half[0] <= 0.56, half
    # ragged: targets past a sequence's end are left out, so a length of 40 scores like the
    # sequence cut at 40; a horizon without targets is NaN
    lengths = np.full(8, 100)
    lengths[1] = 40
    short = coverage(bands, obs, lengths, per_dim=True)
    assert short.shape == (10, 1) and np.isfinite(short).all()
    np.testing.assert_array_equal(coverage(bands[:, 1:2], obs[1:2], [40]),
                                  coverage(bands[:, 1:2, :40], obs[1:2, :40]))
    assert np.isnan(coverage(bands[:, :, :5], obs[:, :5])[5:]).all()


def test_posterior_and_plug_in_bands(three_regimes):
    """The NUTS posterior (80 evenly spaced draws of its 2 relabelled chains) and the EM point
    estimate of the K=3 fit, on the held-out sequences."""
    fit, tree, test = three_regimes["fits"][3], three_regimes["tree"], three_regimes["test"]
    post = forecast_draws(fit, test, horizon=5, draws=tree, num_draws=80,
                          num_samples_per_draw=5, seed=1)
    plug = forecast_draws(fit, test, horizon=5, num_samples_per_draw=400, seed=1)
    assert post.shape == (400, 4, 100, 5, 1) and plug.shape == post.shape
    cov_post = coverage(forecast_bands(post), test)
    cov_plug = coverage(forecast_bands(plug), test)
    for c in (cov_post, cov_plug):
        assert np.all((c > 0.82) & (c < 0.97)), (cov_post, cov_plug)
    # num_draws picks evenly spaced draws of the flattened (chain, draw) axes: one is the first
    first = {site: tree["posterior"][var].values[:1, :1]
             for var, site in json.loads(tree.attrs["sites"]).items()}
    sub = forecast_draws(fit, test, horizon=5, draws=tree, num_draws=1,
                         num_samples_per_draw=400, seed=1)
    np.testing.assert_array_equal(sub, forecast_draws(fit, test, horizon=5, draws=first,
                                                      num_samples_per_draw=400, seed=1))
    assert not np.array_equal(sub, plug)


def test_clip_bounds_every_sampled_state(recurrent):
    fit, obs, act, lengths = recurrent
    s = forecast_draws(fit, obs, act, lengths=lengths, horizon=4, num_samples_per_draw=50,
                       clip=0.0)
    lo, hi = (np.asarray(v)[:2] for v in (fit.input_stats.low, fit.input_stats.high))
    ok = ~np.isnan(s)
    assert np.all((s >= lo) | ~ok) and np.all((s <= hi) | ~ok)
    assert np.any(np.isclose(s, hi) & ok)  # the bound is active somewhere


def test_bad_input_raises_value_error(recurrent, three_regimes):
    fit, obs, act, lengths = recurrent
    run = dict(lengths=lengths, num_samples_per_draw=2)
    cases = [
        ("model", lambda: forecast_draws("fit", obs, act, **run)),
        ("draws", lambda: forecast_draws(fit.spec, obs, act, **run)),
        ("draws", lambda: forecast_draws(fit, obs, act, draws=[1, 2], **run)),
        ("draws", lambda: forecast_draws(fit, obs, act, draws=fit.params, **run)),  # no axes
        ("draws", lambda: forecast_draws(fit, obs, act, draws=three_regimes["fits"][3], **run)),
        ("draws", lambda: forecast_draws(fit, obs, act, **run, draws={
            k: np.full((1, 1) + np.shape(v), np.nan) for k, v in fit.params.items()})),
        ("horizon", lambda: forecast_draws(fit, obs, act, horizon=0, **run)),
        ("horizon", lambda: forecast_draws(fit, obs, act, horizon=16, **run)),
        ("num_samples_per_draw", lambda: forecast_draws(fit, obs, act, lengths=lengths,
                                                        num_samples_per_draw=0)),
        ("num_draws", lambda: forecast_draws(fit, obs, act, num_draws=2, **run)),
        ("seed", lambda: forecast_draws(fit, obs, act, seed=-1, **run)),
        ("clip", lambda: forecast_draws(fit, obs, act, clip=-0.1, **run)),
        ("input_stats", lambda: forecast_draws(fit, obs, act, input_stats=(0, 1, 2, 3), **run)),
        ("act", lambda: forecast_draws(fit, obs, **run)),
        ("samples", lambda: forecast_bands(np.zeros((5, 2, 16, 2)))),
        ("quantiles", lambda: forecast_bands(np.zeros((5, 2, 16, 1, 2)), (0.9, 0.1))),
        ("quantiles", lambda: forecast_bands(np.zeros((5, 2, 16, 1, 2)), (0.1, 1.5))),
        ("bands", lambda: coverage(np.zeros((1, 2, 16, 1, 2)), obs)),
        ("obs", lambda: coverage(np.zeros((3, 2, 16, 1, 2)), obs[:1])),
        ("obs", lambda: coverage(np.zeros((3, 2, 16, 1, 3)), obs)),
        ("lengths", lambda: coverage(np.zeros((3, 2, 16, 1, 2)), obs, [16, 11.0])),
    ]
    for name, call in cases:
        with pytest.raises(ValueError, match=name):
            call()
