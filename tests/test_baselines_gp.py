"""The exact GP baseline: its likelihood, kernel, conditioning, forecasts and input checks.

One data shape (N=3, T=25, D=2, U=1) and one spec keep the JAX compilations to a handful."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hybrid_ppl import forecast as hp_forecast
from hybrid_ppl.baselines import gp

N, T, D, U = 3, 25, 2, 1
NOISE = 1e-3
SPEC = gp.GP(subset=40, steps=10)


def true_step(x, u):
    """A smooth pendulum-like map ``(B, 2), (B, 1) -> (B, 2)``."""
    return np.stack([x[:, 0] + 0.1 * x[:, 1],
                     x[:, 1] - 0.3 * np.sin(x[:, 0]) + 0.2 * u[:, 0]], -1)


def rollouts(seed):
    rng = np.random.default_rng(seed)
    act = rng.uniform(-1, 1, (N, T, U))
    obs = np.zeros((N, T, D))
    obs[:, 0] = rng.uniform(-2, 2, (N, D))
    for t in range(T - 1):
        obs[:, t + 1] = true_step(obs[:, t], act[:, t]) + NOISE * rng.standard_normal((N, D))
    return obs, act


@pytest.fixture(scope="module")
def data():
    return rollouts(0), rollouts(1)


@pytest.fixture(scope="module")
def fitted(data):
    return SPEC.fit(*data[0])


def dense_kernel(h, A, B):
    w, a = np.exp(np.asarray(h.log_inv_scale)), np.exp(float(h.log_amp))
    return a * np.exp(-0.5 * (((A[:, None] - B[None]) * w) ** 2).sum(-1))


def dense_log_marginal(h, X, y):
    K = dense_kernel(h, X, X) + np.exp(float(h.log_noise)) * np.eye(len(y))
    _, logdet = np.linalg.slogdet(K)
    return -0.5 * y @ np.linalg.solve(K, y) - 0.5 * logdet - 0.5 * len(y) * np.log(2 * np.pi)


def test_log_marginal_is_the_dense_gaussian_likelihood():
    rng = np.random.default_rng(0)
    X, y = rng.standard_normal((15, 3)), rng.standard_normal(15)
    h = gp.Hyper(jnp.asarray([0.3, -0.5, 1.0]), jnp.asarray(0.4), jnp.asarray(-2.0))
    assert float(gp.log_marginal(h, jnp.asarray(X), jnp.asarray(y))) == pytest.approx(
        dense_log_marginal(h, X, y), rel=1e-10)
    Z = rng.standard_normal((4, 3))
    np.testing.assert_allclose(gp.cross_kernel(h, jnp.asarray(Z), jnp.asarray(X)),
                               dense_kernel(h, Z, X), rtol=1e-10)
    np.testing.assert_allclose(gp.kernel(h)(jnp.asarray(Z), jnp.asarray(X)),
                               dense_kernel(h, Z, X), rtol=1e-10)


def test_ard_kernel_has_one_length_scale_per_column():
    x1 = jnp.asarray([[0.0, 0.0, 0.0]])
    x2 = jnp.asarray([[1.0, 0.0, 0.0]])  # differs in column 0 only

    def k(log_w):
        return float(gp.kernel(gp.Hyper(jnp.asarray(log_w), jnp.asarray(0.0),
                                        jnp.asarray(0.0)))(x1, x2)[0, 0])

    base = k([0.0, 0.0, 0.0])
    assert base == pytest.approx(np.exp(-0.5))
    assert k([0.0, 2.0, -1.0]) == base  # other columns' scales do not matter
    assert k([np.log(2.0), 0.0, 0.0]) == pytest.approx(np.exp(-2.0))  # this one does


def test_mean_weights_constant_and_delta():
    rng = np.random.default_rng(1)
    V, Y = rng.standard_normal((20, 3)) * [2.0, 0.5, 1.0] + 1.0, rng.standard_normal((20, 2))
    loc, scale = V.mean(0), V.std(0)
    Z = (V - loc) / scale
    feats = np.concatenate([Z, np.ones((20, 1))], -1)
    delta = np.asarray(gp.mean_weights(Z, V, Y, loc, scale, "delta"))
    np.testing.assert_allclose(feats @ delta.T, V[:, :2] + (Y - V[:, :2]).mean(0), atol=1e-12)
    const = np.asarray(gp.mean_weights(Z, V, Y, loc, scale, "constant"))
    np.testing.assert_allclose(feats @ const.T, np.broadcast_to(Y.mean(0), Y.shape), atol=1e-12)
    lin = np.asarray(gp.mean_weights(Z, V, Y, loc, scale, "linear"))
    np.testing.assert_allclose(lin, np.linalg.lstsq(feats, Y, rcond=None)[0].T, atol=1e-10)


def test_posterior_conditions_on_every_pair_and_interpolates(data, fitted):
    (obs, act), _ = data
    P = N * (T - 1)
    assert fitted.num_points == P
    assert fitted.num_params == D * ((D + U) + 2 + (D + U) + 1)
    hist = fitted.history
    assert hist.shape == (D, SPEC.steps)
    assert np.all(np.diff(hist, axis=1) >= -1e-9) and np.all(hist[:, -1] > hist[:, 0])
    # the predictive mean is the dense-algebra posterior mean given all P pairs
    post = fitted.posterior
    x, u = obs[:, :-1].reshape(-1, D), act[:, :-1].reshape(-1, U)
    Zp = (np.concatenate([x, u], -1) - np.asarray(post.loc)) / np.asarray(post.scale)
    np.testing.assert_allclose(Zp, post.X, atol=1e-12)
    feats = np.concatenate([Zp, np.ones((P, 1))], -1)
    resid = (obs[:, 1:].reshape(-1, D) - feats @ np.asarray(post.mean_w).T) / np.asarray(
        post.resid_scale)
    q = np.asarray([[0.3, -0.2, 0.5], [-1.0, 1.0, -0.7]])
    zq = (q - np.asarray(post.loc)) / np.asarray(post.scale)
    want = np.concatenate([zq, np.ones((2, 1))], -1) @ np.asarray(post.mean_w).T
    for d in range(D):
        h = gp.Hyper(*(a[d] for a in post.hyper))
        K = dense_kernel(h, Zp, Zp) + np.exp(float(h.log_noise)) * np.eye(P)
        want[:, d] += post.resid_scale[d] * dense_kernel(h, zq, Zp) @ np.linalg.solve(
            K, resid[:, d])
    got = fitted.predict(q[:, :D], q[:, D:])
    np.testing.assert_allclose(got, want, rtol=1e-8, atol=1e-10)
    # it fits the training targets to within a few noise levels and the true map off the data
    assert np.sqrt(np.mean((fitted.predict(x, u) - obs[:, 1:].reshape(-1, D)) ** 2)) < 3 * NOISE
    np.testing.assert_allclose(got, true_step(q[:, :D], q[:, D:]), atol=0.01)


def test_forecast_iterates_the_one_step_mean(data, fitted):
    _, (obs, act) = data
    H = 3
    # unbounded (these test starts leave the training range; the clip is tested below)
    fitted = dataclasses.replace(fitted, spec=dataclasses.replace(fitted.spec, clip_margin=None))
    pred = fitted.forecast(obs, act, H)
    assert pred.shape == (N, T, H, D)
    t, h = np.meshgrid(np.arange(T), np.arange(1, H + 1), indexing="ij")
    nan = np.isnan(pred)
    assert np.array_equal(nan, np.broadcast_to((t + h > T - 1)[None, :, :, None], nan.shape))
    starts = slice(0, T - H)
    x0, u0, u1 = (a[:, starts].reshape(-1, a.shape[-1]) for a in (obs, act, act[:, 1:]))
    one = fitted.predict(x0, u0)
    np.testing.assert_allclose(pred[:, starts, 0].reshape(-1, D), one, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(pred[:, starts, 1].reshape(-1, D), fitted.predict(one, u1),
                               rtol=1e-10, atol=1e-12)
    # the NMSE is the protocol's, from every start, averaged over sequences
    got = fitted.nmse(obs, act, [1, H])
    per_seq = hp_forecast.nmse(obs, pred, np.full(N, T), [1, H], first_start=0)
    assert got == pytest.approx(dict(zip([1, H], np.nanmean(per_seq, 0), strict=True)), rel=1e-12)
    assert got[1] < got[H] < 0.01


def test_forecast_states_stay_in_the_training_range(data, fitted):
    _, (obs, act) = data
    tight = dataclasses.replace(fitted, spec=dataclasses.replace(fitted.spec, clip_margin=0.0))
    pred = tight.forecast(3 * obs, act, 2)  # starts far outside the data
    x = data[0][0].reshape(-1, D)  # the training observations
    np.testing.assert_allclose(fitted.posterior.low, x.min(0))
    np.testing.assert_allclose(fitted.posterior.high, x.max(0))
    ok = ~np.isnan(pred)
    lo, hi = (np.broadcast_to(f(x, 0), pred.shape)[ok] for f in (np.min, np.max))
    assert np.all((pred[ok] >= lo - 1e-12) & (pred[ok] <= hi + 1e-12))
    assert not np.allclose(pred, fitted.forecast(3 * obs, act, 2), equal_nan=True)


def test_bounds_clip_every_forecast_state(data, fitted):
    """``bounds`` (a box inside the training range here, so the range's own clip is inactive):
    the forecast is the one-step mean clipped to the box at every step."""
    _, (obs, act) = data
    x = data[0][0].reshape(-1, D)
    lo, hi = x.min(0), x.max(0)
    box = (lo + 0.3 * (hi - lo), hi - 0.3 * (hi - lo))
    pred = fitted.forecast(obs, act, 2, bounds=box)
    starts = slice(0, T - 2)
    x0, u0, u1 = (a[:, starts].reshape(-1, a.shape[-1]) for a in (obs, act, act[:, 1:]))
    one = np.clip(fitted.predict(x0, u0), *box)
    np.testing.assert_allclose(pred[:, starts, 0].reshape(-1, D), one, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(pred[:, starts, 1].reshape(-1, D),
                               np.clip(fitted.predict(one, u1), *box), rtol=1e-10, atol=1e-12)
    assert fitted.nmse(obs, act, [2], bounds=box)[2] > fitted.nmse(obs, act, [2])[2]
    with pytest.raises(ValueError, match="bounds"):
        fitted.forecast(obs, act, 2, bounds=(hi, lo))


def test_fit_many_fits_each_split_alone(data, fitted):
    both = SPEC.fit_many(list(data))
    alone = [fitted, SPEC.fit(*data[1])]
    for a, b in zip(both, alone, strict=True):
        for x, y in zip(jax.tree.leaves(a.posterior), jax.tree.leaves(b.posterior), strict=True):
            np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-6, atol=1e-9)
    assert not np.allclose(both[0].posterior.alpha, both[1].posterior.alpha)


def test_bad_input_names_the_argument(data, fitted):
    (obs, act), _ = data
    bad = obs.copy()
    bad[0, 3, 1] = np.nan
    with pytest.raises(ValueError, match=r"datasets\[0\]\.obs: contains NaN"):
        SPEC.fit_many([(bad, act)])
    with pytest.raises(ValueError, match=r"datasets\[0\]\.act"):
        SPEC.fit_many([(obs, act[:, :-1])])
    with pytest.raises(ValueError, match=r"datasets\[1\]: shapes"):
        SPEC.fit_many([(obs, act), (obs[:2], act[:2])])
    with pytest.raises(ValueError, match="datasets"):
        SPEC.fit_many([])
    with pytest.raises(ValueError, match="seed"):
        SPEC.fit_many([(obs, act)], seed=-1)
    with pytest.raises(ValueError, match="obs: contains NaN"):
        fitted.forecast(bad, act, 1)
    with pytest.raises(ValueError, match="obs, act: expected D=2"):
        fitted.forecast(obs[..., :1], act, 1)
    with pytest.raises(ValueError, match="act: shape"):
        fitted.forecast(obs, act[:2], 1)
    with pytest.raises(ValueError, match="horizon"):
        fitted.forecast(obs, act, 0)
    with pytest.raises(ValueError, match="horizon"):
        fitted.forecast(obs, act, T)
    with pytest.raises(ValueError, match="horizons"):
        fitted.nmse(obs, act, [1, 0])
    with pytest.raises(ValueError, match="x, u"):
        fitted.predict(obs[:, 0], act[:2, 0])
    for kwargs, name in [({"subset": 1}, "subset"), ({"steps": 0}, "steps"),
                         ({"mean": "zero"}, "mean"), ({"min_noise": 0.0}, "min_noise")]:
        with pytest.raises(ValueError, match=name):
            gp.GP(**kwargs)
