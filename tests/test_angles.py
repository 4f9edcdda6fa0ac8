"""``RARHMM(angles=...)`` on every path that touches an angle: the controller's belief, clipping
after the wrap, the generative model's site, an ensemble in a box of its own period, the lags
it supports, data outside [-pi, pi). Each test failed before its fix (found in review). Tiny
shapes: a few EM iterations on 2-D rotors whose column 0 wraps into [-pi, pi)."""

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


# ---- 5. lags >= 2: refused (an older lag of an angle would still jump by 2 pi) ---------------
def test_angles_need_one_lag(x64):
    """With ``lags=2`` the target would be unwrapped onto x_{t-1} but the feature x_{t-2}
    would still be the wrapped angle, so the regression would see the jump again: refused,
    naming ``angles``."""
    with pytest.raises(ValueError, match="angles: supported with lags=1"):
        hp.ARHMM(1, 2, 0, dynamics=hp.AutoRegressive(lags=2), angles=(0,))


# ---- 6. angle data outside [-pi, pi) is silently accepted ------------------------------------
def test_angle_data_outside_minus_pi_pi_is_rejected(x64):
    """``angles`` declares columns wrapped into [-pi, pi); data in [0, 2 pi) fit silently and
    every forecast is wrapped to the other convention (NMSE ~6 instead of ~2e-4)."""
    obs, act = rotor(3, 30)
    obs[..., 0] = np.mod(obs[..., 0], 2 * np.pi)
    spec = hp.ARHMM(1, 2, 1, angles=(0,))
    with pytest.raises(ValueError, match="angles"):
        spec.fit(obs, act, num_iters=2, progress=False)
