"""Pins behaviour checked nowhere else, each against an independent computation:

* K > 1 forecasts ("mode" and "mean") against a plain-numpy forward filter and rollout written
  from the definition in :mod:`hybrid_ppl.forecast` (lags 1 and 2, linear recurrent
  transitions, regimes that switch within the horizon);
* the conjugate dynamics M-step is the exact MAP of the expected complete-data log likelihood
  plus the NumPyro log prior of the block (zero gradient, and a local maximum), full and diag
  noise with non-default priors;
* ``Recurrent.expected_log_trans`` equals the direct sum over pairwise marginals.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.scipy.stats import multivariate_normal, norm
from numpyro.infer.util import log_density

import hybrid_ppl as hp
from hybrid_ppl.components import GaussianRegression, Linear, Neural, Polynomial, Stationary
from hybrid_ppl.components.transitions import TransitionStats

K, D, U = 3, 2, 1


# ---- 1. forecasts with several regimes --------------------------------------------------------
def _switching_params(L):
    """Regime k is likely in sector k of the plane (and is pushed by the input), and its
    dynamics spiral towards a point in sector k+1, so the state keeps changing regime."""
    th = 2 * np.pi * np.arange(K) / K
    targets = 1.5 * np.stack([np.cos(th), np.sin(th)], 1)
    B = np.array([[0.3, -0.2], [-0.25, 0.1], [0.15, 0.3]])
    W = []
    for k, a in enumerate([0.25, 0.3, 0.35]):
        rot = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
        A = [0.85 * rot] if L == 1 else [0.75 * rot, 0.1 * np.eye(D)]
        c = (np.eye(D) - sum(A)) @ targets[(k + 1) % K]
        W.append(np.concatenate(A + [B[k][:, None], c[:, None]], 1))
    R = np.log(0.8 * np.eye(K) + 0.2 / K) + np.array([[0.0, 0.3, -0.2],
                                                     [0.1, 0.0, 0.2],
                                                     [-0.3, 0.25, 0.0]])
    trans_w = np.concatenate([4 * np.stack([np.cos(th), np.sin(th)], 1),
                              np.array([[1.0], [-1.0], [0.5]])], 1)
    return {
        "init_probs": np.array([0.5, 0.3, 0.2]),
        "init_weights": np.array([[[0.5], [0.0]], [[0.0], [0.5]], [[-0.5], [-0.5]]]),
        "init_cov": np.stack([np.eye(D), 2 * np.eye(D), 0.5 * np.eye(D)]),
        "dyn_weights": np.stack(W),
        "dyn_cov": np.stack([s * np.array([[1.0, 0.3], [0.3, 1.0]]) for s in (0.01, 0.02, 0.015)]),
        "trans_logits": R,
        "trans_weights": trans_w,
    }


def _np_log_softmax(a):
    a = a - a.max(-1, keepdims=True)
    return a - np.log(np.exp(a).sum(-1, keepdims=True))


def _np_log_trans(p, x, u):
    """(K, K) log p(z' = j | z = i, x, u) for the linear recurrent transitions (no
    standardisation)."""
    g = p["trans_weights"] @ np.concatenate([x, u])
    return _np_log_softmax(p["trans_logits"] + g[None, :])


def _np_gauss(y, mean, cov):
    r = y - mean
    return -0.5 * (len(y) * np.log(2 * np.pi) + np.linalg.slogdet(cov)[1]
                   + r @ np.linalg.solve(cov, r))


def _np_features(hist, u):
    """hist: list of L states, newest first."""
    return np.concatenate(list(hist) + [u, [1.0]])


def _simulate(p, L, T, rng):
    z = rng.choice(K, p=p["init_probs"])
    xs, us = [], rng.uniform(-1, 1, size=(T, U))
    for t in range(T):
        if t > 0:
            z = rng.choice(K, p=np.exp(_np_log_trans(p, xs[-1], us[t - 1])[z]))
        if t < L:
            x = rng.multivariate_normal(p["init_weights"][z, :, 0], p["init_cov"][z])
        else:
            X = _np_features(xs[-1:-L - 1:-1], us[t - 1])
            x = rng.multivariate_normal(p["dyn_weights"][z] @ X, p["dyn_cov"][z])
        xs.append(x)
    return np.array(xs), us


def _np_filter(p, L, x, u):
    """(T, K) log p(z_t | x_{0:t}, u_{0:t-1}) by the forward algorithm."""
    T = len(x)
    out = np.zeros((T, K))
    for t in range(T):
        if t < L:
            ll = np.array([_np_gauss(x[t], p["init_weights"][k, :, 0], p["init_cov"][k])
                           for k in range(K)])
        else:
            X = _np_features(x[t - 1::-1][:L], u[t - 1])
            ll = np.array([_np_gauss(x[t], p["dyn_weights"][k] @ X, p["dyn_cov"][k])
                           for k in range(K)])
        if t == 0:
            prior = np.log(p["init_probs"])
        else:
            prior = np.logaddexp.reduce(out[t - 1][:, None] + _np_log_trans(p, x[t - 1], u[t - 1]),
                                        axis=0)
        a = prior + ll
        out[t] = a - np.logaddexp.reduce(a)
    return out


def _np_rollout(p, L, x, u, log_filt, t, H, mode, bound=lambda v: v, window=list):
    """Forecast x_{t+1..t+H} from start t; returns (H, D) and the regime path (mode only).
    ``bound`` is applied to every forecast state, ``window`` to the lags of every feature."""
    hist = [x[t - l] for l in range(L)]  # x_t, ..., x_{t-L+1}
    z = int(np.argmax(log_filt[t]))
    b = np.exp(log_filt[t])
    preds, path = [], [z]
    for h in range(H):
        ut = u[t + h]  # the recorded action applied at step t+h
        P = np.exp(_np_log_trans(p, hist[0], ut))
        means = p["dyn_weights"] @ _np_features(window(hist), ut)  # (K, D)
        if mode == "mode":
            z = int(np.argmax(P[z]))
            path.append(z)
            xn = means[z]
        else:
            b = b @ P
            xn = b @ means
        xn = bound(xn)
        preds.append(xn)
        hist = [xn] + hist[:-1]
    return np.array(preds), path


@pytest.fixture(scope="module")
def switching_data():
    rng = np.random.default_rng(7)
    out = {}
    for L in (1, 2):
        p = _switching_params(L)
        seqs = [_simulate(p, L, T, rng) for T in (36, 29, 22)]
        out[L] = p, seqs
    return out


@pytest.mark.parametrize("mode", ["mode", "mean"])
@pytest.mark.parametrize("L", [1, 2])
def test_forecast_several_regimes_matches_numpy_rollout(switching_data, L, mode):
    p, seqs = switching_data[L]
    spec = hp.RARHMM(K, D, U, transitions=Linear(), dynamics=hp.AutoRegressive(lags=L))
    fit = hp.FitResult(spec=spec, params={k: jnp.asarray(v) for k, v in p.items()},
                       history=np.zeros(1))
    H = 6
    obs, act = [s[0] for s in seqs], [s[1] for s in seqs]
    pred = fit.forecast(obs, act, horizon=H, mode=mode)
    T_max = max(len(o) for o in obs)
    assert pred.shape == (len(seqs), T_max, H, D)

    switched, starts = 0, 0
    for n, (x, u) in enumerate(seqs):
        T = len(x)
        log_filt = _np_filter(p, L, x, u)
        np.testing.assert_allclose(np.exp(log_filt).sum(-1), 1.0, atol=1e-12)
        for t in range(T_max):
            ok = np.array([t >= L - 1 and t + h <= T - 1 for h in range(1, H + 1)])
            assert np.isnan(pred[n, t][~ok]).all(), (n, t)
            if not ok.any():
                continue
            ref, path = _np_rollout(p, L, x, u, log_filt, t, int(ok.sum()), mode)
            np.testing.assert_allclose(pred[n, t][ok], ref, rtol=1e-9, atol=1e-10,
                                       err_msg=f"sequence {n}, start {t}")
            if mode == "mode" and ok.all():
                starts += 1
                switched += len(set(path)) > 1
    if mode == "mode":  # the test has power: regimes change within the horizon
        assert switched >= 0.5 * starts, (switched, starts)


def test_forecast_clips_to_the_training_range(switching_data):
    """With an explosive regime the unbounded mode rollout leaves the data's range, and the
    default one is the numpy rollout clipped at every step to the range widened by its width
    on each side."""
    p, seqs = switching_data[1]
    p = dict(p)
    p["dyn_weights"] = p["dyn_weights"] * 3.0  # every regime unstable
    spec = hp.RARHMM(K, D, U, transitions=Linear())
    obs, act = [s[0] for s in seqs], [s[1] for s in seqs]
    data = hp.data.standardization(spec.batch(obs, act))  # only its range, as the reference
    stats = hp.data.Standardization(0 * data.loc, 0 * data.scale + 1, data.low, data.high)
    fit = hp.FitResult(spec=spec, params={k: jnp.asarray(v) for k, v in p.items()},
                       history=np.zeros(1), input_stats=stats)
    lo, hi = np.asarray(stats.low[:D]), np.asarray(stats.high[:D])
    lo, hi = lo - (hi - lo), hi + (hi - lo)
    H = 8
    free = fit.forecast(obs, act, horizon=H, clip=None)
    assert np.nanmax(np.abs(free)) > 10 * np.abs(np.concatenate(obs)).max()
    pred = fit.forecast(obs, act, horizon=H)
    x, u = seqs[0]
    log_filt = _np_filter(p, 1, x, u)
    for t in range(len(x) - H):
        ref, _ = _np_rollout(p, 1, x, u, log_filt, t, H, "mode", lambda v: np.clip(v, lo, hi))
        np.testing.assert_allclose(pred[0, t], ref, rtol=1e-9, atol=1e-10)
    assert np.all((pred[~np.isnan(pred[..., 0])] >= lo - 1e-12)
                  & (pred[~np.isnan(pred[..., 0])] <= hi + 1e-12))
    with pytest.raises(ValueError, match="clip"):
        fit.forecast(obs, act, horizon=H, clip=-1.0)
    # a known box on top (bounds=): the numpy rollout clipped to both boxes at every step; an
    # infinite box changes nothing; the training range as the box is clip=0
    mid, half = (lo + hi) / 2, (hi - lo) / 8
    box = (mid - half, mid + half)
    boxed = fit.forecast(obs, act, horizon=H, bounds=box)
    for t in range(len(x) - H):
        ref, _ = _np_rollout(p, 1, x, u, log_filt, t, H, "mode",
                             lambda v: np.clip(np.clip(v, lo, hi), *box))
        np.testing.assert_allclose(boxed[0, t], ref, rtol=1e-9, atol=1e-10)
    inf = np.full(D, np.inf)
    np.testing.assert_array_equal(fit.forecast(obs, act, horizon=H, bounds=(-inf, inf)), pred)
    np.testing.assert_array_equal(
        fit.forecast(obs, act, horizon=H, clip=None, bounds=(stats.low[:D], stats.high[:D])),
        fit.forecast(obs, act, horizon=H, clip=0.0))
    # a periodic column (an angle that wraps) is wrapped into [low, high) instead of clipped
    periodic = np.arange(D) == 0
    wrapped = fit.forecast(obs, act, horizon=H, bounds=(*box, periodic))

    def wrap_box(v):
        v = np.clip(v, lo, hi)
        return np.where(periodic, box[0] + np.mod(v - box[0], box[1] - box[0]),
                        np.clip(v, *box))

    assert not np.allclose(wrapped[0, :-H], boxed[0, :-H])  # the wrap acts on these data
    for t in range(len(x) - H):
        ref, _ = _np_rollout(p, 1, x, u, log_filt, t, H, "mode", wrap_box)
        np.testing.assert_allclose(wrapped[0, t], ref, rtol=1e-9, atol=1e-10)
    for bad in ((lo, hi[:-1]), (hi, lo), (lo * np.nan, hi), "box", (lo, hi, periodic[:-1]),
                (lo, hi, periodic.astype(float)), (-inf, inf, periodic)):
        with pytest.raises(ValueError, match="bounds"):
            fit.forecast(obs, act, horizon=H, bounds=bad)


def test_forecast_modes_differ_when_the_belief_is_mixed(switching_data):
    """Guards the comparison above: with these parameters the two modes give clearly different
    forecasts, so a swapped mode cannot pass it."""
    p, seqs = switching_data[1]
    x, u = seqs[0]
    log_filt = _np_filter(p, 1, x, u)
    diffs = [np.abs(_np_rollout(p, 1, x, u, log_filt, t, 6, "mode")[0]
                    - _np_rollout(p, 1, x, u, log_filt, t, 6, "mean")[0]).max()
             for t in range(len(x) - 6)]
    assert np.max(diffs) > 1e-2


# ---- 2. the conjugate dynamics M-step is the exact MAP ------------------------------------------
def _chol_param(cov):
    """Unconstrained (K, D, D): strictly lower part of the Cholesky factor, log of its diagonal."""
    Lc = np.linalg.cholesky(cov)
    diag = np.diagonal(Lc, axis1=-2, axis2=-1)
    return np.tril(Lc, -1) + np.log(diag)[..., None] * np.eye(cov.shape[-1])


def _cov_from_param(theta):
    Dd = theta.shape[-1]
    diag = jnp.exp(jnp.diagonal(theta, axis1=-2, axis2=-1))
    Lc = jnp.tril(theta, -1) + diag[..., None] * jnp.eye(Dd)
    return Lc @ jnp.swapaxes(Lc, -1, -2)


@pytest.mark.parametrize("noise,shrinkage", [("full", 0.0), ("diag", 0.0), ("full", 4.0)])
def test_dynamics_m_step_is_the_exact_map(noise, shrinkage):
    """(shrinkage > 0: the prior is centred on the data's pooled fit, with a data-shaped
    precision; ignoring either in the closed form fails the zero-gradient check.)"""
    L = 2
    prior = GaussianRegression(weight_precision=2.5, noise_scale=0.7, noise_dof=3.5, noise=noise,
                               shrinkage=shrinkage)
    spec = hp.ARHMM(K, D, U, transitions=Stationary(),
                    dynamics=hp.AutoRegressive(lags=L, prior=prior))
    rng = np.random.default_rng(3)
    lens = (30, 22, 17)
    obs = [np.cumsum(rng.normal(scale=0.3, size=(T, D)), 0) for T in lens]
    act = [rng.uniform(-1, 1, size=(T, U)) for T in lens]
    d = spec.design(spec.batch(obs, act))
    N, T_max = len(lens), max(lens)
    valid = np.arange(T_max)[None, :] < np.array(lens)[:, None]
    smoothed = rng.dirichlet(np.ones(K) * 0.7, size=(N, T_max)) * valid[..., None]
    pair_valid = valid[:, 1:] & valid[:, :-1]
    pairwise = smoothed[:, :-1, :, None] * smoothed[:, 1:, None, :] * pair_valid[..., None, None]
    params = spec.init_params(jax.random.key(0))
    m_step = jax.jit(lambda d, s, pw: spec.m_step(params, (), d, s, pw)[0])  # Stationary: no
    new = m_step(d, jnp.asarray(smoothed), jnp.asarray(pairwise))  # optimiser state

    # the dynamics data, built here from the definition: x_t on [x_{t-1}, x_{t-2}, u_{t-1}, 1]
    Xs, ys, ws = [], [], []
    for n, T in enumerate(lens):
        for t in range(L, T):
            Xs.append(np.concatenate([obs[n][t - 1], obs[n][t - 2], act[n][t - 1], [1.0]]))
            ys.append(obs[n][t])
            ws.append(smoothed[n, t])
    Xs, ys, ws = map(jnp.asarray, (np.array(Xs), np.array(ys), np.array(ws)))
    F = Xs.shape[1]
    noise_site = "dyn_cov" if noise == "full" else "dyn_var"

    def to_site(theta):
        return _cov_from_param(theta) if noise == "full" else jnp.exp(theta)

    def lik(W, theta):
        means = jnp.einsum("mf,kdf->mkd", Xs, W)
        if noise == "full":
            cov = to_site(theta)
            lp = jnp.stack([multivariate_normal.logpdf(ys, means[:, k], cov[k])
                            for k in range(K)], 1)
        else:
            sd = jnp.sqrt(to_site(theta))
            lp = norm.logpdf(ys[:, None, :], means, sd[None]).sum(-1)
        return jnp.sum(ws * lp)

    def log_prior(W, theta):
        sites = {"dyn_weights": W, noise_site: to_site(theta)}
        return log_density(lambda: prior.sample("dyn", K, D, F, d.pooled), (), {}, sites)[0]

    def objective(W, theta):
        return lik(W, theta) + log_prior(W, theta)

    objective_j = jax.jit(objective)
    grads = jax.jit(lambda W, th: tuple(jax.grad(f, argnums=(0, 1))(W, th)
                                        for f in (objective, lik, log_prior)))
    W0 = jnp.asarray(new["dyn_weights"])
    theta0 = jnp.asarray(_chol_param(np.asarray(new["dyn_cov"])) if noise == "full"
                         else np.log(np.asarray(new["dyn_var"])))
    g_tot, g_lik, g_pri = grads(W0, theta0)
    for name, gt, gl, gp in zip(("weights", "noise"), g_tot, g_lik, g_pri, strict=True):
        scale = max(float(jnp.abs(gl).max()), float(jnp.abs(gp).max()))
        assert scale > 1e-2  # the prior matters: the likelihood gradient alone is not zero
        assert float(jnp.abs(gt).max()) <= 1e-6 * scale, (name, float(jnp.abs(gt).max()), scale)

    f0 = float(objective_j(W0, theta0))
    prng = np.random.default_rng(11)
    for _ in range(6):
        dW = prng.normal(size=W0.shape)
        dth = prng.normal(size=theta0.shape) * (np.tril(np.ones((D, D))) if noise == "full" else 1)
        for s in (1e-3, -1e-3, 3e-2, -3e-2):
            f = float(objective_j(W0 + s * dW, theta0 + s * dth))
            assert f < f0, (s, f - f0)

    assert set(new) == set(params)  # the M-step returns the sites the spec samples


# ---- 3. expected log transitions from the sufficient statistics ---------------------------------
@pytest.mark.parametrize("kind", ["linear", "neural", "polynomial"])
def test_expected_log_trans_equals_direct_sum(kind):
    tr = {"linear": Linear(), "neural": Neural((5,)), "polynomial": Polynomial(degree=2)}[kind]
    P = D + U
    rng = np.random.default_rng(5)
    p = tr.init(jax.random.key(1), K, P)
    p = {k: jnp.asarray(rng.normal(scale=2.0, size=np.shape(v))) for k, v in p.items()}
    p["trans_logits"] = jnp.asarray(rng.normal(scale=8.0, size=(K, K)))  # far from uniform
    lens = np.array([14, 9, 4])  # sequence lengths; T - 1 transition slots
    N, S = len(lens), lens.max() - 1
    inputs = rng.normal(size=(N, S, P))
    pair_valid = np.arange(S)[None, :] < (lens - 1)[:, None]
    inputs[~pair_valid] = rng.normal(scale=30.0, size=(int((~pair_valid).sum()), P))  # padding
    xi = rng.gamma(0.5, size=(N, S, K, K))
    xi = xi / xi.sum((-1, -2), keepdims=True) * pair_valid[..., None, None]
    stats = TransitionStats(total=jnp.asarray(xi.sum((0, 1))), into=jnp.asarray(xi.sum(-2)),
                            out_of=jnp.asarray(xi.sum(-1)))
    inputs = jnp.asarray(inputs)
    log_T = np.asarray(jax.jit(tr.log_trans)(p, inputs))
    assert log_T.shape == (N, S, K, K) and np.all(np.isfinite(log_T))
    direct = float(np.sum(xi * log_T))
    elt = jax.jit(tr.expected_log_trans)
    got = float(elt(p, stats, inputs))
    np.testing.assert_allclose(got, direct, rtol=1e-10)
    # and for one sequence without a batch axis
    got1 = float(elt(
        p, TransitionStats(jnp.asarray(xi[0].sum(0)), stats.into[0], stats.out_of[0]), inputs[0]))
    np.testing.assert_allclose(got1, float(np.sum(xi[0] * log_T[0])), rtol=1e-10)


# ---- 4. angles: seen on the circle, their increments regressed ----------------------------------
def _wrap(a):
    return np.mod(a + np.pi, 2 * np.pi) - np.pi


def _rotor_obs(rng, T):
    """Column 0 an angle spinning at ~1 rad per step, wrapped into [-pi, pi) (it crosses pi
    every few steps), column 1 a plain coordinate."""
    th = np.cumsum(1.0 + 0.1 * rng.standard_normal(T)) + rng.uniform(-np.pi, np.pi)
    return np.stack([_wrap(th), rng.normal(0, 1, T)], 1), rng.uniform(-1, 1, (T, U))


def _np_embed(hist):
    """States newest first; column 0 (an angle) of each becomes the cosine and sine of the
    newest one's angle, of an older one's offset from it."""
    return [np.concatenate([[np.cos(h[0] - r), np.sin(h[0] - r)], h[1:]])
            for h, r in zip(hist, [0.0] + [hist[0][0]] * (len(hist) - 1), strict=True)]


def _np_circle_mean(p, hist, u, embed=_np_embed):
    """(K, D) each regime's mean of the next state: the increment of column 0 on top of the
    newest state's angle."""
    means = p["dyn_weights"] @ _np_features(embed(hist), u)
    means[:, 0] += hist[0][0]
    return means


def _circle_params(p, L, rng):
    """``p`` with each lag's block of dynamics weights, and the transitions' weights, widened
    by a sine column after the angle's (cosine) one: parameters of the spec with
    ``angles=(0,)``."""
    def widen(W, blocks):
        cols = []
        for b in range(blocks):
            block = W[..., b * D:(b + 1) * D]
            cols += [block[..., :1], 0.3 * rng.standard_normal(block[..., :1].shape),
                     block[..., 1:]]
        return np.concatenate(cols + [W[..., blocks * D:]], -1)
    return p | {"dyn_weights": widen(p["dyn_weights"], L),
                "trans_weights": widen(p["trans_weights"], 1)}


def _np_circle_trans(p, x, u):
    """(K, K) log transition probabilities of the linear link reading ``[cos x_0, sin x_0,
    x_1, u]`` (no standardisation)."""
    return _np_log_trans(p, np.concatenate([[np.cos(x[0]), np.sin(x[0])], x[1:]]), u)


def _np_filter_angles(p, x, u, L=1, embed=_np_embed):
    """The forward algorithm with column 0 an angle: at t >= L the regime's Gaussian is
    evaluated at the increment ``wrap(x_t - x_{t-1})`` in that column, its mean on the
    features of ``embed([x_{t-1}, ..., x_{t-L}])``. Returns the normalised filter ``(T, K)``
    and ``log p(x | theta)``."""
    log_filt, total = np.zeros((len(x), K)), 0.0
    for t in range(len(x)):
        if t == 0:
            a = np.log(p["init_probs"])
        else:
            a = np.logaddexp.reduce(
                log_filt[t - 1][:, None] + _np_circle_trans(p, x[t - 1], u[t - 1]), axis=0)
        if t < L:
            a = a + np.array([_np_gauss(x[t], p["init_weights"][k, :, 0], p["init_cov"][k])
                              for k in range(K)])
        else:
            y = x[t].copy()
            y[0] = _wrap(x[t, 0] - x[t - 1, 0])
            X = _np_features(embed(list(x[t - 1::-1][:L])), u[t - 1])
            a = a + np.array([_np_gauss(y, p["dyn_weights"][k] @ X, p["dyn_cov"][k])
                              for k in range(K)])
        norm = np.logaddexp.reduce(a)
        log_filt[t], total = a - norm, total + norm
    return log_filt, total


def _np_rollout_angles(p, L, x, u, log_filt, t, H):
    """The mode rollout of the circle model from start t, column 0 wrapped at every step."""
    hist = [x[t - l] for l in range(L)]
    z = int(np.argmax(log_filt[t]))
    preds = []
    for h in range(H):
        z = int(np.argmax(np.exp(_np_circle_trans(p, hist[0], u[t + h]))[z]))
        xn = _np_circle_mean(p, hist, u[t + h])[z]
        xn[0] = _wrap(xn[0])
        preds.append(xn)
        hist = [xn] + hist[:-1]
    return np.array(preds)


@pytest.mark.parametrize("L", [1, 2])
def test_angles_likelihood_targets_and_forecasts_match_numpy(switching_data, L):
    """``angles=(0,)``, one and two lags: the likelihood is the forward algorithm on the
    increments taken the short way round with features on the circle (rtol 1e-10), the targets
    are those increments, the mode forecasts are the numpy rollout with the angle wrapped at
    every step, and every draw is wrapped. With two lags, features of the older lag's own
    angle instead of its offset from the newest score the data clearly differently."""
    rng = np.random.default_rng(3)
    p = _circle_params(switching_data[L][0], L, rng)
    seqs = [_rotor_obs(rng, T) for T in (30, 24)]
    obs, act = [s[0] for s in seqs], [s[1] for s in seqs]
    spec = hp.RARHMM(K, D, U, transitions=Linear(), dynamics=hp.AutoRegressive(lags=L),
                     angles=[0])
    assert spec.angles == (0,) and spec.feature_dim == D + 1
    fit = hp.FitResult(spec=spec, params={k: jnp.asarray(v) for k, v in p.items()},
                       history=np.zeros(1))
    ll = fit.log_likelihood(obs, act)
    absolute = lambda hist: [np.concatenate([[np.cos(h[0]), np.sin(h[0])], h[1:]])  # noqa: E731
                             for h in hist]
    for n, (x, u) in enumerate(seqs):
        np.testing.assert_allclose(ll[n], _np_filter_angles(p, x, u, L)[1], rtol=1e-10)
        if L == 2:
            assert abs(_np_filter_angles(p, x, u, L, absolute)[1] - ll[n]) > 20
    y = np.asarray(spec.targets(jnp.asarray(obs[0])[None]))[0]
    np.testing.assert_allclose(y[1:, 0], _wrap(np.diff(obs[0][:, 0])), atol=1e-12)
    np.testing.assert_array_equal(y[:, 1], obs[0][:, 1])
    assert np.abs(y[1:, 0]).max() <= np.pi < np.abs(np.diff(obs[0][:, 0])).max()

    H = 5
    pred = fit.forecast(obs, act, horizon=H)  # the default clip leaves an angle alone
    x, u = seqs[0]
    log_filt = _np_filter_angles(p, x, u, L)[0]
    for t in range(L - 1, len(x) - H):
        np.testing.assert_allclose(pred[0, t], _np_rollout_angles(p, L, x, u, log_filt, t, H),
                                   rtol=1e-9, atol=1e-10)
    assert np.all(np.abs(pred[..., 0][~np.isnan(pred[..., 0])]) <= np.pi)
    draws = fit.sample(seed=0, num_steps=40, num_sequences=3, act=np.zeros((3, 40, U)))
    assert np.all((draws[1][..., 0] >= -np.pi) & (draws[1][..., 0] < np.pi))


def test_angles_em_fits_an_ar2_rotor_seen_by_its_angle_only():
    """An angle observed without its velocity, ``theta_t = 1.8 theta_{t-1} - 0.8 theta_{t-2}
    + 0.3 u_{t-1} + 0.2`` + noise of 0.01 (about 1 rad per step: it wraps every few steps):
    with ``angles=(0,)`` and ``lags=2`` the features carry the velocity as the offset of
    ``theta_{t-2}`` on the circle, so EM's fit forecasts fresh data one step ahead to within
    twice the noise; the paper's model sees the jumps in its target and its older lag and is
    off by more than 0.1."""
    rng = np.random.default_rng(5)

    def rotor(N, T):
        act = rng.uniform(-1, 1, (N, T, 1))
        th = np.zeros((N, T))
        th[:, 0] = rng.uniform(-np.pi, np.pi, N)
        th[:, 1] = th[:, 0] + 1.0
        for t in range(2, T):
            th[:, t] = (1.8 * th[:, t - 1] - 0.8 * th[:, t - 2] + 0.3 * act[:, t - 1, 0] + 0.2
                        + 0.01 * rng.standard_normal(N))
        return _wrap(th)[..., None], act

    obs, act = rotor(4, 100)
    assert np.sum(np.abs(np.diff(obs[..., 0], axis=1)) > np.pi) > 50  # many wraps
    test, test_act = rotor(2, 60)
    rmse = []
    for a in ((0,), ()):
        fit = hp.ARHMM(1, 1, 1, dynamics=hp.AutoRegressive(lags=2), angles=a).fit(
            obs, act, num_iters=5, progress=False)
        err = _wrap(fit.forecast(test, test_act, horizon=1, clip=None)[:, 1:-1, 0, 0]
                    - test[:, 2:, 0])
        rmse.append(float(np.sqrt(np.mean(err ** 2))))
    print("one-step RMSE (angles, none)", rmse)
    assert rmse[0] < 0.02 and rmse[1] > 0.1, rmse


def test_angles_em_recovers_the_dynamics_of_a_wrapping_rotor(tmp_path):
    """theta_t = wrap(theta_{t-1} + 0.5 omega_{t-1}) + noise: EM with ``angles=(0,)`` recovers
    the linear dynamics of the increments (no weight on the angle's cosine and sine); the
    paper's model (no angles) must spend its one regime on the wraps and gets them wrong.
    The spec's angles survive save / load."""
    rng = np.random.default_rng(11)
    N, T = 6, 120
    A = np.array([[1.0, 0.5], [0.0, 0.95]])
    Bc = np.array([[0.0, 0.0], [0.2, 0.1]])  # B (u) and c per row
    obs, act = np.zeros((N, T, 2)), rng.uniform(-1, 1, (N, T, 1))
    obs[:, 0] = np.stack([rng.uniform(-np.pi, np.pi, N), rng.uniform(1.5, 2.5, N)], 1)
    for t in range(1, T):
        y = obs[:, t - 1] @ A.T + act[:, t - 1] * Bc[:, 0] + Bc[:, 1]
        y += 0.01 * rng.standard_normal((N, 2))
        obs[:, t] = np.stack([_wrap(y[:, 0]), y[:, 1]], 1)
    assert np.sum(np.abs(np.diff(obs[..., 0], axis=1)) > np.pi) > 50  # many wraps
    fits = [hp.ARHMM(1, 2, 1, angles=a).fit(obs, act, num_iters=20, progress=False)
            for a in ((0,), ())]
    W = [f.dynamics_matrices() for f in fits]
    # on [cos theta, sin theta, omega]: the angle's row is its increment, 0.5 omega
    np.testing.assert_allclose(W[0]["A"][0, 0], [[0.0, 0.0, 0.5], [0.0, 0.0, 0.95]], atol=0.02)
    np.testing.assert_allclose(W[0]["B"][0, :, 0], Bc[:, 0], atol=0.02)
    np.testing.assert_allclose(W[0]["c"][0], Bc[:, 1], atol=0.05)
    assert np.abs(W[1]["A"][0, 0] - A).max() > 0.1
    fits[0].save(tmp_path / "rotor.npz")
    back = hp.FitResult.load(tmp_path / "rotor.npz")
    assert back.spec == fits[0].spec and back.spec.angles == (0,)


@pytest.mark.parametrize("bad", [(2,), (0, 0), (-1,), (0.5,), "0", (True,)])
def test_angles_validation(bad):
    with pytest.raises(ValueError, match="angles"):
        hp.RARHMM(2, 2, 1, angles=bad)
