"""Trustworthy fits: regressions for the defects found in review, compilation counts, float64
everywhere, and a clear ValueError for every bad input a new user ran into."""

import contextlib
import dataclasses
import logging
import subprocess
import sys
import textwrap
import warnings

import jax
import jax.monitoring
import jax.numpy as jnp
import numpy as np
import pytest

import hybrid_ppl as hp
from hybrid_ppl.components import GaussianRegression, Linear, Neural, Stationary
from hybrid_ppl.components.transitions import TransitionStats, minibatches
from hybrid_ppl.fit.em import e_step, em_step, init_state

_COMPILE = "/jax/core/compile/backend_compile_duration"


@contextlib.contextmanager
def count_compiles():
    """XLA compilations inside the block: ``with count_compiles() as n: ...``; ``n["backend"]``
    counts backend compilations, ``n["programs"]`` the names of the jitted functions JAX traced
    and lowered for compilation (from ``jax_log_compiles``)."""
    n = {"backend": 0, "programs": []}

    def listen(event, duration, **kw):
        if event == _COMPILE:
            n["backend"] += 1

    class Names(logging.Handler):
        def emit(self, record):
            msg = record.getMessage()
            if msg.startswith("Compiling "):
                n["programs"].append(msg.split()[1])

    handler, logger = Names(), logging.getLogger("jax")
    jax.monitoring.register_event_duration_secs_listener(listen)
    logger.addHandler(handler)
    jax.config.update("jax_log_compiles", True)
    try:
        yield n
    finally:
        jax.config.update("jax_log_compiles", False)
        logger.removeHandler(handler)
        jax.monitoring.unregister_event_duration_listener(listen)


def _toy(N=4, T=40, D=2, U=1, seed=0):
    rng = np.random.default_rng(seed)
    obs = np.cumsum(rng.normal(scale=0.1, size=(N, T, D)), 1)
    act = rng.uniform(-1, 1, size=(N, T, U))
    return obs, act


SPEC = hp.RARHMM(2, 2, 1, transitions=Neural((8,), batch_size=32, num_steps=3))


# ---- compilations
def test_refit_on_new_data_of_the_same_shape_compiles_nothing():
    SPEC.fit(*_toy(seed=1), num_iters=12, progress=False).log_likelihood(*_toy(seed=4))
    with count_compiles() as n:
        fit = SPEC.fit(*_toy(seed=2), num_iters=17, tol=1e-5, progress=False)  # new budget too
        fit.log_likelihood(*_toy(seed=3))
    assert n["backend"] == 0 and n["programs"] == []
    assert len(fit.history) <= 18


def test_a_fit_of_several_chunks_compiles_the_em_iterations_once():
    """The EM state after a chunk of iterations has the input types of the first chunk's: a fit
    compiles its EM program (jit(run)) once however many chunks it runs. (A weak-typed initial
    objective made the second chunk a new input type, compiling the program twice per fit.)"""
    spec = hp.ARHMM(2, 2, 1)  # not compiled by any other test of this module
    with count_compiles() as n:
        fit = spec.fit(*_toy(seed=5), num_iters=25, tol=0.0, progress=False)  # three chunks
    assert len(fit.history) == 26
    assert n["programs"].count("jit(run)") == 1


def test_many_datasets_compile_once_not_per_dataset():
    """The splits of a study share one compiled program: the EM program is compiled once for
    all of them, the programs compiled do not depend on the number of datasets, and a new set of
    the same shapes compiles nothing."""
    hp.fit_em_many(SPEC, [_toy(seed=9)] * 2, num_iters=3, progress=False)  # shape-free warm-up
    programs = []
    for S in (3, 24):
        with count_compiles() as n:
            hp.fit_em_many(SPEC, [_toy(seed=10 + s) for s in range(S)], num_iters=3,
                           progress=False)
        programs.append(sorted(n["programs"]))
        assert n["programs"].count("jit(run)") == 1  # the EM iterations: one program
    assert programs[0] == programs[1]
    with count_compiles() as n:
        fits = hp.fit_em_many(SPEC, [_toy(seed=40 + s) for s in range(24)], num_iters=4,
                              progress=False)
    assert n["backend"] == 0 and n["programs"] == [] and len(fits) == 24


def test_many_datasets_equal_separate_fits():
    """fit_em_many is fit_em on each dataset alone (own standardisation, same seeds)."""
    sets = [_toy(seed=30 + s) for s in range(2)]
    many = hp.fit_em_many(SPEC, sets, num_iters=5, restarts=2, tol=0.0, progress=False)
    for (obs, act), m in zip(sets, many, strict=True):
        alone = SPEC.fit(obs, act, num_iters=5, restarts=2, tol=0.0, progress=False)
        np.testing.assert_allclose(m.history, alone.history, rtol=1e-9)
        np.testing.assert_allclose(m.input_stats.loc, alone.input_stats.loc, rtol=1e-12)


# ---- defect 1: mini-batches ----------------------------------------------------------------------
def test_minibatches_reshuffle_and_skip_padding():
    real = np.arange(50) % 5 != 4  # every fifth slot is padding
    a = np.asarray(minibatches(jax.random.key(0), jnp.asarray(real), 3, 8))
    b = np.asarray(minibatches(jax.random.key(1), jnp.asarray(real), 3, 8))
    assert a.shape == (3, 8) and np.all(real[a]) and np.all(real[b])
    assert not np.array_equal(a, b)
    # uniform over the real entries: every one drawn, none favoured
    many = np.asarray(minibatches(jax.random.key(2), jnp.asarray(real), 100, 40)).ravel()
    counts = np.bincount(many, minlength=50)
    assert np.all(counts[~real] == 0) and np.all(counts[real] > 0)
    assert counts[real].std() / counts[real].mean() < 0.25  # multinomial: ~ 1/sqrt(100)


def test_transition_m_step_draws_new_batches_every_iteration():
    spec = SPEC
    d = spec.design(spec.batch(*_toy()))
    params = hp.fit.kmeans_init(spec, d, jax.random.key(0))
    state = init_state(spec, params, jax.random.key(5), 10)
    keys = []
    for _ in range(3):
        keys.append(np.asarray(jax.random.key_data(state.opt_state.key)))
        state, _ = em_step(spec, d, 0.0, state)
    assert not np.array_equal(keys[0], keys[1]) and not np.array_equal(keys[1], keys[2])


# ---- defect 5: divergence keeps the last finite estimate
def test_divergence_falls_back_to_the_last_finite_estimate():
    spec = SPEC
    d = spec.design(spec.batch(*_toy()))
    state = init_state(spec, hp.fit.kmeans_init(spec, d, jax.random.key(0)), jax.random.key(1), 10)
    state, _ = em_step(spec, d, 0.0, state)
    good, good_obj = state.prev, float(e_step(spec, state.prev, d)[1])
    poisoned = dict(state.params, dyn_cov=state.params["dyn_cov"] * jnp.nan)
    state, obj = em_step(spec, d, 0.0, state._replace(params=poisoned))
    assert not np.isfinite(float(obj)) and bool(state.done) and bool(state.diverged)
    for k in good:
        np.testing.assert_array_equal(np.asarray(state.params[k]), np.asarray(good[k]))
    assert float(state.objective) == pytest.approx(good_obj, rel=1e-12)


# ---- defect 6: the guard backs off
def test_rejected_transition_steps_shrink_the_step_size_until_one_is_accepted():
    tr = Linear(learning_rate=50.0, num_steps=5, batch_size=None)  # far too large a step
    K, P, T = 3, 3, 60
    rng = np.random.default_rng(0)
    inputs = jnp.asarray(rng.normal(size=(1, T, P)))
    xi = rng.dirichlet(np.ones(K * K), size=(1, T)).reshape(1, T, K, K)
    stats = TransitionStats(jnp.asarray(xi.sum((0, 1))), jnp.asarray(xi.sum(-2)),
                            jnp.asarray(xi.sum(-1)))
    params = tr.init(jax.random.key(0), K, P)
    opt = tr.init_opt(params, jax.random.key(1))
    m_step = jax.jit(tr.m_step)
    scales, changed = [], []
    for _ in range(25):
        new, opt = m_step(params, opt, stats, inputs)
        scales.append(float(opt.step_scale))
        changed.append(not np.array_equal(np.asarray(new["trans_logits"]),
                                          np.asarray(params["trans_logits"])))
        params = new
    assert scales[0] == 0.5  # the first, oversized steps were rejected ...
    assert any(changed)  # ... and after backing off, steps are accepted


def test_a_rejected_gradient_m_step_is_a_stall_not_convergence():
    """An estimate left unchanged because the gradient steps were rejected has the objective of
    its predecessor; EM must not stop there as if it had converged."""
    spec = SPEC
    d = spec.design(spec.batch(*_toy()))
    params = hp.fit.kmeans_init(spec, d, jax.random.key(0))
    state = init_state(spec, params, jax.random.key(1), 10)
    state = state._replace(objective=e_step(spec, params, d)[1])  # params == prev: no change
    for accepted in (False, True):
        opt = state.opt_state._replace(accepted=jnp.asarray(accepted))
        new, _ = em_step(spec, d, 1e-9, state._replace(opt_state=opt))
        assert bool(new.converged) == accepted and bool(new.done) == accepted


# ---- defect 7: empty states with concentration 1
def test_stationary_rows_without_mass_are_uniform():
    tr = Stationary(concentration=1.0)
    total = jnp.asarray([[3.0, 1.0, 0.0], [0.0, 0.0, 0.0], [1.0, 0.0, 2.0]])
    new, _ = tr.m_step({}, (), TransitionStats(total, None, None), None)
    P = np.asarray(new["trans_probs"])
    assert np.all(np.isfinite(P))
    np.testing.assert_allclose(P[1], 1 / 3)
    np.testing.assert_allclose(P.sum(-1), 1.0)


# ---- defect 3: init keeps the caller's spec
def test_warm_start_keeps_the_callers_spec_and_checks_structure():
    obs, act = _toy()
    first = hp.ARHMM(2, 2, 1).fit(obs, act, num_iters=3, progress=False)
    other = hp.ARHMM(2, 2, 1, transitions=hp.components.Sticky(50.0),
                     dynamics=hp.AutoRegressive(prior=GaussianRegression(noise_scale=1e-2)))
    more = other.fit(obs, act, num_iters=3, init=first, progress=False)
    assert more.spec == other
    with pytest.raises(ValueError, match="init"):
        hp.ARHMM(3, 2, 1).fit(obs, act, num_iters=3, init=first, progress=False)


# ---- models EM cannot maximise in closed form (non-conjugate priors: tests/test_priors.py)
def test_a_component_the_conjugate_m_step_ignores_is_refused():
    class Heavy(hp.AutoRegressive):
        def log_lik(self, params, X, obs):
            return 0.5 * super().log_lik(params, X, obs)

    spec = hp.ARHMM(2, 2, 1, dynamics=Heavy())
    with pytest.raises(ValueError, match="dynamics: Heavy overrides log_lik"):
        spec.fit(*_toy(), num_iters=2, progress=False)
    assert spec.fit(*_toy(), method="map", num_steps=2, progress=False).method == "map"


# ---- bad input
@pytest.mark.parametrize(
    "call, match",
    [
        (lambda o, a: hp.RARHMM(50, 2, 1).fit(o[:1, :20], a[:1, :20], progress=False),
         "num_states"),
        (lambda o, a: SPEC.fit(o, a, num_iters=2.5, progress=False), "num_iters"),
        (lambda o, a: SPEC.fit(o, a, restarts=0, progress=False), "restarts"),
        (lambda o, a: SPEC.fit(o, a, tol=-1.0, progress=False), "tol"),
        (lambda o, a: hp.RARHMM(True, 2, 1), "num_states"),
        (lambda o, a: Neural(hidden=24), "hidden"),
        (lambda o, a: Neural(activation="banana"), "activation"),
        (lambda o, a: SPEC.fit(o, a, lengths=np.full(4, 30.0), progress=False), "lengths"),
        (lambda o, a: hp.fit_em_many(SPEC, [], progress=False), "datasets"),
        (lambda o, a: hp.fit_em_many(SPEC, [(o,)], progress=False), "datasets"),
        (lambda o, a: SPEC.fit(o.copy() * [1, 0], a, progress=False), r"obs: columns \[1\]"),
        (lambda o, a: hp.fit_em_many(SPEC, [(o, a), (np.ones_like(o), a)], progress=False),
         r"datasets\[1\]: columns \[0, 1\] are constant"),
    ],
)
def test_bad_input_is_a_value_error_naming_the_argument(call, match):
    with pytest.raises(ValueError, match=match):
        call(*_toy())


@pytest.fixture(scope="module")
def small_fit():
    obs, act = _toy()
    return hp.ARHMM(2, 2, 1).fit(obs, act, num_iters=3, progress=False), obs, act


def test_forecast_arguments_are_checked(small_fit):
    fit, obs, act = small_fit
    with pytest.raises(ValueError, match="horizons"):
        fit.nmse(obs, act, horizons=[2.7])
    with pytest.raises(ValueError, match="horizon"):
        fit.forecast(obs, act, horizon=40)  # no target left in 40-step sequences
    const = np.ones_like(obs)
    with pytest.raises(ValueError, match=r"obs\[0\]: at horizon 1 the forecast targets are"):
        fit.nmse(const, act, horizons=[1])


def test_an_absolute_ridge_that_is_not_negligible_warns_and_a_relative_one_is_unit_free():
    """The default ridge (``weight_precision`` 1e-6 in the data's units) shrinks the dynamics of
    data in small units towards zero: the fit warns, naming the fix. The relative ridge (each
    feature's own mean square) gives the same forecasts in units 1e4 times smaller."""
    obs, act = _toy(seed=2)
    with pytest.warns(UserWarning, match="ridge='relative'"):
        shrunk = hp.ARHMM(2, 2, 1).fit(obs * 1e-4, act, num_iters=20, progress=False)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        plain = hp.ARHMM(2, 2, 1).fit(obs, act, num_iters=20, progress=False)
    assert shrunk.nmse(obs * 1e-4, act, horizons=[1])[1] > 2 * plain.nmse(obs, act, [1])[1]
    spec = hp.ARHMM(2, 2, 1, dynamics=hp.AutoRegressive(
        prior=dataclasses.replace(hp.AutoRegressive().prior, ridge="relative")))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        big = spec.fit(obs, act, num_iters=20, progress=False)
        small = spec.fit(obs * 1e-4, act, num_iters=20, progress=False)
    np.testing.assert_allclose(small.nmse(obs * 1e-4, act, horizons=[5])[5],
                               big.nmse(obs, act, horizons=[5])[5], rtol=1e-3)
    np.testing.assert_allclose(small.params["dyn_weights"][..., :2],
                               big.params["dyn_weights"][..., :2], rtol=1e-2, atol=1e-3)


def test_a_dataset_is_accepted_as_data():
    data = hp.envs.random_rollouts("pendulum", seed=0, num_rollouts=2, num_steps=30,
                                   observation="joint")
    spec = hp.ARHMM(2, 2, 1)
    fit = spec.fit(data, num_iters=2, progress=False)
    np.testing.assert_array_equal(fit.log_likelihood(data),
                                  fit.log_likelihood(data.obs, data.act))


# ---- float64
def test_no_public_path_runs_in_float32(tmp_path, small_fit):
    """In a process without x64, every public entry point refuses, saying how to enable it."""
    small_fit[0].save(tmp_path / "fit.npz")
    script = textwrap.dedent(f"""
        import numpy as np, pytest, hybrid_ppl as hp
        obs = np.cumsum(np.random.default_rng(0).normal(size=(2, 20, 2)), 1)
        act = np.zeros((2, 20, 1))
        spec = hp.ARHMM(2, 2, 1)
        calls = [lambda: spec.fit(obs, act, num_iters=2, progress=False),
                 lambda: spec.fit(obs, act, method="nuts", num_warmup=2, num_samples=2),
                 lambda: spec.fit(obs, act, method="map", num_steps=2),
                 lambda: hp.fit_em_many(spec, [(obs, act)], num_iters=2),
                 lambda: hp.FitResult.load({str(tmp_path / "fit.npz")!r}),
                 lambda: hp.envs.random_rollouts("pendulum", seed=0, num_rollouts=1)]
        for call in calls:
            with pytest.raises(RuntimeError, match="enable_x64"):
                call()
        print("ok", len(calls))
    """)
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                         env={"JAX_ENABLE_X64": "0", "PATH": "/usr/bin:/bin"}, timeout=300)
    assert out.returncode == 0 and "ok 6" in out.stdout, out.stderr[-2000:]


def test_loaded_fits_are_float64(tmp_path, small_fit):
    fit = small_fit[0]
    fit.save(tmp_path / "fit.npz")
    back = hp.FitResult.load(tmp_path / "fit.npz")
    assert all(np.asarray(v).dtype == np.float64 for v in back.params.values())
    assert back.log_likelihood(*small_fit[1:]).dtype == np.float64


# ---- the relative noise prior
def test_pooled_fit_recovers_the_process_noise_and_bounds_collapse():
    """The data statistic of the default dynamics prior: the pendulum's 1e-4 and the ball's
    1e-16 process noise from exploration data, through the angle wraps and the bounces."""
    for name, obs, truth, kw in [("pendulum", "joint", 1e-4, {}),
                                 ("ball", "joint", 1e-16, {"num_steps": 150})]:
        data = hp.envs.random_rollouts(name, seed=0, num_rollouts=10, observation=obs, **kw)
        spec = hp.ARHMM(2, 2, 1)
        d = spec.design(spec.batch(data))
        noise = float(d.pooled.noise)
        assert truth / 1.3 < noise < truth * 1.3, (name, noise)
    # a regime with no data keeps a covariance of ~ 23 noise levels / (F + 2 D + 25) and, with
    # shrinkage, the pooled fit's weights (its prior mean)
    prior = dataclasses.replace(spec.dynamics.prior, shrinkage=50.0)
    w = jnp.zeros(d.dyn_X.shape[:2] + (2,)).at[..., 0].set(d.dyn_mask)
    out = prior.m_step("dyn", w, d.dyn_X, d.obs, d.pooled)
    F, D = d.dyn_X.shape[-1], 2
    np.testing.assert_allclose(np.diag(np.asarray(out["dyn_cov"][1])),
                               23 * noise / (F + 2 * D + 25), rtol=1e-10)
    np.testing.assert_allclose(out["dyn_weights"][1], d.pooled.weights, rtol=1e-8, atol=1e-12)
    for bad in (-1.0, float("nan"), float("inf"), True, "5"):
        with pytest.raises(ValueError, match="shrinkage"):
            GaussianRegression(shrinkage=bad)
