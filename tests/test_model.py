"""The rAR-HMM model and its fitters: brute force against the NumPyro model, EM against the
NumPyro log density, monotone EM, parameter recovery, forecasts, persistence, bad input."""

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from numpyro.infer.util import log_density

import hybrid_ppl as hp
from hybrid_ppl.components import GaussianRegression, Linear, LinearFeedback, Neural, Stationary
from hybrid_ppl.fit import FitResult, run_em

RNG = np.random.default_rng(0)


def _toy(N=4, T=40, D=2, U=1, seed=0):
    rng = np.random.default_rng(seed)
    obs = np.cumsum(rng.normal(scale=0.1, size=(N, T, D)), 1)
    act = rng.uniform(-1, 1, size=(N, T, U))
    return obs, act


SPECS = {
    "neural": hp.RARHMM(3, 2, 1, transitions=Neural((8,))),
    "linear-diag-lag2": hp.RARHMM(
        2, 2, 1, transitions=Linear(),
        dynamics=hp.AutoRegressive(lags=2, prior=GaussianRegression(noise="diag")),
    ),
    "arhmm-sticky": hp.ARHMM(3, 2, 1, transitions=hp.components.Sticky(5.0)),
    "polynomial": hp.RARHMM(2, 2, 1, transitions=hp.components.Polynomial(degree=3)),
    "closed-loop": hp.RARHMM(2, 2, 1, transitions=Linear(), controls=LinearFeedback(lags=1)),
}


@pytest.fixture(scope="module")
def fits():
    obs, act = _toy()
    return {name: (spec.fit(obs, act, num_iters=15, restarts=2, progress=False), obs, act)
            for name, spec in SPECS.items()}


@pytest.mark.parametrize("name", list(SPECS))
def test_em_objective_equals_numpyro_log_density(fits, name):
    fit, obs, act = fits[name]
    b = fit.spec.batch(obs, act)
    ld = float(log_density(fit.spec.model, (b.obs, b.act, b.lengths, fit.input_stats), {},
                           fit.params)[0])
    assert np.isfinite(ld)
    assert abs(ld - fit.objective) <= 1e-8 * abs(ld)


@pytest.mark.parametrize("name", list(SPECS))
def test_em_history_non_decreasing(fits, name):
    h = fits[name][0].history
    assert len(h) >= 5 and np.all(np.isfinite(h))
    assert np.all(np.diff(h) >= -1e-9 * np.abs(h[1:])), np.diff(h).min()
    assert h[-1] > h[0]  # EM made progress


def _gauss(y, mean, cov):
    r = y - mean
    _, logdet = np.linalg.slogdet(cov)
    return -0.5 * (len(y) * np.log(2 * np.pi) + logdet + r @ np.linalg.solve(cov, r))


def _brute_force_log_marginal(fit, obs, act):
    """log sum_z p(x, u, z | theta) by enumeration, written from the generative equations."""
    spec, p = fit.spec, {k: np.asarray(v) for k, v in fit.params.items()}
    K, L = spec.num_states, spec.dynamics.lags
    M = spec.controls.lags if spec.controls else 0
    T = obs.shape[0]
    cov_dyn = np.asarray(spec.dynamics.covariance(fit.params))
    log_T = np.asarray(spec.transitions.log_trans(
        fit.params, fit.input_stats(jnp.concatenate([obs[:-1], act[:-1]], -1))))
    if log_T.ndim == 2:
        log_T = np.broadcast_to(log_T, (T - 1, K, K))
    total = []
    for z in itertools.product(range(K), repeat=T):
        lp = np.log(p["init_probs"][z[0]])
        for t in range(T):
            if t > 0:
                lp += log_T[t - 1, z[t - 1], z[t]]
            if t < L:
                lp += _gauss(obs[t], p["init_weights"][z[t], :, 0], p["init_cov"][z[t]])
            else:
                X = np.concatenate([obs[t - l] for l in range(1, L + 1)] + [act[t - 1], [1.0]])
                lp += _gauss(obs[t], p["dyn_weights"][z[t]] @ X, cov_dyn[z[t]])
            if spec.controls is not None and t >= M:
                G = np.concatenate([obs[t]] + [obs[t - m] for m in range(1, M + 1)] + [[1.0]])
                lp += _gauss(act[t], p["ctrl_weights"][z[t]] @ G, p["ctrl_cov"][z[t]])
        total.append(lp)
    return np.logaddexp.reduce(total)


@pytest.mark.parametrize("name", list(SPECS))
def test_model_marginal_matches_enumeration(fits, name):
    fit = fits[name][0]
    obs, act = _toy(N=1, T=6, seed=3)
    expected = _brute_force_log_marginal(fit, obs[0], act[0])
    got = fit.log_likelihood(obs, act)[0]
    np.testing.assert_allclose(got, expected, rtol=1e-10)


def test_save_load_round_trip_and_arviz(fits, tmp_path):
    fit = fits["neural"][0]
    fit.save(tmp_path / "fit.npz")
    back = FitResult.load(tmp_path / "fit.npz")
    assert back.spec == fit.spec
    assert set(back.params) == set(fit.params)
    for k in fit.params:
        np.testing.assert_array_equal(np.asarray(back.params[k]), np.asarray(fit.params[k]))
    np.testing.assert_array_equal(back.history, fit.history)
    for got, want in zip(back.input_stats, fit.input_stats, strict=True):
        np.testing.assert_array_equal(got, want)
    obs, act = fits["neural"][1:]
    np.testing.assert_array_equal(back.log_likelihood(obs, act), fit.log_likelihood(obs, act))

    tree = fit.to_arviz()
    post = tree["posterior"]
    assert post["dyn_weights"].dims == ("chain", "draw", "state", "obs_dim", "dyn_feature")
    assert post["dyn_weights"].shape == (1, 1, 3, 2, 4)
    np.testing.assert_array_equal(post["init_probs"].values[0, 0],
                                  np.asarray(fit.params["init_probs"]))


def test_smoother_viterbi_and_sample_shapes(fits):
    fit, obs, act = fits["neural"]
    post = fit.smoother(obs, act)
    np.testing.assert_allclose(np.asarray(post.smoothed).sum(-1), 1.0, atol=1e-12)
    z = fit.most_likely_states(obs, act)
    assert z.shape == obs.shape[:2] and z.min() >= 0 and z.max() < 3
    states, x, u = fit.sample(0, 30, 3, act=act[:3, :30])
    assert states.shape == (3, 30) and x.shape == (3, 30, 2) and np.all(np.isfinite(x))
    np.testing.assert_array_equal(u, act[:3, :30])  # open loop: actions are given


# ---- parameter recovery ---------------------------------------------------------------------
def _true_model():
    """K=3, 2-D state, 1-D input, recurrent (linear) transitions: regime k is likely in sector k
    of the plane and its dynamics spiral towards a point in sector k+1, so the state cycles
    through all three regimes."""
    K, D = 3, 2
    th = 2 * np.pi * np.arange(K) / K
    targets = 1.5 * np.stack([np.cos(th), np.sin(th)], 1)
    W = []
    for k, a in enumerate([0.1, 0.15, 0.2]):
        A = 0.9 * np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
        c = (np.eye(D) - A) @ targets[(k + 1) % K]
        W.append(np.concatenate([A, [[0.1], [0.05]], c[:, None]], 1))
    params = {
        "init_probs": jnp.ones(K) / K,
        "init_weights": jnp.zeros((K, D, 1)),
        "init_cov": jnp.broadcast_to(jnp.eye(D), (K, D, D)),
        "dyn_weights": jnp.asarray(np.stack(W)),
        "dyn_cov": jnp.broadcast_to(1e-3 * jnp.eye(D), (K, D, D)),
        "trans_logits": jnp.asarray(np.log(0.9 * np.eye(K) + 0.1 / K)),
        "trans_weights": jnp.asarray(np.concatenate(
            [4 * np.stack([np.cos(th), np.sin(th)], 1), np.zeros((K, 1))], 1)),
    }
    return FitResult(spec=hp.RARHMM(K, D, 1, transitions=Linear()), params=params,
                     history=np.zeros(1))


def test_parameter_recovery():
    truth = _true_model()
    rng = np.random.default_rng(1)
    act = rng.uniform(-1, 1, size=(25, 500, 1))
    z, obs, _ = truth.sample(1, 500, 25, act=act)
    assert np.min(np.bincount(z.ravel(), minlength=3)) > 2000  # every regime is visited
    train, test = slice(0, 20), slice(20, 25)
    fit = truth.spec.fit(obs[train], act[train], num_iters=150, restarts=3, seed=0,
                         progress=False)
    # match the permutation by the dynamics
    W_true = np.asarray(truth.params["dyn_weights"])
    W_fit = np.asarray(fit.params["dyn_weights"])
    perm = min(itertools.permutations(range(3)),
               key=lambda p: np.abs(W_fit[list(p)] - W_true).sum())
    np.testing.assert_allclose(W_fit[list(perm)], W_true, atol=0.02)
    cov = np.asarray(fit.params["dyn_cov"])[list(perm)]
    np.testing.assert_allclose(cov, np.asarray(truth.params["dyn_cov"]), atol=2e-4)
    ll_true = truth.log_likelihood(obs[test], act[test]).sum()
    ll_fit = fit.log_likelihood(obs[test], act[test]).sum()
    assert abs(ll_fit - ll_true) <= 0.01 * abs(ll_true), (ll_fit, ll_true)
    # the regimes are recovered too
    z_hat = fit.most_likely_states(obs[test], act[test])
    inv = np.argsort(perm)
    assert np.mean(inv[z_hat] == z[test]) > 0.95


# ---- forecasting ------------------------------------------------------------------------------
def test_forecast_single_regime_is_the_linear_rollout():
    obs, act = _toy(N=2, T=30, seed=5)
    spec = hp.ARHMM(1, 2, 1, transitions=Stationary())
    fit = spec.fit(obs, act, num_iters=3, progress=False)
    A, B, c = (fit.dynamics_matrices()[k] for k in "ABc")
    pred = fit.forecast(obs, act, horizon=4)
    mean = fit.forecast(obs, act, horizon=4, mode="mean")
    np.testing.assert_allclose(pred, mean, rtol=1e-12, equal_nan=True)
    n, t = 1, 7
    x = obs[n, t]
    for h in range(4):
        x = A[0, 0] @ x + B[0] @ act[n, t + h] + c[0]
        np.testing.assert_allclose(pred[n, t, h], x, rtol=1e-10)
    assert np.isnan(pred[0, -1]).all()  # no target past the end
    assert np.isfinite(pred[0, -5, :4]).all()


def test_nmse_matches_definition(fits):
    fit, obs, act = fits["neural"]
    pred = fit.forecast(obs, act, horizon=3)
    got = fit.nmse(obs, act, horizons=[1, 3])
    vals = []
    for n in range(obs.shape[0]):
        y, yhat = obs[n, 3:], pred[n, :-3, 2]
        vals.append(((y - yhat) ** 2).sum() / ((y - y.mean(0)) ** 2).sum())
    np.testing.assert_allclose(got[3], np.mean(vals), rtol=1e-12)
    assert 0 < got[1] < got[3]


# ---- second route: MAP on the NumPyro log density ----------------------------------------------
def test_map_route_improves_the_same_objective(fits):
    fit, obs, act = fits["linear-diag-lag2"]
    m = hp.fit_map(fit.spec, obs, act, num_steps=20, init=fit, progress=False)
    b = fit.spec.batch(obs, act)
    ld = float(log_density(fit.spec.model, (b.obs, b.act, b.lengths), {}, m.params)[0])
    np.testing.assert_allclose(ld, m.history[-1], rtol=1e-10)
    assert m.history[-1] >= fit.objective - 1e-8 * abs(fit.objective)


# ---- bad input ----------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "make, match",
    [
        (lambda o, a: (o.at[0, 3, 1].set(np.nan) if False else _nan(o), a), "obs"),
        (lambda o, a: (o[..., :1], a), "obs"),
        (lambda o, a: (o, a[..., :0]), "act"),
        (lambda o, a: (o, None), "act"),
        (lambda o, a: (o, a[:, :-1]), "act"),
        (lambda o, a: ([o[0], o[1, :1]], [a[0], a[1, :1]]), "shorter"),
        (lambda o, a: (o, _inf(a)), "act"),
    ],
)
def test_bad_input_raises_value_error(make, match):
    obs, act = _toy(N=2, T=10)
    o, a = make(obs, act)
    with pytest.raises(ValueError, match=match):
        hp.RARHMM(2, 2, 1).fit(o, a, num_iters=1, progress=False)


def test_batch_checks_lengths_per_sequence_and_dtypes():
    """Validation that needs no fit: each sequence's own length bounds its ``lengths`` entry
    (padding is never data), only real numbers are data, and zero-width actions of a model
    without inputs are no actions, as an array or as a list."""
    obs, act = _toy(N=2, T=10)
    spec = hp.RARHMM(2, 2, 1)
    o, a = [obs[0], obs[1, :5]], [act[0], act[1, :5]]
    with pytest.raises(ValueError, match=r"lengths\[1\]: 7 exceeds obs\[1\]'s 5 steps"):
        spec.batch(o, a, lengths=[10, 7])
    np.testing.assert_array_equal(spec.batch(o, a, lengths=[10, 5]).lengths, [10, 5])
    for bad_obs, bad_act, name in ((obs > 0, act, "obs"), (obs.astype(str), act, "obs"),
                                   (obs, act + 1j, "act"), ([obs[0], obs[1] > 0], act, "obs")):
        with pytest.raises(ValueError, match=f"{name}.*real numbers"):
            spec.batch(bad_obs, bad_act)
    free = hp.RARHMM(2, 2)
    listed = free.batch(list(obs), [np.zeros((10, 0))] * 2)
    np.testing.assert_array_equal(listed.obs, free.batch(obs, np.zeros((2, 10, 0))).obs)


def test_nmse_names_a_single_forecast_target():
    from hybrid_ppl.forecast import nmse

    obs = np.arange(12.0).reshape(1, 6, 2)
    with pytest.raises(ValueError, match="horizon 5 there is one forecast target"):
        nmse(obs, np.zeros((1, 6, 5, 2)), [6], [5], 0)
    with pytest.raises(ValueError, match="horizon 1 the forecast targets are constant"):
        nmse(np.ones((1, 6, 2)), np.zeros((1, 6, 1, 2)), [6], [1], 0)


def _nan(x):
    x = x.copy()
    x[0, 3, 1] = np.nan
    return x


def _inf(x):
    x = x.copy()
    x[1, 2, 0] = np.inf
    return x


def test_bad_spec_raises_value_error():
    with pytest.raises(ValueError, match="num_states"):
        hp.RARHMM(0, 2, 1)
    with pytest.raises(ValueError, match="act"):
        hp.RARHMM(2, 2, 0).fit(*_toy(N=2, T=10), progress=False)
    with pytest.raises(ValueError, match="lags"):
        hp.AutoRegressive(lags=0)
    with pytest.raises(ValueError, match="controls"):
        hp.RARHMM(2, 2, 0, controls=LinearFeedback())
    with pytest.raises(ValueError, match="noise"):
        GaussianRegression(noise="banana")
    with pytest.raises(ValueError, match="method"):
        hp.RARHMM(2, 2, 1).fit(*_toy(N=2, T=10), method="gibbs")


@pytest.mark.parametrize("method, kwargs, match", [
    ("map", {"num_iters": 3}, "num_iters: method='map' does not take it .*'em'.* num_steps"),
    ("em", {"num_warmup": 3}, "num_warmup: method='em' .*'nuts'"),
    ("nuts", {"tol": 1e-3}, "tol: method='nuts' .*'em'"),
    ("nuts", {"nuts_kwargs": {"max_tree_depth": 3}}, "nuts_kwargs: max_tree_depth"),
    ("nuts", {"nuts_kwargs": [("dense_mass", True)]}, "nuts_kwargs: expected a dict"),
])
def test_fit_options_belong_to_their_method(method, kwargs, match):
    """RARHMM.fit spells out every method's options: one the chosen method does not take is a
    ValueError naming it and its method, before anything runs; a misspelt one a TypeError."""
    with pytest.raises(ValueError, match=match):
        hp.RARHMM(2, 2, 1).fit(*_toy(N=2, T=10), method=method, **kwargs)
    with pytest.raises(TypeError, match="max_iters"):
        hp.RARHMM(2, 2, 1).fit(*_toy(N=2, T=10), max_iters=3)


def test_fit_passes_the_given_options_to_the_method(monkeypatch):
    """Options left at None are the fitter's own defaults; nuts_kwargs reach NUTS."""
    import hybrid_ppl.fit as fit_module

    calls = {}
    for name in ("fit_em", "fit_map", "fit_nuts"):
        monkeypatch.setattr(fit_module, name,
                            lambda spec, obs, act, _n=name, **kw: calls.setdefault(_n, kw))
    spec, (obs, act) = hp.RARHMM(2, 2, 1), _toy(N=2, T=10)
    spec.fit(obs, act, num_iters=7, progress=False)
    spec.fit(obs, act, method="map", num_steps=3, seed=2)
    spec.fit(obs, act, method="nuts", num_samples=5, max_tree_depth=(10, 4),
             nuts_kwargs={"dense_mass": True})
    common = {"init": None, "lengths": None}
    assert calls["fit_em"] == {**common, "seed": 0, "progress": False, "num_iters": 7}
    assert calls["fit_map"] == {**common, "seed": 2, "progress": True, "num_steps": 3}
    assert calls["fit_nuts"] == {**common, "seed": 0, "progress": True, "num_samples": 5,
                                 "max_tree_depth": (10, 4), "dense_mass": True}


def test_divergence_is_reported():
    obs, act = _toy(N=2, T=10)
    spec = hp.RARHMM(2, 2, 1, transitions=Linear())
    d = spec.design(spec.batch(obs, act))
    params = spec.init_params(jax.random.key(0))
    params["dyn_cov"] = params["dyn_cov"] * jnp.nan
    with pytest.raises(FloatingPointError, match="diverged"):
        run_em(spec, d, num_iters=2, init_params=params, progress=False)


def test_iteration_budget_is_exact():
    """num_iters that is not a multiple of the chunk still runs exactly num_iters iterations."""
    obs, act = _toy()
    spec = SPECS["arhmm-sticky"]
    d = spec.design(spec.batch(obs, act))
    r = run_em(spec, d, num_iters=7, chunk=5, tol=0.0, progress=False)
    assert len(r.history) == 8  # 7 E-steps + the objective of the final parameters
    r2 = run_em(spec, d, num_iters=12, chunk=5, tol=0.0, progress=False)
    np.testing.assert_allclose(r2.history[:8], r.history, rtol=1e-12)


def test_em_warm_start_continues_from_a_fit(fits):
    fit, obs, act = fits["arhmm-sticky"]
    more = fit.spec.fit(obs, act, num_iters=5, init=fit, progress=False)
    np.testing.assert_allclose(more.history[0], fit.objective, rtol=1e-10)
    assert more.history[-1] >= fit.objective - 1e-9 * abs(fit.objective)


def test_closed_loop_controller_recovery():
    """Actions from a known switching feedback law: the controls enter the forward-backward
    pass and the gains are recovered (K=2, regime chosen by the sign of x_0)."""
    K, D, U = 2, 2, 1
    spec = hp.RARHMM(K, D, U, transitions=Linear(), controls=LinearFeedback())
    A = np.array([[1.0, 0.05], [-0.05, 0.98]])
    dyn = np.concatenate([A, [[0.0], [0.05]], [[0.0], [0.0]]], 1)
    gains = np.array([[[-1.0, -0.5, 0.3]], [[0.5, -1.5, -0.3]]])  # (K, U, [x0, x1, 1])
    truth = FitResult(spec=spec, params={
        "init_probs": jnp.ones(K) / K,
        "init_weights": jnp.zeros((K, D, 1)),
        "init_cov": jnp.broadcast_to(jnp.eye(D), (K, D, D)),
        "dyn_weights": jnp.asarray(np.stack([dyn, dyn])),
        "dyn_cov": jnp.broadcast_to(1e-3 * jnp.eye(D), (K, D, D)),
        "trans_logits": jnp.zeros((K, K)),
        "trans_weights": jnp.asarray([[8.0, 0.0, 0.0], [-8.0, 0.0, 0.0]]),
        "ctrl_weights": jnp.asarray(gains),
        "ctrl_cov": jnp.broadcast_to(1e-2 * jnp.eye(U), (K, U, U)),
    }, history=np.zeros(1))
    z, obs, act = truth.sample(2, 300, 12)
    assert 0.1 < z.mean() < 0.9  # both regimes are visited
    fit = spec.fit(obs, act, num_iters=100, restarts=2, progress=False)
    got = np.asarray(fit.params["ctrl_weights"])
    perm = min(itertools.permutations(range(K)), key=lambda p: np.abs(got[list(p)] - gains).sum())
    np.testing.assert_allclose(got[list(perm)], gains, atol=0.05)
    np.testing.assert_allclose(np.asarray(fit.params["ctrl_cov"])[list(perm)], 1e-2, rtol=0.15)


def test_many_datasets_in_one_program_equal_separate_fits():
    """fit_em_many (datasets x restarts vmapped) == run_em on each dataset from the same init."""
    spec = SPECS["neural"]
    sets = [_toy(seed=s) for s in (11, 12)]
    fits = hp.fit_em_many(spec, sets, num_iters=6, restarts=2, tol=0.0, progress=False)
    assert len(fits) == 2 and fits[0].spec == fits[1].spec
    init = fits[0].params
    d = [fits[0].spec.design(fits[0].spec.batch(o, a)) for o, a in sets]
    stacked = jax.tree.map(lambda *x: jnp.stack(x), *d)
    many = hp.fit.run_em_many(fits[0].spec, stacked, num_iters=6, init_params=init, tol=0.0,
                              progress=False)
    for i in range(2):
        alone = run_em(fits[0].spec, d[i], num_iters=6, init_params=init, tol=0.0,
                       progress=False)
        np.testing.assert_allclose(many[i].history, alone.history, rtol=1e-9)
        assert fits[i].history[-1] > fits[i].history[0]
    with pytest.raises(ValueError, match="datasets"):
        hp.fit_em_many(spec, [_toy(T=40), _toy(T=30)], num_iters=1, progress=False)


def test_monomials():
    from hybrid_ppl.components.features import monomials, num_monomials

    v = jnp.asarray([2.0, 3.0])
    np.testing.assert_array_equal(monomials(v, 2), [2, 3, 4, 6, 9])
    assert num_monomials(4, 3) == monomials(jnp.ones(4), 3).shape[-1] == 34


def test_nuts_on_the_same_model_from_the_em_estimate(fits):
    """The Bayesian route: NUTS on spec.model, started at the EM fit (neural transitions, whose
    site names need DataTree-safe renaming), with per-sequence log likelihoods for LOO."""
    fit, obs, act = fits["neural"]
    tree = fit.spec.fit(obs, act, method="nuts", init=fit, num_warmup=15, num_samples=10,
                        progress=False)
    post = tree["posterior"]
    assert post["dyn_weights"].dims == ("chain", "draw", "state", "obs_dim", "dyn_feature")
    assert post["trans_net__out_kernel"].shape[:2] == (1, 10)
    ll = tree["log_likelihood"]["trajectory"]
    assert ll.dims == ("chain", "draw", "sequence") and ll.shape == (1, 10, 4)
    assert np.all(np.isfinite(ll.values))
    stats = tree["sample_stats"]
    assert {"diverging", "energy", "tree_depth", "n_steps", "acceptance_rate",
            "step_size"} <= set(stats.data_vars)
    np.testing.assert_array_equal(stats["tree_depth"].values,
                                  np.floor(np.log2(stats["n_steps"].values)) + 1)
    import arviz as az
    assert np.all(np.isfinite(az.bfmi(tree)["energy"].values))  # the energy ArviZ reads
    em_ll = fit.log_likelihood(obs, act).sum()
    # draws stay near the mode they started from: within a few nats per parameter
    assert np.all(np.abs(ll.values.sum(-1) - em_ll) < 0.5 * abs(em_ll) + 50)
