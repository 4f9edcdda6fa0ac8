"""The generative branch of ``spec.model`` against the ancestral sampler and the likelihood.

Both samplers (``FitResult.sample`` and ``numpyro.infer.Predictive(spec.model)``) step through
:meth:`RARHMM.step` / :meth:`RARHMM.action`; the likelihood (``design`` + ``potentials``) writes
the same densities for whole sequences. Pinned here, at K > 1 with switching regimes, lags 2,
recurrent transitions on standardised inputs, and a closed loop with one control lag:

* Predictive and ``FitResult.sample`` draw the same distribution of sequences (regime
  occupancy, first regime, transition frequencies, moments of x and u per regime, within
  Monte-Carlo error; and a perturbed model is told apart). Their draws are not equal: the
  ancestral sampler keys each sequence, NumPyro each site (all sequences at once), and
  ``FitResult.sample``'s stream is kept as it was;
* the per-site log densities of the generative model, summed over regime paths enumerated by
  brute force, equal ``fit.log_likelihood`` of sequences drawn by the ancestral sampler (tiny T,
  so the first L steps, z_0 and the conditioned first actions are all in play), and on a drawn
  path the generative log joint equals the likelihood's complete-data terms;
* ``numpyro.infer.log_likelihood`` on the model with data returns the per-sequence
  ``trajectory`` factor, equal to ``fit.log_likelihood``.
"""

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from numpyro import handlers
from numpyro.infer import Predictive, log_likelihood

import hybrid_ppl as hp
from hybrid_ppl.components import Linear, LinearFeedback
from hybrid_ppl.data import Standardization
from hybrid_ppl.fit.result import _potentials

NOISE = 1e-2  # the relative dynamics prior's scale: any value when the parameters are given


SPECS = {
    "open-loop": hp.RARHMM(3, 2, 1, transitions=Linear(), dynamics=hp.AutoRegressive(lags=2)),
    "closed-loop": hp.RARHMM(2, 2, 1, transitions=Linear(), controls=LinearFeedback(lags=1)),
}


def _params(spec):
    """Regime k is likely in sector k of the plane and its dynamics spiral towards sector k+1,
    so the state keeps changing regime; distinct noise, initial states and controllers."""
    K, D, U, L = spec.num_states, spec.obs_dim, spec.act_dim, spec.dynamics.lags
    rng = np.random.default_rng(K)
    th = 2 * np.pi * np.arange(K) / K
    targets = 1.5 * np.stack([np.cos(th), np.sin(th)], 1)
    W = []
    for k in range(K):
        a = 0.25 + 0.05 * k
        rot = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
        A = [0.85 * rot] if L == 1 else [0.75 * rot, 0.1 * np.eye(D)]
        c = (np.eye(D) - sum(A)) @ targets[(k + 1) % K]
        W.append(np.concatenate(A + [0.3 * rng.normal(size=(D, U)), c[:, None]], 1))
    p = {
        "init_probs": np.array([0.5, 0.3, 0.2][:K]) / np.sum([0.5, 0.3, 0.2][:K]),
        "init_weights": np.stack([0.5 * targets[k][:, None] for k in range(K)]),
        "init_cov": np.stack([(0.2 + 0.1 * k) * np.eye(D) for k in range(K)]),
        "dyn_weights": np.stack(W),
        "dyn_cov": np.stack([(0.01 + 0.005 * k) * np.array([[1.0, 0.3], [0.3, 1.0]])
                             for k in range(K)]),
        "trans_logits": np.log(0.8 * np.eye(K) + 0.2 / K) + 0.3 * rng.normal(size=(K, K)),
        "trans_weights": np.concatenate([4 * np.stack([np.cos(th), np.sin(th)], 1),
                                         rng.normal(size=(K, U))], 1),
    }
    if spec.controls is not None:
        G = spec.controls.num_features(D)
        p["ctrl_weights"] = 0.5 * rng.normal(size=(K, U, G))
        p["ctrl_cov"] = np.stack([(0.05 + 0.05 * k) * np.eye(U) for k in range(K)])
    want = jax.eval_shape(spec.init_params, jax.random.key(0))
    assert {k: np.shape(v) for k, v in p.items()} == {k: v.shape for k, v in want.items()}
    return {k: jnp.asarray(v, float) for k, v in p.items()}


STATS = Standardization(jnp.array([0.2, -0.1, 0.05]), jnp.array([1.5, 1.2, 0.6]),
                        jnp.full(3, -jnp.inf), jnp.full(3, jnp.inf))


def _fit(name, params=None):
    spec = SPECS[name]
    return hp.FitResult(spec=spec, params=_params(spec) if params is None else params,
                        history=np.zeros(1), input_stats=STATS)


def _act(name, N, T, seed=0):
    """Exogenous actions (open loop) or the conditioned first actions (closed loop)."""
    return np.random.default_rng(seed).uniform(-1, 1, size=(N, T, 1))


def _predictive(fit, N, T, act, seed=0):
    """One Predictive draw of N sequences under the fit's parameters: (z, x, u) as (N, T, ...).
    Jitted (as NumPyro recommends): eager, the same call took 8 s, most of it dispatch."""
    post = {k: v[None] for k, v in fit.params.items()}

    @jax.jit
    def draw(key, post, act):
        return Predictive(fit.spec.model, posterior_samples=post)(
            key, num_sequences=N, num_steps=T, act=act, input_stats=fit.input_stats,
            pooled=fit.spec.unit_pooled(NOISE))

    out = draw(jax.random.key(seed), post, jnp.asarray(act))
    u = out["u"][0] if "u" in out else jnp.swapaxes(jnp.asarray(act), 0, 1)
    return tuple(np.swapaxes(np.asarray(a), 0, 1) for a in (out["z"][0], out["x"][0], u))


N_SEQ, T_SEQ = 300, 30


@pytest.fixture(scope="module")
def drawn():
    """``{name: (fit, act, (z, x, u))}``: the ancestral sampler's sequences, drawn once (each
    test below uses them or a prefix: a prefix of a draw is a draw of the shorter sequence)."""
    out = {}
    for name in SPECS:
        fit = _fit(name)
        act = _act(name, N_SEQ, T_SEQ)
        out[name] = fit, act, fit.sample(1, T_SEQ, N_SEQ, act=act)
    return out


def _summaries(z, x, u, K):
    """Per-sequence means (N, S): occupancy, first regime, transition frequencies, and the
    regime-weighted first and second moments of x and u (their ratios give per-regime means
    and variances)."""
    oh = np.eye(K)[z]  # (N, T, K)
    T = z.shape[1]
    parts = [oh.mean(1), oh[:, 0],
             np.einsum("ntk,ntj->nkj", oh[:, :-1], oh[:, 1:]).reshape(len(z), -1) / (T - 1)]
    for v in (x, u):
        feats = np.concatenate([v, v**2, v[..., :1] * v[..., -1:]], -1)
        parts.append(np.einsum("ntk,ntf->nkf", oh, feats).reshape(len(z), -1) / T)
    return np.concatenate(parts, 1)


def _z_scores(a, b):
    """Two-sample z of the mean of each summary over independent sequences."""
    se = np.sqrt(a.var(0, ddof=1) / len(a) + b.var(0, ddof=1) / len(b))
    keep = se > 1e-12
    return (a.mean(0) - b.mean(0))[keep] / se[keep]


@pytest.mark.parametrize("name", list(SPECS))
def test_predictive_draws_the_ancestral_samplers_distribution(drawn, name):
    fit, act, (z, x, u) = drawn[name]
    K, N, T = fit.spec.num_states, N_SEQ, T_SEQ
    zp, xp, up = _predictive(fit, N, T, act)
    assert zp.shape == (N, T) and xp.shape == (N, T, 2) and up.shape == (N, T, 1)
    if fit.spec.controls is not None:  # the first action is the conditioned one, exactly
        np.testing.assert_array_equal(up[:, 0], act[:, 0])
        np.testing.assert_array_equal(u[:, 0], act[:, 0])
    gen = _summaries(zp, xp, up, K)
    scores = _z_scores(_summaries(z, x, u, K), gen)
    assert np.max(np.abs(scores)) < 4.5, np.round(scores, 1)
    # the test has power: regimes switch, and a small change of the model is told apart
    assert np.all(np.eye(K)[z].mean((0, 1)) > 0.1) and np.mean(z[:, 1:] != z[:, :-1]) > 0.05
    p = dict(fit.params)
    p["dyn_weights"] = p["dyn_weights"].at[0, :, -1].add(0.1)  # regime 0's offset
    zo, xo, uo = _fit(name, p).sample(1, T, N, act=act)
    assert np.max(np.abs(_z_scores(_summaries(zo, xo, uo, K), gen))) > 6


def _site_log_probs(spec, params, z, x, u, act, input_stats):
    """Per-sequence ``sum_t log p(z_t) + log p(x_t) (+ log p(u_t))`` of the generative model
    conditioned on one regime path (N, T) and the sequences: the sites' own densities."""
    data = {"z": jnp.swapaxes(z, 0, 1), "x": jnp.swapaxes(x, 0, 1)}
    if spec.controls is not None:
        data["u"] = jnp.swapaxes(u, 0, 1)
    model = handlers.condition(handlers.substitute(spec.model, params), data)
    tr = handlers.trace(handlers.seed(model, 0)).get_trace(
        num_sequences=z.shape[0], num_steps=z.shape[1], act=act, input_stats=input_stats,
        pooled=spec.unit_pooled(NOISE))
    assert all(tr[k]["is_observed"] for k in data)
    return sum(tr[k]["fn"].log_prob(tr[k]["value"]).sum(0) for k in data)


@pytest.mark.parametrize("name", list(SPECS))
def test_generative_densities_enumerated_equal_the_likelihood(drawn, name):
    """log sum_z prod_t p(z_t | ...) p(x_t | ...) (p(u_t | ...)) from the generative model's
    sites, by brute force over the K^T regime paths, is ``fit.log_likelihood`` of sequences the
    ancestral sampler drew; on the drawn path it is the likelihood's complete-data log joint."""
    fit, _, seqs = drawn[name]
    spec, K, N, T = fit.spec, fit.spec.num_states, 3, 4
    z, x, u = (jnp.asarray(a[:N, :T]) for a in seqs)
    paths = jnp.asarray(list(itertools.product(range(K), repeat=T)))  # (K^T, T)

    @jax.jit
    def enumerate_paths(params, x, u):
        def one(path):
            return _site_log_probs(spec, params, jnp.broadcast_to(path, (N, T)), x, u, u,
                                   fit.input_stats)

        return jax.vmap(one)(paths), _site_log_probs(spec, params, z, x, u, u, fit.input_stats)

    per_path, drawn = enumerate_paths(fit.params, x, u)
    got = jax.nn.logsumexp(per_path, 0)
    np.testing.assert_allclose(got, fit.log_likelihood(x, u), rtol=1e-10, atol=1e-10)

    # the drawn path: log pi0 + sum log trans + sum log lik (+ controls) from the potentials
    log_pi0, log_trans, log_lik = _potentials(spec, fit.params, fit._design(x, u))
    n = jnp.arange(N)[:, None]
    complete = (log_pi0[z[:, 0]] + log_trans[n, jnp.arange(T - 1), z[:, :-1], z[:, 1:]].sum(1)
                + log_lik[n, jnp.arange(T), z].sum(1))
    np.testing.assert_allclose(drawn, complete, rtol=1e-10, atol=1e-10)


def test_log_likelihood_of_the_model_is_the_fits(drawn):
    """``numpyro.infer.log_likelihood`` counts the ``trajectory`` factor as the observed site:
    per draw and sequence it is ``fit.log_likelihood`` (ragged lengths, two draws)."""
    fit, act, (_, x, _) = drawn["open-loop"]
    spec = fit.spec
    other = dict(fit.params)
    other["trans_logits"] = other["trans_logits"][::-1]
    x, act = x[:3], act[:3]
    lengths = np.array([30, 22, 12])
    b = spec.batch(x, act, lengths=lengths)
    draws = {k: jnp.stack([v, other[k]]) for k, v in fit.params.items()}
    ll = log_likelihood(spec.model, draws, b.obs, b.act, b.lengths, fit.input_stats)
    assert set(ll) == {"trajectory"} and ll["trajectory"].shape == (2, 3)
    for s, params in enumerate((fit.params, other)):
        want = _fit("open-loop", params).log_likelihood(x, act, lengths=lengths)
        np.testing.assert_allclose(ll["trajectory"][s], want, rtol=1e-10, atol=1e-10)
    assert not np.allclose(ll["trajectory"][0], ll["trajectory"][1])


def test_prior_predictive_and_bad_arguments():
    """Predictive draws the sites it is not given from their priors, then the sequences. The
    Dirichlet and inverse-Wishart sites are given here: their gamma samplers compile for ~2 s
    each on 2 cores (a full prior predictive of this spec compiled in 9-20 s)."""
    spec = SPECS["open-loop"]
    S, N, T = 3, 2, 5
    given = {k: jnp.broadcast_to(v, (S,) + v.shape) for k, v in _params(spec).items()
             if k in ("init_probs", "init_cov", "dyn_cov")}
    act = jnp.zeros((N, T, 1))
    pooled = spec.unit_pooled(NOISE)
    out = jax.jit(lambda key: Predictive(spec.model, posterior_samples=given)(
        key, num_sequences=N, num_steps=T, act=act, pooled=pooled))(jax.random.key(0))
    assert out["z"].shape == (S, T, N) and out["x"].shape == (S, T, N, 2)
    assert {"init_weights", "dyn_weights", "trans_logits", "trans_weights"} <= set(out)
    assert not set(given) & set(out)
    w = np.asarray(out["dyn_weights"])
    assert w.shape == (S, 3, 2, 6) and np.all(np.isfinite(w)) and not np.allclose(w[0], w[1])
    assert np.all((np.asarray(out["z"]) >= 0) & (np.asarray(out["z"]) < 3))
    model = SPECS["open-loop"].model
    seeded = handlers.seed(model, 0)
    with pytest.raises(ValueError, match="num_steps"):
        seeded(num_sequences=2, act=np.zeros((2, 5, 1)), pooled=pooled)
    with pytest.raises(ValueError, match="act: an open-loop model"):
        seeded(num_sequences=2, num_steps=5, pooled=pooled)
    with pytest.raises(ValueError, match="act: expected shape"):
        seeded(num_sequences=2, num_steps=5, act=np.zeros((2, 4, 1)), pooled=pooled)
    with pytest.raises(ValueError, match="pooled"):
        seeded(num_sequences=2, num_steps=5, act=np.zeros((2, 5, 1)))
    with pytest.raises(ValueError, match="only the generative model"):
        seeded(np.zeros((2, 5, 2)), np.zeros((2, 5, 1)), num_steps=5)
