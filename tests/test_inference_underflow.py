"""Sequential kernels stay exact where probability space underflows (regression tests).

Two situations a probability-space filter gets wrong: (a) every path that explains the data goes
through a transition below ~1e-308 (log-prob -800; a near-deterministic model such as a
bouncing ball with 1e-16 process noise makes such contrasts real): ``exp(log_trans)`` is 0, so
``log_marginal`` was ``-inf`` and the smoothed marginals all 0; (b) a filtered probability
itself below ~1e-308 that the later data make dominant: it was dropped, and ``log_marginal`` came
out finite but wrong by 400 nats.
"""

import jax
import numpy as np
import pytest
from jax.scipy.special import logsumexp

from hybrid_ppl import inference as inf
from test_inference import Brute, lognorm

K, T = 3, 5  # the shape of test_inference's brute-force cases (shared compiles)


def through_tiny_transition(stationary):
    """Every path must enter state 1 at t = 3, and every transition into state 1 costs ~-800."""
    rng = np.random.default_rng(20)
    raw = rng.normal(size=(K, K) if stationary else (T - 1, K, K))
    if stationary:
        raw[:, 1] = -800.0
    else:
        raw[2, :, 1] = -800.0
    lp = np.asarray(lognorm(rng.normal(size=K)))
    lt = np.asarray(lognorm(raw))
    ll = 2.0 * rng.normal(size=(T, K))
    ll[3, [0, 2]] = -np.inf
    return lp, lt, ll


def hidden_filtered_state():
    """``p(z_0 = 1) = e^-800`` (underflows), ordinary transitions (state 1 is absorbing), and the
    data make state 1 the explanation: ``log p(y) = -800 + O(e^-400)``, not -1200."""
    lp = np.asarray(lognorm(np.array([0.0, -800.0, 0.0])))
    lt = np.full((K, K), -np.inf)
    lt[[0, 0, 2, 2], [0, 2, 0, 2]] = np.log(0.5)
    lt[1, 1] = 0.0
    ll = np.zeros((T, K))
    ll[1:, [0, 2]] = -300.0
    return lp, lt, ll


CASES = {
    "tiny transition, time-varying": lambda: through_tiny_transition(False),
    "tiny transition, stationary": lambda: through_tiny_transition(True),
    "hidden filtered state": hidden_filtered_state,
}


def brute_log_filtered(bf, lp, lt, ll):
    """``log p(z_t | y_{0:t})`` exactly, in log space (``Brute.filtered`` underflows)."""
    lt = np.broadcast_to(lt, (T - 1, K, K))
    p = bf.paths
    out = np.full((T, K), -np.inf)
    for t in range(T):
        lj = lp[p[:, 0]] + ll[np.arange(t + 1), p[:, : t + 1]].sum(1)
        for s in range(t):
            lj = lj + lt[s][p[:, s], p[:, s + 1]]
        for k in range(K):
            out[t, k] = logsumexp(lj[p[:, t] == k])
        out[t] -= logsumexp(out[t])
    return out


def assert_log_close(x, y, atol=1e-9):
    x, y = np.asarray(x), np.asarray(y)
    np.testing.assert_array_equal(np.isneginf(x), np.isneginf(y))
    fin = np.isfinite(y)
    np.testing.assert_allclose(x[fin], y[fin], rtol=0, atol=atol)


@pytest.mark.parametrize("case", CASES)
def test_filter_and_smoother_are_exact_under_underflow(case):
    lp, lt, ll = CASES[case]()
    bf = Brute(lp, lt, ll)
    assert -850 < bf.log_marginal < -750  # the data are explained, at ~e^-800
    lf = brute_log_filtered(bf, lp, lt, ll)
    post = inf.smoother(lp, lt, ll)
    filt = inf.forward_filter(lp, lt, ll)
    for lm in (post.log_marginal, filt.log_marginal):
        np.testing.assert_allclose(lm, bf.log_marginal, rtol=0, atol=1e-9)
    assert_log_close(post.log_filtered, lf)
    assert_log_close(filt.log_filtered, lf)
    np.testing.assert_allclose(post.smoothed, bf.smoothed, atol=1e-10)
    np.testing.assert_allclose(post.pairwise, bf.pairwise, atol=1e-10)
    summed = inf.smoother(lp, lt, ll, sum_pairwise=True)
    np.testing.assert_allclose(summed.pairwise, bf.pairwise.sum(0), atol=1e-10)
    sm = np.asarray(jax.nn.softmax(lf + np.asarray(inf.backward_messages(lt, ll)), axis=-1))
    np.testing.assert_allclose(sm, bf.smoothed, atol=1e-10)


@pytest.mark.parametrize("case", CASES)
def test_gradients_are_exact_under_underflow(case):
    lp, lt, ll = CASES[case]()
    bf = Brute(lp, lt, ll)

    def logZ(lt, ll):
        return inf.forward_filter(lp, lt, ll).log_marginal

    g_lt, g_ll = jax.grad(logZ, argnums=(0, 1))(lt, ll)
    np.testing.assert_allclose(g_ll, bf.smoothed, atol=1e-10)
    target = bf.pairwise if lt.ndim == 3 else bf.pairwise.sum(0)
    np.testing.assert_allclose(g_lt, target, atol=1e-10)


def test_batched_kernels_are_exact_under_underflow():
    """The EM path: batched, ragged (NaN padding), time-varying, summed pairwise."""
    lp, lt, ll = through_tiny_transition(False)
    L = 4  # still crosses the ~-800 transition 2 -> 3
    lts, lls = np.stack([lt, lt]), np.stack([ll, ll])
    lts[1, L - 1 :], lls[1, L:] = np.nan, np.nan
    lengths = np.array([T, L])
    post = inf.smoother_batch(lp, lts, lls, lengths)
    summed = inf.smoother_batch(lp, lts, lls, lengths, sum_pairwise=True)
    filt = inf.filter_batch(lp, lts, lls, lengths)
    for n, bf in enumerate([Brute(lp, lt, ll), Brute(lp, lt[: L - 1], ll[:L])]):
        Ln = lengths[n]
        for lm in (post.log_marginal[n], summed.log_marginal[n], filt.log_marginal[n]):
            np.testing.assert_allclose(lm, bf.log_marginal, rtol=0, atol=1e-9)
        np.testing.assert_allclose(post.smoothed[n, :Ln], bf.smoothed, atol=1e-10)
        np.testing.assert_allclose(post.pairwise[n, : Ln - 1], bf.pairwise, atol=1e-10)
        np.testing.assert_allclose(summed.pairwise[n], bf.pairwise.sum(0), atol=1e-10)
        np.testing.assert_allclose(filt.log_filtered[n, :Ln], post.log_filtered[n, :Ln], atol=1e-12)


def test_sampler_is_exact_under_underflow():
    lp, lt, ll = through_tiny_transition(False)
    bf = Brute(lp, lt, ll)
    S = 20_000
    s = np.asarray(inf.sample_posterior(jax.random.key(4), lp, lt, ll, num_samples=S))
    codes = s @ (K ** np.arange(T)[::-1])  # same order as itertools.product
    assert np.all(bf.w[codes] > 0)  # only paths that explain the data
    counts = np.bincount(codes, minlength=K**T)
    big = bf.w * S >= 5
    obs = np.append(counts[big], counts[~big].sum())
    exp = np.append(S * bf.w[big], S * bf.w[~big].sum())
    chi2, df = np.sum((obs - exp) ** 2 / exp), len(obs) - 1
    assert chi2 < df + 5 * np.sqrt(2 * df), (chi2, df)
