"""The component contract (:mod:`hybrid_ppl.components.base`) and the two components added
through it without touching the model or the fitters:

* :class:`~hybrid_ppl.components.SourceRecurrent` (source-dependent recurrent link, per-step
  pairwise statistics, L-BFGS M-step);
* :class:`~hybrid_ppl.components.StudentTAutoRegressive` (Student-t AR noise, EM with latent
  scale weights).

For each: parameter recovery from data that ``FitResult.sample`` drew from a known model of
that type, a non-decreasing EM objective, and the library's marginal likelihood against brute
force over all K^T regime paths written from the equations (numpy / scipy densities). The
Student-t fit must also shrug off gross outliers that drag the Gaussian fit away.
"""

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from numpyro.infer import Predictive
from scipy.stats import multivariate_normal, multivariate_t

import hybrid_ppl as hp
from hybrid_ppl.components import (
    AutoRegressive,
    ControlsComponent,
    DynamicsComponent,
    InitialStateComponent,
    LinearFeedback,
    SourceRecurrent,
    Stationary,
    StudentTAutoRegressive,
    TransitionsComponent,
)
from hybrid_ppl.fit.result import regime_axes

K, D = 2, 2


def _rot(a, r=0.9):
    return r * np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])


def _dyn_weights(U=0, L=1):
    """Two spirals towards different points (regime 0 towards (-1, 0.5), 1 towards (1, -0.5))."""
    W = []
    for k, a in enumerate([0.3, -0.4]):
        c = np.array([1.0, -0.5]) * (1 if k else -1)
        A = [_rot(a)] + [np.zeros((D, D))] * (L - 1)
        B = np.full((D, U), 0.2 * (k - 0.5))
        W.append(np.concatenate(A + [B, ((np.eye(D) - _rot(a)) @ c)[:, None]], 1))
    return np.stack(W)


def _truth(spec, **sites):
    template = spec.init_params(jax.random.key(0), spec.unit_pooled(1e-2))
    p = {k: np.asarray(v) for k, v in template.items()}
    p.update(init_weights=np.zeros((K, D, 1)), init_cov=np.tile(np.eye(D), (K, 1, 1)),
             init_probs=np.full(K, 1 / K), **sites)
    return hp.FitResult(spec=spec, params=p, history=np.zeros(1))


def _match(fit_w, true_w):
    """The permutation of the fitted regimes that best matches the true dynamics weights."""
    return list(min(itertools.permutations(range(K)),
                    key=lambda p: np.abs(fit_w[list(p)] - true_w).sum()))


# the link: from 0 it leaves towards 1 where x_0 is large, from 1 towards 0 where x_1 is small
LINK = {"trans_logits": np.log(np.array([[0.9, 0.1], [0.1, 0.9]])),
        "trans_source_weights": np.array([[[0.0, 0.0], [3.0, 0.0]],
                                          [[0.0, -3.0], [0.0, 0.0]]])}


T_SCALE = np.stack([0.01 * np.eye(D), np.array([[0.02, 0.005], [0.005, 0.01]])])


@pytest.fixture(scope="module")
def both_fit():
    """Both new components in one known model (one compilation for the two): the
    source-dependent link LINK and Student-t dynamics (nu = 3); 12 x 100 steps drawn by
    ``FitResult.sample``, then ``spec.fit`` from k-means."""
    spec = hp.RARHMM(K, D, transitions=SourceRecurrent(), dynamics=StudentTAutoRegressive(
        dof=3.0, prior=hp.GaussianRegression(noise_scale=1e-4)))
    truth = _truth(spec, dyn_weights=_dyn_weights(), dyn_cov=T_SCALE, **LINK)
    _, obs, _ = truth.sample(0, 100, 12)
    return truth, obs, spec.fit(obs, num_iters=40, seed=0, progress=False)


def test_every_component_follows_its_role():
    for c in (hp.InitialState(),):
        assert isinstance(c, InitialStateComponent)
    for c in (Stationary(), hp.components.Neural(), hp.components.Linear(), SourceRecurrent()):
        assert isinstance(c, TransitionsComponent) and c.pairwise in ("summed", "per_step")
    for c in (AutoRegressive(), StudentTAutoRegressive()):
        assert isinstance(c, DynamicsComponent)
    assert isinstance(LinearFeedback(), ControlsComponent)
    assert SourceRecurrent.pairwise == "per_step" and Stationary.pairwise == "summed"
    spec = hp.RARHMM(K, D, transitions=SourceRecurrent(), dynamics=StudentTAutoRegressive())
    assert spec.pairwise == "per_step"
    assert spec.m_steps == {"initial": "closed form", "transitions": "gradient (L-BFGS)",
                            "dynamics": "closed form (Student-t scale weights, 3 reweightings)"}
    # the new site's regime axes (source and destination) are what a relabelling permutes
    assert regime_axes("trans_source_weights", 3) == (0, 1)
    with pytest.raises(ValueError, match="dof"):
        StudentTAutoRegressive(dof=0.0)


def test_source_link_recovers_the_transition_probabilities(both_fit):
    truth, obs, fit = both_fit
    perm = _match(np.asarray(fit.params["dyn_weights"]), truth.params["dyn_weights"])
    inputs = obs[:, :-1]
    P_true = np.exp(np.asarray(truth.spec.transitions.log_trans(
        truth.params, truth.input_stats(inputs))))
    P_fit = np.exp(np.asarray(fit.spec.transitions.log_trans(
        fit.params, fit.input_stats(inputs))))[..., perm, :][..., perm]
    err = np.abs(P_fit - P_true)  # (N, T-1, K, K)
    assert err.mean() < 0.04 and np.quantile(err, 0.9) < 0.1, (err.mean(), np.quantile(err, 0.9))
    # what drives leaving a regime depends on the source (x_0 out of 0, x_1 out of 1): the
    # log-odds slopes of leaving, per unit of x (the fit's weights act on standardised inputs)
    W = np.asarray(fit.params["trans_source_weights"])[perm][:, perm] \
        / np.asarray(fit.input_stats.scale)
    slopes = np.stack([W[0, 1] - W[0, 0], W[1, 0] - W[1, 1]])  # true: (3, 0) and (0, -3)
    norms = np.linalg.norm(slopes, axis=1)
    assert np.all((norms > 2.0) & (norms < 4.0)), slopes
    assert slopes[0, 0] / norms[0] > 0.8 and -slopes[1, 1] / norms[1] > 0.8, slopes


def test_student_t_dynamics_recover_weights_and_scale(both_fit):
    truth, obs, fit = both_fit
    perm = _match(np.asarray(fit.params["dyn_weights"]), truth.params["dyn_weights"])
    err = np.abs(np.asarray(fit.params["dyn_weights"])[perm] - truth.params["dyn_weights"])
    scale = np.asarray(fit.params["dyn_cov"])[perm]
    print("weights", err.max(), "scale", np.abs(scale - T_SCALE).max())
    assert err.max() < 0.03
    np.testing.assert_allclose(scale, T_SCALE, atol=0.2 * 0.02)


def test_em_objective_is_non_decreasing(both_fit):
    h = both_fit[2].history
    assert len(h) > 5 and h[-1] > h[0]
    assert np.all(np.diff(h) >= -1e-9 * np.abs(h[1:])), np.min(np.diff(h))


def _brute_force(fit, obs, act, dof):
    """log sum_z p(x, z | u, theta) over all K^T paths, from the equations: softmax of
    R_ij + W_ij . v for the link, scipy's multivariate t for the dynamics."""
    spec, p = fit.spec, {k: np.asarray(v) for k, v in fit.params.items()}
    L, T = spec.dynamics.lags, obs.shape[0]
    v = (np.concatenate([obs[:-1], act[:-1]], -1) - np.asarray(fit.input_stats.loc)) \
        / np.asarray(fit.input_stats.scale)
    logits = p["trans_logits"][None] + np.einsum("tp,ijp->tij", v, p["trans_source_weights"])
    log_T = logits - np.log(np.exp(logits).sum(-1, keepdims=True))
    total = []
    for z in itertools.product(range(K), repeat=T):
        lp = np.log(p["init_probs"][z[0]])
        for t in range(T):
            k = z[t]
            if t > 0:
                lp += log_T[t - 1, z[t - 1], k]
            if t < L:
                lp += multivariate_normal(p["init_weights"][k, :, 0], p["init_cov"][k]).logpdf(
                    obs[t])
            else:
                X = np.concatenate([obs[t - l] for l in range(1, L + 1)] + [act[t - 1], [1.0]])
                lp += multivariate_t(p["dyn_weights"][k] @ X, p["dyn_cov"][k], df=dof).logpdf(
                    obs[t])
        total.append(lp)
    return np.logaddexp.reduce(total)


def test_marginal_likelihood_matches_enumeration():
    """Both new components in one tiny spec (K = 2, T = 6, lags 2, an input)."""
    U, L, dof = 1, 2, 2.5
    spec = hp.RARHMM(K, D, U, transitions=SourceRecurrent(),
                     dynamics=StudentTAutoRegressive(lags=L, dof=dof))
    rng = np.random.default_rng(3)
    template = spec.init_params(jax.random.key(0), spec.unit_pooled(1e-2))
    p = {k: np.asarray(v) for k, v in template.items()}
    p.update(dyn_weights=_dyn_weights(U, L) + 0.1 * rng.normal(size=(K, D, L * D + U + 1)),
             dyn_cov=np.stack([0.05 * np.eye(D), np.array([[0.1, 0.03], [0.03, 0.06]])]),
             init_weights=rng.normal(size=(K, D, 1)), init_cov=np.tile(np.eye(D), (K, 1, 1)),
             init_probs=np.array([0.3, 0.7]), trans_logits=rng.normal(size=(K, K)),
             trans_source_weights=2 * rng.normal(size=(K, K, D + U)))
    stats = hp.data.Standardization(jnp.asarray(rng.normal(size=D + U)),
                                    jnp.asarray(rng.uniform(0.5, 2, size=D + U)),
                                    jnp.full(D + U, -np.inf), jnp.full(D + U, np.inf))
    fit = hp.FitResult(spec=spec, params=p, history=np.zeros(1), input_stats=stats)
    obs, act = rng.normal(size=(2, 6, D)), rng.normal(size=(2, 6, U))
    got = np.asarray(fit.log_likelihood(obs, act))
    want = [_brute_force(fit, obs[n], act[n], dof) for n in range(2)]
    np.testing.assert_allclose(got, want, rtol=1e-10)
    # the density the generative step draws from is the one the filter evaluates
    X = spec.design(spec.batch(obs, act)).dyn_X[:, L:]
    mean = spec.dynamics.mean(p, X)
    law = spec.dynamics.distribution(p, mean, jnp.asarray(p["dyn_cov"]))
    np.testing.assert_allclose(law.log_prob(jnp.asarray(obs)[:, L:, None]),
                               spec.dynamics.log_lik(p, X, jnp.asarray(obs)[:, L:]), rtol=1e-12)


def _excess_kurtosis(spec, p, z, x):
    """Of the whitened residuals of the true dynamics along regime path z (steps t >= 1)."""
    z, x = np.asarray(z), np.asarray(x)
    mean = np.asarray(spec.dynamics.mean(p, spec.design(spec.batch(x)).dyn_X))[:, 1:]
    resid = x[:, 1:] - np.take_along_axis(mean, z[:, 1:, None, None], 2)[:, :, 0]
    chol = np.linalg.cholesky(np.asarray(p["dyn_cov"]))[z[:, 1:]]  # (N, T-1, D, D)
    r = np.linalg.solve(chol, resid[..., None])[..., 0].ravel()
    return np.mean(r**4) / np.mean(r**2) ** 2 - 3


def test_student_t_samplers_draw_heavy_tails(both_fit):
    """``FitResult.sample`` and the generative ``spec.model`` (``numpyro.infer.Predictive``)
    both draw t noise: the whitened residuals of the true dynamics show the t's heavy tails
    (excess kurtosis infinite for nu = 3; 0 for Gaussian noise)."""
    truth, obs, _ = both_fit
    spec, p = truth.spec, truth.params
    z, x, _ = truth.sample(7, 100, 12)  # the fixture's shapes: nothing to compile
    post = {k: jnp.asarray(v)[None] for k, v in p.items()}

    @jax.jit
    def draw(key, post):
        return Predictive(spec.model, posterior_samples=post)(
            key, num_sequences=12, num_steps=100,
            pooled=spec.unit_pooled())

    out = draw(jax.random.key(0), post)
    zg, xg = (np.swapaxes(np.asarray(out[k][0]), 0, 1) for k in ("z", "x"))
    kurt = _excess_kurtosis(spec, p, z, x), _excess_kurtosis(spec, p, zg, xg)
    print("excess kurtosis", kurt)
    assert min(kurt) > 2.0, kurt


def test_student_t_em_shrugs_off_outliers_the_gaussian_does_not():
    """One regime, x_t = 0.8 x_{t-1} + 0.5 + N(0, 0.1^2), 5 x 200 steps; 6 of them shifted by
    +-3 (30 SD). The Gaussian fit's AR coefficient moves by > 0.1, the Student-t EM's (nu = 4)
    by under a tenth of that, on the same data. (With one regime the Gaussian EM is its
    closed-form M-step on all dynamics steps, so that is what is computed for it.)"""
    rng = np.random.default_rng(0)
    x = np.zeros((5, 200, 1))
    x[:, 0] = 2.5
    for t in range(1, 200):
        x[:, t] = 0.8 * x[:, t - 1] + 0.5 + 0.1 * rng.normal(size=(5, 1))
    bad = x.copy()
    for n, t in [(0, 50), (1, 120), (2, 30), (3, 170), (4, 90), (4, 150)]:
        bad[n, t] += 3.0 * (1 if t % 20 else -1)

    def gaussian(data):
        spec = hp.ARHMM(1, 1)
        d = spec.design(spec.batch(data))
        w = d.dyn_mask[..., None].astype(float)
        return float(spec.dynamics.m_step(w, d.dyn_X, d.obs, d.pooled)["dyn_weights"][0, 0, 0])

    spec = hp.ARHMM(1, 1, dynamics=StudentTAutoRegressive(dof=4.0))
    t_clean, t_bad = (float(spec.fit(a, num_iters=30, progress=False)
                            .params["dyn_weights"][0, 0, 0]) for a in (x, bad))
    g_clean, g_bad = gaussian(x), gaussian(bad)
    print("gaussian", g_clean, g_bad, "student-t", t_clean, t_bad)
    assert abs(g_clean - 0.8) < 0.02 and abs(t_clean - 0.8) < 0.02
    assert abs(g_bad - g_clean) > 0.1, (g_clean, g_bad)
    assert abs(t_bad - t_clean) < 0.1 * abs(g_bad - g_clean), (t_clean, t_bad)


def test_new_components_save_and_load(both_fit, tmp_path):
    _, obs, fit = both_fit
    fit.save(tmp_path / "f.npz")
    back = hp.FitResult.load(tmp_path / "f.npz")
    assert back.spec == fit.spec and back.m_steps == fit.m_steps
    np.testing.assert_allclose(back.log_likelihood(obs), fit.log_likelihood(obs), rtol=1e-12)


def test_forecast_draws_refuses_a_noise_law_it_does_not_sample(both_fit):
    """``hp.forecast_draws`` adds Gaussian noise; for Student-t dynamics its bands would be too
    narrow, so it says so instead of returning them."""
    _, obs, fit = both_fit
    with pytest.raises(ValueError, match="model: forecast_draws adds Gaussian"):
        hp.forecast_draws(fit, obs[:1], horizon=2, num_samples_per_draw=2)
