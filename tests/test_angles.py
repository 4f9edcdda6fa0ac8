"""``RARHMM(angles=...)`` on every path that touches an angle: the controller's belief, clipping
after the wrap, the generative model's site, an ensemble in a box of its own period, data
outside [-pi, pi), and with several lags the window of every path (the design, the samplers,
the controller) made continuous, while a spec without angles sees the plain lags. Sections
1-4 and 6 each failed before its fix (found in review). Tiny shapes: a few EM iterations on
2-D rotors whose column 0 wraps into [-pi, pi), or known parameters."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from numpyro.infer import Predictive

import hybrid_ppl as hp


def wrap(a):
    return np.mod(a + np.pi, 2 * np.pi) - np.pi


def rotor(N=3, T=30, seed=0):
    """theta_t = wrap(theta_{t-1} + 0.5 omega_{t-1}), omega a plain column (~2 rad per 6 steps):
    column 0 wraps every few steps."""
    rng = np.random.default_rng(seed)
    A = np.array([[1.0, 0.5], [0.0, 0.95]])
    obs, act = np.zeros((N, T, 2)), rng.uniform(-1, 1, (N, T, 1))
    obs[:, 0] = np.stack([rng.uniform(-np.pi, np.pi, N), rng.uniform(1.5, 2.5, N)], 1)
    for t in range(1, T):
        y = obs[:, t - 1] @ A.T + act[:, t - 1] * np.array([0, 0.2]) + np.array([0, 0.1])
        y += 0.02 * rng.standard_normal((N, 2))
        obs[:, t] = np.stack([wrap(y[:, 0]), y[:, 1]], 1)
    assert np.any(np.abs(np.diff(obs[..., 0], axis=1)) > np.pi)  # it wraps
    return obs, act


@pytest.fixture(scope="module")
def x64():
    hp.enable_x64()


# ---- 1. control.py: the controller's dynamics likelihood uses the raw angle -----------------
def test_controller_belief_with_angles_is_the_models_filter(x64):
    """HybridPolicy scores ``x_t`` itself, not ``x_{t-1} + wrap(x_t - x_{t-1})``: with
    ``actions=True`` its belief must equal ``FitResult.filter`` (as it does without angles)."""
    obs, act = rotor(3, 40)
    spec = hp.RARHMM(2, 2, 1, transitions=hp.transitions.Neural((4,)),
                     controls=hp.LinearFeedback(lags=1), angles=(0,))
    fit = spec.fit(obs, act, num_iters=3, progress=False)
    ctrl = hp.HybridController(fit, actions=True)
    u, _, belief = ctrl.trace(obs)
    log_f = np.asarray(fit.filter(obs, u).log_filtered)
    np.testing.assert_allclose(belief, np.exp(log_f), rtol=1e-8, atol=1e-10)


# ---- 2. forecast.py / predictive.py: wrap, then clip to the training range -----------------
@pytest.fixture(scope="module")
def narrow_fit(x64):
    """An angle that climbs 1.0 -> 2.9 in training (never wraps: training range ~[1, 2.9])."""
    rng = np.random.default_rng(0)
    N, T = 4, 20
    th = 1.0 + 0.1 * np.arange(T)[None] + 0.01 * rng.standard_normal((N, T))
    obs = np.stack([th, rng.standard_normal((N, T))], -1)
    fit = hp.ARHMM(1, 2, 0, angles=(0,)).fit(obs, num_iters=5, progress=False)
    test = np.stack([wrap(2.8 + 0.1 * np.arange(8)), np.zeros(8)], -1)[None]
    return fit, test


def test_forecast_past_pi_is_not_clipped_into_the_training_range(narrow_fit):
    """A forecast that passes pi comes back near -pi (as the data does); the default clip
    (training range widened by its width, ~[-1, 4.8]) is applied after the wrap and pulls it
    to ~-0.95."""
    fit, test = narrow_fit
    free = fit.forecast(test, horizon=4, clip=None)[0, 0, :, 0]
    clipped = fit.forecast(test, horizon=4)[0, 0, :, 0]
    assert free[-1] < -2.9  # the model itself steps over pi
    np.testing.assert_allclose(clipped, free, atol=1e-9)


def test_forecast_draws_past_pi_are_not_clipped_into_the_training_range(narrow_fit):
    fit, test = narrow_fit
    draws = hp.forecast_draws(fit, test, horizon=4, num_samples_per_draw=50, seed=0)
    last = draws[:, 0, 0, -1, 0]  # x_4 from t = 0: near 3.2, i.e. wrapped near -3.08
    assert np.mean(np.abs(wrap(last - 3.2)) < 0.5) > 0.9, np.round(last[:10], 3)


# ---- 3. model.py: the generative model's "x" site is the unwrapped draw ---------------------
def test_predictive_draws_angles_in_range(x64):
    """``Predictive(spec.model, ...)`` (the documented way to draw predictive sequences) must
    return observations, angles in [-pi, pi); the site holds ``x_{t-1} + dx`` instead."""
    obs, act = rotor(3, 30)
    spec = hp.RARHMM(2, 2, 1, transitions=hp.transitions.Neural((4,)), angles=(0,))
    fit = spec.fit(obs, act, num_iters=3, progress=False)
    pooled = spec.design(spec.batch(obs, act)).pooled
    post = {k: jnp.asarray(v)[None] for k, v in fit.params.items()}
    x = np.asarray(Predictive(spec.model, post)(
        jax.random.key(0), num_sequences=3, num_steps=30, act=jnp.asarray(act),
        input_stats=fit.input_stats, pooled=pooled)["x"])
    assert np.all((x[..., 0] >= -np.pi) & (x[..., 0] < np.pi)), (x[..., 0].min(), x[..., 0].max())


# ---- 4. fit/ensemble.py: _circle overrides a periodic box's own range ------------------------
def test_ensemble_mean_stays_in_a_periodic_box_of_its_own_range(x64):
    """Members forecast into the box ``[0, 2 pi)``; their circular mean must too (it comes
    back in [-pi, pi): _circle replaces the box's range of a column it already marks
    periodic)."""
    obs, act = rotor(3, 25)
    spec = hp.RARHMM(2, 2, 1, transitions=hp.transitions.Neural((4,)), angles=(0,))
    ens = hp.fit_ensemble(spec, obs, act, members=2, num_iters=3, progress=False)
    box = (np.array([0.0, -np.inf]), np.array([2 * np.pi, np.inf]), np.array([True, False]))
    pm = np.stack([m.forecast(obs, act, 3, bounds=box) for m in ens.members])
    pe = ens.forecast(obs, act, 3, bounds=box)
    ok = ~np.isnan(pe[..., 0])
    assert np.all((pm[..., 0][:, ok] >= 0) & (pm[..., 0][:, ok] < 2 * np.pi))
    assert np.all((pe[..., 0][ok] >= 0) & (pe[..., 0][ok] < 2 * np.pi))
    ref = np.mod(np.arctan2(np.sin(pm[..., 0]).mean(0), np.cos(pm[..., 0]).mean(0)), 2 * np.pi)
    np.testing.assert_allclose(pe[..., 0][ok], ref[ok], atol=1e-9)


# ---- 5. lags >= 2: the window of lags is made continuous (once refused) ---------------------
def np_window(hist):
    """``hist (..., W, D)`` newest first, column 0 of each older row unwrapped onto the newer."""
    out = np.array(hist, float)
    for i in range(1, out.shape[-2]):
        out[..., i, 0] = out[..., i - 1, 0] + wrap(out[..., i, 0] - out[..., i - 1, 0])
    return out


def test_window_unwraps_each_older_lag_onto_its_newer_neighbour(x64):
    """A path spinning by up to ~2.5 rad per step, wrapped: ``spec.window`` gives it back
    continuous, shifted so that the newest row is as observed; the other column untouched."""
    rng = np.random.default_rng(1)
    th = np.cumsum(rng.uniform(-2.5, 2.5, (5, 4)), 1) + 10.0  # (5, W), newest first
    hist = np.stack([wrap(th), 10 + rng.standard_normal((5, 4))], -1)
    assert np.any(np.abs(np.diff(hist[..., 0], axis=1)) > np.pi)  # the raw lags jump
    spec = hp.ARHMM(1, 2, 0, dynamics=hp.AutoRegressive(lags=4), angles=(0,))
    got = np.asarray(spec.window(jnp.asarray(hist)))
    np.testing.assert_allclose(got[..., 0], th - (th[:, :1] - hist[:, :1, 0]), atol=1e-12)
    np.testing.assert_array_equal(got[..., 0, :], hist[..., 0, :])
    np.testing.assert_array_equal(got[..., 1], hist[..., 1])
    np.testing.assert_allclose(got, np_window(hist), atol=1e-12)


@pytest.mark.parametrize("L", [1, 2])
def test_without_angles_the_features_are_the_plain_lags(x64, L):
    """``angles=()``: the design's features are exactly (bit for bit) the stacked lags of the
    paper's model, and the window is the history itself (so every path is unchanged)."""
    rng = np.random.default_rng(L)
    obs, act = rng.standard_normal((2, 9, 2)), rng.standard_normal((2, 9, 1))
    spec = hp.RARHMM(2, 2, 1, dynamics=hp.AutoRegressive(lags=L),
                     controls=hp.LinearFeedback(lags=L))
    d = spec.design(spec.batch(obs, act))
    X, G = np.zeros((2, 9, 2 * L + 2)), np.zeros((2, 9, 2 * L + 3))
    for t in range(L, 9):
        X[:, t] = np.concatenate([obs[:, t - i] for i in range(1, L + 1)]
                                 + [act[:, t - 1], np.ones((2, 1))], -1)
        G[:, t] = np.concatenate([obs[:, t - i] for i in range(L + 1)] + [np.ones((2, 1))], -1)
    np.testing.assert_array_equal(d.dyn_X, X)
    np.testing.assert_array_equal(d.ctrl_X, G)
    h, u = jnp.asarray(rng.standard_normal((3, L, 2))), jnp.asarray(rng.standard_normal((3, 1)))
    assert spec.window(h) is h
    np.testing.assert_array_equal(spec.dyn_features(h, u), spec.dynamics.features(h, u))
    np.testing.assert_array_equal(spec.ctrl_features(h[:, 0], h), spec.controls.features(
        h[:, 0], h))


# AR(2) of an angle on the circle: dtheta_t on [cos th1, sin th1, cos d2, sin d2, u_{t-1}, 1],
# d2 = theta_{t-2} - theta_{t-1}: dtheta_t = sin(dtheta_{t-1}) + 0.3 u + 0.2 (about 1 rad per step)
W2 = np.array([0.0, 0.0, 0.0, -1.0, 0.3, 0.2])
SD = 0.01


@pytest.fixture(scope="module")
def ar2_rotor(x64):
    """A known AR(2) rotor seen by its angle only, and its draws."""
    spec = hp.ARHMM(1, 1, 1, dynamics=hp.AutoRegressive(lags=2), angles=(0,))
    p = {k: np.asarray(v) for k, v in spec.init_params(jax.random.key(0),
                                                      spec.unit_pooled(SD**2)).items()}
    p.update(dyn_weights=W2[None, None], dyn_cov=np.full((1, 1, 1), SD**2),
             init_weights=np.zeros((1, 1, 1)), init_cov=np.ones((1, 1, 1)))
    fit = hp.FitResult(spec=spec, params={k: jnp.asarray(v) for k, v in p.items()},
                       history=np.zeros(1))
    act = np.random.default_rng(2).uniform(-1, 1, (3, 40, 1))
    return fit, act


def one_step_residuals(x, prev, act):
    """``wrap(x_t - mean_t)`` of the true AR(2) in numpy: ``x (..., D)`` the new states,
    ``prev (..., 2, D)`` their windows as observed, ``act (..., 1)`` u_{t-1}."""
    th1, d2 = prev[..., 0, 0], prev[..., 1, 0] - prev[..., 0, 0]
    feats = np.stack([np.cos(th1), np.sin(th1), np.cos(d2), np.sin(d2), act[..., 0],
                      np.ones_like(th1)], -1)
    return wrap(x[..., 0] - th1 - feats @ W2)


def test_samplers_with_two_lags_unwrap_the_window(ar2_rotor):
    """``FitResult.sample``, ``Predictive(spec.model)`` and ``hp.forecast_draws`` (lags = 2) all
    draw each step around the numpy AR(2) mean of the window on the circle: every residual is
    within 6 noise sd."""
    fit, act = ar2_rotor
    spec = fit.spec
    _, x, _ = fit.sample(seed=0, num_steps=40, num_sequences=3, act=act)
    x = np.asarray(x)
    assert np.sum(np.abs(np.diff(x[..., 0], axis=1)) > np.pi) > 10  # it wraps
    prev = np.stack([x[:, 1:-1], x[:, :-2]], 2)  # (N, T-2, 2, D): x_{t-1}, x_{t-2}
    r = one_step_residuals(x[:, 2:], prev, act[:, 1:-1])
    assert np.abs(r).max() < 6 * SD, np.abs(r).max()

    post = {k: v[None] for k, v in fit.params.items()}
    g = np.swapaxes(np.asarray(Predictive(spec.model, post)(
        jax.random.key(1), num_sequences=3, num_steps=40, act=jnp.asarray(act),
        pooled=spec.unit_pooled(SD**2))["x"])[0], 0, 1)  # the site is (T, N, D)
    assert np.sum(np.abs(np.diff(g[..., 0], axis=1)) > np.pi) > 10
    r = one_step_residuals(g[:, 2:], np.stack([g[:, 1:-1], g[:, :-2]], 2), act[:, 1:-1])
    assert np.abs(r).max() < 6 * SD, np.abs(r).max()

    dr = hp.forecast_draws(fit, x, act, horizon=2, num_samples_per_draw=20, seed=0)
    h1, h2 = dr[:, :, 1:-2, 0], dr[:, :, 1:-2, 1]  # from starts t = 1 .. T-3: x_{t+1}, x_{t+2}
    x_t, x_tm1 = np.broadcast_to(x[:, 1:-2], h1.shape), np.broadcast_to(x[:, :-3], h1.shape)
    u = np.broadcast_to(act, (20,) + act.shape)
    r1 = one_step_residuals(h1, np.stack([x_t, x_tm1], -2), u[:, :, 1:-2])
    r2 = one_step_residuals(h2, np.stack([h1, x_t], -2), u[:, :, 2:-1])
    assert max(np.abs(r1).max(), np.abs(r2).max()) < 6 * SD, (np.abs(r1).max(), np.abs(r2).max())


def test_controller_with_two_lags_unwraps_its_windows(x64):
    """Closed loop, ``lags=2`` dynamics and controls: the design's controller features are
    ``[x_t, x_{t-1}, x_{t-2}, 1]`` with the lags unwrapped onto ``x_t`` in turn; the controller
    replayed over the data takes exactly the numpy action of that window (missing history:
    copies of x_0) and, with ``actions=True``, its belief is the model's filter."""
    obs, act = rotor(2, 30, seed=3)
    spec = hp.RARHMM(2, 2, 1, transitions=hp.transitions.Linear(),
                     dynamics=hp.AutoRegressive(lags=2), controls=hp.LinearFeedback(lags=2),
                     angles=(0,))
    d = spec.design(spec.batch(obs, act))
    rng = np.random.default_rng(0)
    p = {k: np.asarray(v) for k, v in spec.init_params(jax.random.key(0), d.pooled).items()}
    p["ctrl_weights"] = rng.normal(size=p["ctrl_weights"].shape)
    p["dyn_weights"] = p["dyn_weights"] + 0.2 * rng.normal(size=p["dyn_weights"].shape)
    p["trans_weights"] = 0.1 * rng.normal(size=p["trans_weights"].shape)
    p["dyn_cov"], p["ctrl_cov"] = np.tile(0.3 * np.eye(2), (2, 1, 1)), np.full((2, 1, 1), 30.0)
    fit = hp.FitResult(spec=spec, params={k: jnp.asarray(v) for k, v in p.items()},
                       history=np.zeros(1), input_stats=d.input_stats)
    T = obs.shape[1]
    raw = np.stack([obs[:, np.maximum(np.arange(T) - m, 0)] for m in range(3)], 2)  # (N,T,3,D)

    def features(w):  # [x_t, x_{t-1}, x_{t-2}, 1] of windows (N, T, 3, D)
        return np.concatenate([w.reshape(2, T, 6), np.ones((2, T, 1))], -1)

    G = features(np_window(raw))
    np.testing.assert_allclose(d.ctrl_X[:, 2:], G[:, 2:], atol=1e-12)
    ctrl = hp.HybridController(fit, actions=True)
    u, z, belief = ctrl.trace(obs)
    want = np.einsum("ntg,ntug->ntu", G, p["ctrl_weights"][z])
    np.testing.assert_allclose(u, want, rtol=1e-10, atol=1e-12)
    plain = np.einsum("ntg,ntug->ntu", features(raw), p["ctrl_weights"][z])
    assert np.abs(want - plain).max() > 0.1  # the lags do jump on these data
    log_f = np.asarray(fit.filter(obs, u).log_filtered)
    np.testing.assert_allclose(belief, np.exp(log_f), rtol=1e-8, atol=1e-10)
    swapped = fit.params | {"dyn_weights": fit.params["dyn_weights"][::-1]}
    other = np.exp(np.asarray(hp.FitResult(spec=spec, params=swapped, history=np.zeros(1),
                                           input_stats=d.input_stats).filter(obs, u).log_filtered))
    assert np.abs(other - belief).max() > 0.5  # the dynamics decide it too


# ---- 6. angle data outside [-pi, pi) is silently accepted ------------------------------------
def test_angle_data_outside_minus_pi_pi_is_rejected(x64):
    """``angles`` declares columns wrapped into [-pi, pi); data in [0, 2 pi) fit silently and
    every forecast is wrapped to the other convention (NMSE ~6 instead of ~2e-4)."""
    obs, act = rotor(3, 30)
    obs[..., 0] = np.mod(obs[..., 0], 2 * np.pi)
    spec = hp.ARHMM(1, 2, 1, angles=(0,))
    with pytest.raises(ValueError, match="angles"):
        spec.fit(obs, act, num_iters=2, progress=False)


def test_the_systems_box_names_its_angles():
    """``Box.angles``: the periodic columns of a system's limits, what ``angles=`` declares."""
    assert hp.envs.limits("cartpole", "joint").angles == (1,)
    assert hp.envs.limits("pendulum", "joint").angles == (0,)
    assert hp.envs.limits("pendulum", "trig").angles == ()
    spec = hp.RARHMM(2, 4, 1, angles=hp.envs.limits("cartpole", "joint").angles)
    assert spec.angles == (1,) and spec.feature_dim == 5
