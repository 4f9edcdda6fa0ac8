"""Label switching: relabelling permutes every regime axis (a true symmetry of the model), and
NUTS chains started in differently labelled modes agree after relabelling; sampler warnings.
The NUTS run is the session fixture ``three_regimes`` (tests/conftest.py)."""

import dataclasses
import warnings

import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np
import pytest
from numpyro.infer.util import log_density

import hybrid_ppl as hp
from hybrid_ppl.components import GaussianRegression, Linear, LinearFeedback, Neural, Sticky
from hybrid_ppl.fit import fit_nuts
from hybrid_ppl.fit.mcmc import laplace_inverse_mass, sampler_warnings
from hybrid_ppl.fit.relabel import permute_params, relabel_draws, relabel_posterior
from hybrid_ppl.fit.result import regime_axes

# every kind of regime-indexed site: init_*, full and diagonal noise, controls, stationary
# probabilities, recurrent logits, a linear link's rows and a neural link's output layer
SPECS = {
    "neural-closed-loop-diag": hp.RARHMM(
        3, 2, 1, transitions=Neural((4,)), controls=LinearFeedback(lags=1),
        dynamics=hp.AutoRegressive(lags=2, prior=GaussianRegression(noise="diag"))),
    "linear": hp.RARHMM(3, 2, 1, transitions=Linear()),
    "sticky": hp.ARHMM(3, 2, 0, transitions=Sticky(5.0)),
}


def _random_params(spec, rng):
    """Valid parameters with every regime different (a missed regime axis shows up)."""
    out = {}
    for k, v in spec.init_params(jax.random.key(0)).items():
        v = np.asarray(v)
        if k.endswith("_cov"):
            A = 0.3 * rng.normal(size=v.shape)
            out[k] = v + A @ np.swapaxes(A, -1, -2) + 0.1 * np.eye(v.shape[-1])
        elif k.endswith("_var"):
            out[k] = rng.uniform(0.1, 1.0, size=v.shape)
        elif k.endswith("_probs"):
            out[k] = rng.dirichlet(np.ones(v.shape[-1]), size=v.shape[:-1])
        else:
            out[k] = v + rng.normal(size=v.shape)
    return out


@pytest.mark.parametrize("name", list(SPECS))
def test_relabelling_is_a_symmetry_of_the_model(name):
    spec = SPECS[name]
    rng = np.random.default_rng(0)
    params = _random_params(spec, rng)
    obs = np.cumsum(rng.normal(scale=0.3, size=(2, 12, 2)), 1)
    act = rng.uniform(-1, 1, size=(2, 12, 1)) if spec.act_dim else np.zeros((2, 12, 0))
    lengths = np.array([12, 9])
    density = jax.jit(lambda p: log_density(spec.model, (obs, act, lengths), {}, p)[0])
    perm = np.array([2, 0, 1])
    permuted = permute_params(params, perm)
    base = float(density(params))
    assert np.isfinite(base)
    # the permuted parameters have the same density: every regime axis moved together
    assert abs(float(density(permuted)) - base) <= 1e-9 * abs(base)
    # ... and each regime-indexed site matters: leaving any one unpermuted changes it
    indexed = [k for k, v in params.items() if regime_axes(k, v.ndim)]
    assert {"dyn_weights", "init_probs", "init_weights"} <= set(indexed)
    for site in indexed:
        partial = dict(permuted, **{site: params[site]})
        assert abs(float(density(partial)) - base) > 1e-3, site
    # relabelling the permuted copy to the original recovers it exactly
    back, perms = relabel_draws({k: v[None, None] for k, v in permuted.items()}, params)
    np.testing.assert_array_equal(perms[0, 0], np.argsort(perm))
    for k in params:
        np.testing.assert_array_equal(back[k][0, 0], params[k])


def test_neural_output_layer_and_logits_are_regime_axes():
    assert regime_axes("trans_net/out.kernel", 2) == (1,)
    assert regime_axes("trans_net/out.bias", 1) == (0,)
    assert regime_axes("trans_net/hidden_0.kernel", 2) == ()
    assert regime_axes("trans_logits", 2) == (0, 1)
    assert regime_axes("trans_weights", 2) == (0,)


# ---- NUTS from two labellings of one EM fit ---------------------------------------------------
def test_chains_from_permuted_labels_agree_after_relabelling(three_regimes):
    fit, perm, tree = three_regimes["fits"][3], three_regimes["perm"], three_regimes["tree"]
    em = np.asarray(fit.params["dyn_weights"])[:, 0]  # (K, F)
    spread = np.abs(em[:, None] - em[None]).max()
    # fit_nuts relabelled (by default, to the first start): chain 0 kept its labels, every
    # draw of chain 1 was mapped back by the inverse of the permutation it started in
    assert tree.attrs["relabelled"] == 1 and tree.attrs["relabel_permuted_fraction"] == 0.5
    perms = tree["sample_stats"]["relabel_permutation"].values
    assert np.all(perms[0] == np.arange(3)) and np.all(perms[1] == np.argsort(perm))
    W = tree["posterior"]["dyn_weights"].values[:, :, :, 0].copy()  # (chain, draw, K, F)
    after = np.abs(W[0].mean(0) - W[1].mean(0)).max()
    assert after < 0.05 * spread, (after, spread)
    np.testing.assert_allclose(W.mean((0, 1)), em, atol=0.05)
    P = tree["posterior"]["trans_probs"].values  # both axes of the transition matrix moved
    assert np.all(np.diagonal(P.mean(1), axis1=-2, axis2=-1) > 0.7)
    # before relabelling (the raw draws, which the recorded permutations give back exactly)
    # chain 1 sat in the permuted labelling and the chains disagreed
    raw = np.take_along_axis(W, np.argsort(perms, -1)[..., None], axis=2)
    before = np.abs(raw[0].mean(0) - raw[1].mean(0)).max()
    assert before > 0.5 * spread, (before, spread)
    np.testing.assert_allclose(raw[1].mean(0), em[perm], atol=0.05)
    # the DataTree route: relabelled to the permuted copy, every draw moves by perm
    moved = dataclasses.replace(fit, params=permute_params(fit.params, perm))
    again = relabel_posterior(tree, moved)
    assert again.attrs["relabel_permuted_fraction"] == 1.0
    np.testing.assert_array_equal(again["posterior"]["dyn_weights"].values,
                                  tree["posterior"]["dyn_weights"].values[:, :, perm])
    np.testing.assert_array_equal(again["log_likelihood"]["trajectory"].values,
                                  tree["log_likelihood"]["trajectory"].values)
    assert np.array_equal(tree["posterior"]["dyn_weights"].values[:, :, :, 0], W)  # untouched


def test_fit_nuts_warns_when_trees_hit_the_maximum_depth(three_regimes):
    tree = three_regimes["tree"]
    assert tree.attrs["max_tree_depth"] == 2  # the sampling phase's cap
    depth = tree["sample_stats"]["tree_depth"].values
    assert depth.max() <= 2 and np.mean(depth == 2) > 0.1
    hits = [m for m in three_regimes["warnings"] if "maximum tree depth 2" in m]
    assert len(hits) == 1, three_regimes["warnings"]


def test_sampler_warnings_thresholds():
    ok = {"diverging": np.zeros((2, 50), bool), "tree_depth": np.full((2, 50), 4)}
    assert sampler_warnings(ok, 10) == []
    deep = dict(ok, tree_depth=np.where(np.arange(50) < 10, 10, 4)[None].repeat(2, 0))
    (msg,) = sampler_warnings(deep, 10)
    assert "20 of 100 draws (20%) hit the maximum tree depth 10" in msg
    few = dict(ok, tree_depth=np.where(np.arange(50) < 5, 10, 4)[None].repeat(2, 0))
    assert sampler_warnings(few, 10) == []  # exactly 10 %: no warning
    div = dict(ok, diverging=np.eye(2, 50, dtype=bool))
    (msg,) = sampler_warnings(div, 10)
    assert "2 of 100 draws diverged" in msg


def test_bad_input_raises_value_error(three_regimes):
    fit, train, tree = three_regimes["fits"][3], three_regimes["train"], three_regimes["tree"]
    with pytest.raises(ValueError, match="perm"):
        permute_params(fit.params, [0, 0, 1])
    with pytest.raises(ValueError, match="draws"):
        relabel_draws({k: np.asarray(v) for k, v in fit.params.items()}, fit)  # no draw axes
    with pytest.raises(ValueError, match="draws"):
        relabel_draws({"dyn_weights": np.zeros((1, 2, 3, 1, 3))}, fit)  # wrong feature count
    with pytest.raises(ValueError, match="reference"):
        relabel_draws({"dyn_weights": np.zeros((1, 2, 3, 1, 2))}, {"init_probs": np.ones(3)})
    with pytest.raises(ValueError, match="relabel"):
        fit_nuts(fit.spec, train, relabel=True, progress=False)
    with pytest.raises(ValueError, match="num_chains"):
        fit_nuts(fit.spec, train, init=[fit, fit], num_chains=3, progress=False)
    with pytest.raises(ValueError, match="tree"):
        relabel_posterior({"posterior": None}, fit)
    with pytest.raises(ValueError, match="metric"):
        fit_nuts(fit.spec, train, metric="laplace", progress=False)  # no point estimate
    with pytest.raises(ValueError, match="metric"):
        fit_nuts(fit.spec, train, init=fit, metric="laplace", dense_mass=True, progress=False)
    with pytest.raises(ValueError, match="metric"):
        fit_nuts(fit.spec, train, init=fit, metric="fisher", progress=False)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        relabel_posterior(tree, fit)  # relabels quietly


def test_laplace_metric_is_the_inverse_hessian_in_numpyros_flattening():
    """On a quadratic potential over a dict of sites the Laplace metric is the inverse of its
    matrix, in the order ``ravel_pytree`` (and so NumPyro's NUTS) flattens the dict; a negative
    or zero curvature is floored so the metric stays positive definite."""
    rng = np.random.default_rng(0)
    B = rng.normal(size=(5, 5))
    A = B @ B.T + 0.5 * np.eye(5)
    m = {"b_site": np.array([0.3, -1.0]), "a_site": np.array([[2.0], [1.0], [0.5]])}
    flat_m, _ = jax.flatten_util.ravel_pytree(m)
    assert np.allclose(flat_m, [2.0, 1.0, 0.5, 0.3, -1.0])  # sorted keys: a_site first

    def quadratic(u):
        r = jax.flatten_util.ravel_pytree(u)[0] - flat_m
        return 0.5 * r @ A @ r

    off = jax.tree.map(lambda v: v + 0.7, m)  # the Hessian of a quadratic is the same anywhere
    np.testing.assert_allclose(laplace_inverse_mass(quadratic, off), np.linalg.inv(A),
                               rtol=1e-9, atol=1e-12)
    saddle = lambda u: quadratic(u) - 2.0 * jnp.sum(u["a_site"]) ** 2  # noqa: E731
    M = np.asarray(laplace_inverse_mass(saddle, m))
    lam = np.linalg.eigvalsh(M)
    assert np.all(lam > 0) and lam.max() / lam.min() > 1e6  # floored, not flipped


def test_fit_nuts_with_the_laplace_metric(three_regimes):
    """``metric="laplace"`` samples with the dense metric fixed (recorded in ``attrs``): no
    divergence, and the draws stay at the EM fit's well-separated regimes."""
    fit, train = three_regimes["fits"][3], three_regimes["train"]
    tree = fit_nuts(fit.spec, train, init=fit, metric="laplace", num_warmup=30, num_samples=30,
                    progress=False)
    assert tree.attrs["metric"] == "laplace" and three_regimes["tree"].attrs["metric"] == "adapt"
    assert np.all(np.isfinite(tree["sample_stats"]["energy"].values))
    assert not tree["sample_stats"]["diverging"].values.any()
    W = tree["posterior"]["dyn_weights"].values[..., 0, 1]  # offsets: around -3, 0, 3
    np.testing.assert_allclose(np.median(W, axis=(0, 1)), fit.params["dyn_weights"][:, 0, 1],
                               atol=0.2)
