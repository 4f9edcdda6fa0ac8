"""Priors a user extends without touching library code: a regression block's weight prior
(``GaussianRegression.sample_weights``) or a link's weight prior (``Recurrent.weight_prior``)
replaced by any NumPyro distribution. EM keeps the closed form where the prior is conjugate and
maximises the block by L-BFGS steps otherwise, and says so."""

import logging

import jax
import jax.numpy as jnp
import numpy as np
import numpyro
import numpyro.distributions as dist
import pytest
from scipy import stats

import hybrid_ppl as hp
from hybrid_ppl.components.regression import gradient_m_step
from hybrid_ppl.components.transitions import Recurrent

hp.enable_x64()

RELATIVE = dict(noise_scale=None, noise_dof=24.0)  # the dynamics' default noise prior


class SharedMean(hp.GaussianRegression):
    """Regimes shrunk towards a shared mean: ``W_k ~ N(M, spread^2)``, ``M ~ N(0, 10^2)``."""

    spread = 0.01

    def sample_weights(self, prefix, shape, noise_tril, pooled=None):
        K, D, F = shape
        mean = numpyro.sample(f"{prefix}_shared_mean",
                              dist.Normal(0.0, 10.0).expand([D, F]).to_event(2))
        return numpyro.sample(f"{prefix}_weights",
                              dist.Normal(mean, self.spread).expand([K, D, F]).to_event(3))


class HandWritten(hp.GaussianRegression):
    """The conjugate prior itself, but overridden: EM must take the gradient route."""

    def sample_weights(self, prefix, shape, noise_tril, pooled=None):
        return super().sample_weights(prefix, shape, noise_tril, pooled)


class LaplaceLink(Recurrent):
    """A heavier-tailed, sparsity-inducing prior on every link weight."""

    def weight_prior(self):
        return dist.Laplace(0.0, 0.01)


@pytest.fixture(scope="module")
def data():
    """Six sequences of 100 steps from a known 2-regime, 2-D AR-HMM."""
    params = {"init_probs": np.ones(2) / 2, "init_weights": np.zeros((2, 2, 1)),
              "init_cov": np.tile(np.eye(2), (2, 1, 1)),
              "trans_probs": np.array([[0.95, 0.05], [0.05, 0.95]]),
              "dyn_weights": np.array([[[0.9, 0.1, 0.5], [-0.1, 0.9, 0.0]],
                                       [[0.7, -0.3, -0.5], [0.3, 0.7, 0.2]]]),
              "dyn_cov": np.tile(0.01 * np.eye(2), (2, 1, 1))}
    truth = hp.FitResult(spec=hp.ARHMM(2, 2), params=params, history=np.zeros(1))
    return truth.sample(0, 100, 6)[1]


def _spec(prior):
    return hp.ARHMM(2, 2, dynamics=hp.AutoRegressive(prior=prior))


def test_routes_follow_conjugacy():
    assert hp.GaussianRegression().conjugate and not SharedMean().conjugate
    assert not HandWritten().conjugate
    routes = _spec(SharedMean(**RELATIVE)).m_steps
    assert routes["dynamics"].startswith("gradient") and "SharedMean" in routes["dynamics"]
    assert routes["initial"] == routes["transitions"] == "closed form"
    assert hp.RARHMM(2, 2).m_steps["transitions"] == "gradient (Adam)"
    assert set(_spec(hp.GaussianRegression()).m_steps.values()) == {"closed form"}


def test_the_gradient_m_step_finds_the_closed_form_map(data):
    """From a perturbed start (and no closed-form hint), L-BFGS reaches the conjugate MAP of
    random responsibilities, so the gradient route maximises the same objective."""
    prior = HandWritten(**RELATIVE)
    spec = _spec(prior)
    d = spec.design(spec.batch(data))
    w = jax.random.dirichlet(jax.random.key(1), jnp.ones(2), d.obs.shape[:2]) \
        * d.dyn_mask[..., None]
    exact = prior._closed_form("dyn", w, d.dyn_X, d.obs, d.pooled)
    start = {"dyn_weights": exact["dyn_weights"] + 0.05, "dyn_cov": 3.0 * exact["dyn_cov"]}
    params = {**spec.init_params(jax.random.key(0), d.pooled), **start}
    step = jax.jit(gradient_m_step, static_argnums=(0, 1))
    got = step(prior, "dyn", params, w, d.dyn_X, d.obs, d.pooled, start)
    for k in exact:
        np.testing.assert_allclose(got[k], exact[k], rtol=1e-5, atol=1e-9, err_msg=k)


def test_a_hierarchical_prior_shrinks_the_regimes_together_and_em_says_so(data, caplog):
    """(The conjugate prior's EM fit of these data recovers the true regime gap, 0.40, to 1 %.)"""
    spec = _spec(SharedMean(**RELATIVE))
    unit = spec.unit_pooled(1e-4)
    init = spec.init_params(jax.random.key(0), unit)
    assert init["dyn_shared_mean"].shape == (2, 3)  # a site only the subclass has
    with caplog.at_level(logging.INFO, logger="hybrid_ppl"):
        fit = spec.fit(data, num_iters=30, progress=False)
    assert "dynamics: gradient (L-BFGS: the SharedMean prior is not conjugate)" in caplog.text
    assert fit.m_steps["dynamics"].startswith("gradient")
    h = fit.history
    assert np.all(np.diff(h) >= -1e-9 * np.abs(h[1:])), np.diff(h).min()  # still monotone
    W = np.asarray(fit.params["dyn_weights"])
    gap = np.abs(W[0] - W[1]).mean()
    assert gap < 0.2, gap  # regimes pulled together (the truth: 0.40)
    np.testing.assert_allclose(fit.params["dyn_shared_mean"], W.mean(0), atol=1e-3)
    # the prior is the NumPyro model's: log p(theta) moves by the Normal(M, spread) density
    M = np.asarray(fit.params["dyn_shared_mean"])
    moved = {**fit.params, "dyn_weights": W + 0.003}
    want = stats.norm.logpdf(W + 0.003, M, 0.01).sum() - stats.norm.logpdf(W, M, 0.01).sum()
    got = float(spec.log_prior(moved, unit) - spec.log_prior(fit.params, unit))
    assert got == pytest.approx(want, rel=1e-9)


def test_a_link_weight_prior_goes_through_random_flax_module():
    """The network's weights take the overridden prior (EM's Adam M-step climbs whatever the
    model's log density is)."""
    K, P = 2, 2
    heavy = LaplaceLink(kind="neural", hidden=(4,))
    params = heavy.init(jax.random.key(0), K, P)
    net = {k: v for k, v in params.items() if k.startswith("trans_net")}
    log_prior = lambda t: numpyro.infer.util.log_density(  # noqa: E731
        lambda: t.sample(K, P), (), {}, params)[0]
    want = sum(stats.laplace.logpdf(np.asarray(v), 0, 0.01).sum()
               - stats.norm.logpdf(np.asarray(v), 0, 1.0).sum() for v in net.values())
    assert float(log_prior(heavy) - log_prior(Recurrent(kind="neural", hidden=(4,)))) \
        == pytest.approx(want, rel=1e-9)

