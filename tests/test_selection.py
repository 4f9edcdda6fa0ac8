"""Model selection over K on data simulated from a known K=3 model (the session fixture
``three_regimes``, tests/conftest.py): held-out likelihood and BIC pick it; LOO / WAIC over
sequences from its NUTS posterior are finite and consistent, and PSIS-LOO from NUTS posteriors
for K = 2, 3, 4 picks it."""

import dataclasses
import math
import warnings

import arviz as az
import numpy as np
import pytest
from scipy.special import logsumexp

import hybrid_ppl as hp
from hybrid_ppl.fit import fit_nuts
from hybrid_ppl.fit.relabel import permute_params
from hybrid_ppl.selection import (
    Comparison,
    compare_models,
    num_free_params,
    plot_comparison,
    posterior_scores,
    waic,
)


def _fits(three_regimes):
    return {f"K={K}": fit for K, fit in three_regimes["fits"].items()}


def test_held_out_likelihood_and_bic_pick_the_true_number_of_regimes(three_regimes, tmp_path):
    truth, train, test = (three_regimes[k] for k in ("truth", "train", "test"))
    fits = _fits(three_regimes)
    table = compare_models(fits, train, test_obs=test)
    held = {r.num_states: r.test_loglik_per_step for r in table.rows}
    bic = {r.num_states: r.bic for r in table.rows}
    assert held[3] > held[2] + 0.1 and held[3] > held[1] + 0.1, held
    assert held[4] < held[3] + 0.02, held  # a fourth regime buys (almost) nothing held out
    assert table.best("bic") == "K=3" and bic[4] > bic[3] + 10, bic
    truth_per_step = truth.log_likelihood(test).sum() / test.shape[0] / test.shape[1]
    assert abs(held[3] - truth_per_step) < 0.05, (held[3], truth_per_step)
    # the table's own numbers
    r3 = table["K=3"]
    assert r3.train_steps == 400 and r3.num_params == fits["K=3"].num_params == 18
    assert r3.train_loglik == pytest.approx(fits["K=3"].log_likelihood(train).sum())
    assert r3.bic == pytest.approx(r3.num_free * math.log(400) - 2 * r3.train_loglik)
    assert r3.loo is None and r3.waic is None
    md = table.to_markdown()
    assert md.count("\n") == 2 + 4 and "| K=3 |" in md and "**" in md and "loo" not in md
    fig = plot_comparison(table, tmp_path / "k.png")
    assert (tmp_path / "k.png").stat().st_size > 1000 and len(fig.axes) == 2
    # Datasets are taken as they are (a model without inputs ignores their empty actions)
    as_data = [hp.envs.Dataset(obs=x, act=np.zeros(x.shape[:2] + (0,)), state=x)
               for x in (train, test)]
    same = compare_models(fits, as_data[0], test_obs=as_data[1])
    assert same.to_dicts() == table.to_dicts()
    # ... and so are its all-zero actions, which is how the bouncing ball's Datasets come
    zero = [hp.envs.Dataset(obs=x, act=np.zeros(x.shape[:2] + (1,)), state=x)
            for x in (train, test)]
    assert compare_models(fits, zero[0], test_obs=zero[1]).to_dicts() == table.to_dicts()


def test_num_free_params_counts_the_unconstrained_dimension(three_regimes):
    for K, fit in three_regimes["fits"].items():  # a simplex of K counts K-1, a 1x1 cov 1
        # init probs, means, variances; transition rows; dynamics weights, variances
        assert num_free_params(fit.spec) == (K - 1) + K + K + K * (K - 1) + 2 * K + K
    spec = hp.RARHMM(2, 2, 1, transitions=hp.components.Linear())
    # init 1 + 4 + 6, logits 4, link weights 2 x 3, dynamics 2 x 2 x 4 + 2 x 3
    assert num_free_params(spec) == 1 + 4 + 6 + 4 + 6 + 16 + 6


def test_loo_and_waic_over_sequences_from_the_posterior(three_regimes, tmp_path):
    train, test, tree = three_regimes["train"], three_regimes["test"], three_regimes["tree"]
    fits = _fits(three_regimes)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # ArviZ: high Pareto k, 4 sequences
        table = compare_models({"K=2": fits["K=2"], "K=3": (fits["K=3"], tree)}, train,
                               test_obs=test)
    r = table["K=3"]
    for v in (r.loo, r.loo_se, r.p_loo, r.pareto_k_max, r.waic, r.waic_se, r.p_waic):
        assert v is not None and np.isfinite(v)
    ll = tree["log_likelihood"]["trajectory"].values.reshape(-1, 4)
    lppd = np.sum(np.log(np.mean(np.exp(ll - ll.max(0)), 0)) + ll.max(0))
    assert r.loo < lppd and r.waic < lppd  # both subtract a positive complexity term
    assert 0 < r.p_waic < 2 * r.num_free and 0 < r.p_loo < 2 * r.num_free
    assert abs(r.loo - r.waic) < 0.1 * abs(r.loo)
    assert table["K=2"].loo is None and table.best("loo") == "K=3"
    md = table.to_markdown()
    assert "| loo |" in md and "—" in md
    assert len(table.plot(tmp_path / "k.png").axes) == 3


def test_psis_loo_over_sequences_picks_the_true_number_of_regimes(three_regimes):
    """PSIS-LOO over sequences, from NUTS posteriors for K = 2, 3, 4 on the fixture's 4 x 100
    training steps of the known K = 3 model (K = 3: the fixture's run; K = 2, 4: the same
    settings), picks K = 3; and its values are the leave-one-sequence-out importance-sampling
    estimate from these draws, so it is neither a MAP or in-sample score nor taken over another
    axis.

    Robustness, measured before settling this design (a throwaway script: this model, 4 x 100
    training steps, these NUTS settings, 2-core machine). On this dataset, five NUTS seeds all
    ranked K = 3 first, by 2.3-7.8 nats over K = 4 (3.6 with the seed used here) and by 175-179
    over K = 2. Over data seeds 1-11 (EM with 8 restarts x 100 iterations), EM missed the
    3-regime optimum on seeds 3 and 4 (its K = 3 fit was 125 nats below the truth, and LOO then
    rightly prefers the K = 4 fit). On 7 of the other 9, LOO ranked K = 3 first (by 0.6-12.1
    nats); on seeds 5 and 10 it ranked K = 4 first, by 2.1 and 1.2 nats. With trees capped at
    depth 5 instead of 2, it ranked K = 3 first on 9 of 10 (seeds 0-11). Telling K = 3 from a
    fourth, redundant regime is the hard part (a few nats), and it is not certain on every
    draw. PSIS and the raw importance-sampling LOO agreed within 0.4 nats here and within 2.1 on
    every other seed. On most seeds the MAP log-likelihood ranks K = 4 first, but not on this
    one, where in-sample scores also rank K = 3 first; so it is the agreement with importance
    sampling and the positive p_loo that pin the computation down. Pareto k is above 0.7 (4
    sequences), so the LOO estimates themselves are rough.
    """
    train, fits, nuts = three_regimes["train"], three_regimes["fits"], three_regimes["nuts"]
    trees = {3: three_regimes["tree"]}
    for K in (2, 4):  # two chains, the EM fit and a relabelled copy, as the fixture's K = 3
        moved = dataclasses.replace(
            fits[K], params=permute_params(fits[K].params, np.roll(np.arange(K), -1)))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", hp.SamplerWarning)  # the depth cap of 2
            trees[K] = fit_nuts(fits[K].spec, train, init=[fits[K], moved], progress=False,
                                **nuts)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # ArviZ: high Pareto k, 4 sequences
        table = compare_models({f"K={K}": (fits[K], trees[K]) for K in (2, 3, 4)}, train)
    loo = {r.num_states: r.loo for r in table.rows}
    assert table.best("loo") == "K=3", loo
    assert loo[3] > loo[2] + 100, loo  # two regimes cannot explain three levels
    for r in table.rows:  # the raw importance-sampling LOO over sequences of the same draws
        ll = trees[r.num_states]["log_likelihood"]["trajectory"].values.reshape(-1, 4)
        is_loo = float(np.sum(math.log(ll.shape[0]) - logsumexp(-ll, 0)))
        lppd = float(np.sum(logsumexp(ll, 0) - math.log(ll.shape[0])))
        assert abs(r.loo - is_loo) < 1.5, (r.name, r.loo, is_loo)
        # leaving a sequence out costs: a LOO from the MAP or in-sample would not be below
        assert r.p_loo > 2.0 and r.loo < lppd - 2.0 < r.train_loglik, (r.name, r.p_loo, lppd)


def test_waic_matches_its_definition():
    rng = np.random.default_rng(0)
    ll = rng.normal(size=(2, 30, 5)) - 3.0
    flat = ll.reshape(60, 5)
    pointwise = np.log(np.exp(flat).mean(0)) - flat.var(0, ddof=1)
    out = waic(ll)
    assert out["waic"] == pytest.approx(pointwise.sum())
    assert out["p_waic"] == pytest.approx(flat.var(0, ddof=1).sum())
    assert out["waic_se"] == pytest.approx(np.sqrt(5 * pointwise.var()))


def test_bad_input_raises_value_error(three_regimes):
    train = three_regimes["train"]
    fits = _fits(three_regimes)
    with pytest.raises(ValueError, match="fits"):
        compare_models({}, train)
    with pytest.raises(ValueError, match="fits"):
        compare_models({"a": "not a fit"}, train)
    with pytest.raises(ValueError, match="fits"):
        compare_models({"a": (fits["K=1"], {"posterior": None})}, train)
    with pytest.raises(ValueError, match="fits"):  # a posterior of other data
        tree = three_regimes["tree"]
        compare_models({"a": (fits["K=3"], tree)}, train[:2])
    with pytest.raises(ValueError, match="at least 25"):  # too few draws for PSIS
        ll = np.random.default_rng(0).normal(size=(1, 20, 4))
        posterior_scores(az.from_dict({"posterior": {"a": np.zeros((1, 20))},
                                       "log_likelihood": {"trajectory": ll}}))
    with pytest.raises(ValueError, match="obs"):
        compare_models(fits, np.zeros((2, 10, 3)))
    with pytest.raises(ValueError, match="criterion"):
        compare_models(fits, train).best("aic")
    with pytest.raises(ValueError, match="criterion"):
        compare_models(fits, train).best("loo")  # no posterior given
    with pytest.raises(ValueError, match="comparison"):
        plot_comparison([1, 2])
    assert isinstance(compare_models({"K=1": fits["K=1"]}, train), Comparison)
