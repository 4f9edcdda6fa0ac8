"""Sequential inference core vs brute-force enumeration over all K^T paths."""

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hybrid_ppl import inference as inf
from hybrid_ppl.inference import batching, hmm

SHAPES = [(2, 4), (3, 5)]  # (K, T): few distinct shapes, JAX compiles dominate
SEEDS = [0, 1, 2]


def lognorm(x, axis=-1):
    return np.array(x - jax.scipy.special.logsumexp(x, axis=axis, keepdims=True))


def draw(K, T, seed, stationary=False, zeros=False, scale=2.0):
    """Random (log_pi0, log_trans, log_lik); ``zeros`` puts structural -inf in the transitions."""
    rng = np.random.default_rng(seed)
    lt_raw = rng.normal(size=(K, K) if stationary else (T - 1, K, K))
    if zeros:  # forbid i -> (i+1) % K everywhere (rows keep K-1 >= 1 allowed entries)
        idx = np.arange(K)
        lt_raw[..., idx, (idx + 1) % K] = -np.inf
    lp = np.asarray(lognorm(rng.normal(size=K)))
    lt = np.asarray(lognorm(lt_raw))
    ll = scale * rng.normal(size=(T, K))
    return lp, lt, ll


class Brute:
    """Exact posterior quantities by enumerating every path (numpy, float64)."""

    def __init__(self, lp, lt, ll, mask=None):
        T, K = ll.shape
        lt = np.broadcast_to(lt, (T - 1, K, K))
        if mask is not None:
            ll = np.where(np.asarray(mask)[:, None], ll, 0.0)
        self.paths = np.array(list(itertools.product(range(K), repeat=T)))
        p = self.paths
        lj = lp[p[:, 0]] + ll[np.arange(T), p].sum(1)
        for t in range(T - 1):
            lj = lj + lt[t][p[:, t], p[:, t + 1]]
        self.log_joint = lj
        self.log_marginal = float(jax.scipy.special.logsumexp(lj))
        w = np.exp(lj - self.log_marginal)
        self.w = w
        self.smoothed = np.zeros((T, K))
        self.pairwise = np.zeros((T - 1, K, K))
        self.filtered = np.zeros((T, K))
        for t in range(T):
            np.add.at(self.smoothed[t], p[:, t], w)
            # filtered: p(z_t | y_{0:t}) from the joint of the prefix
            lpre = lp[p[:, 0]] + ll[np.arange(t + 1), p[:, : t + 1]].sum(1)
            for s in range(t):
                lpre = lpre + lt[s][p[:, s], p[:, s + 1]]
            f = np.zeros(K)
            np.add.at(f, p[:, t], np.exp(lpre - lpre.max()))
            self.filtered[t] = f / f.sum()
        for t in range(T - 1):
            np.add.at(self.pairwise[t], (p[:, t], p[:, t + 1]), w)
        self.map_path = p[np.argmax(lj)]


CASES = [
    (K, T, seed, stationary) for (K, T) in SHAPES for seed in SEEDS for stationary in (False, True)
]


@pytest.mark.parametrize("K,T,seed,stationary", CASES)
def test_smoother_matches_brute_force(K, T, seed, stationary):
    lp, lt, ll = draw(K, T, seed, stationary, zeros=seed == 2)
    bf = Brute(lp, lt, ll)
    post = inf.smoother(lp, lt, ll)
    np.testing.assert_allclose(post.log_marginal, bf.log_marginal, rtol=0, atol=1e-10)
    np.testing.assert_allclose(np.exp(post.log_filtered), bf.filtered, atol=1e-10)
    np.testing.assert_allclose(post.smoothed, bf.smoothed, atol=1e-10)
    np.testing.assert_allclose(post.pairwise, bf.pairwise, atol=1e-10)
    summed = inf.smoother(lp, lt, ll, sum_pairwise=True)
    np.testing.assert_allclose(summed.pairwise, bf.pairwise.sum(0), atol=1e-10)
    filt = inf.forward_filter(lp, lt, ll)
    np.testing.assert_allclose(filt.log_marginal, bf.log_marginal, atol=1e-10)
    np.testing.assert_allclose(filt.log_filtered, post.log_filtered, atol=1e-12)
    np.testing.assert_array_equal(inf.viterbi(lp, lt, ll), bf.map_path)


@pytest.mark.parametrize("K,T", SHAPES)
def test_backward_messages_match_brute_force(K, T):
    lp, lt, ll = draw(K, T, 3)
    bf = Brute(lp, lt, ll)
    log_beta = np.asarray(inf.backward_messages(lt, ll))
    # p(z_t | y) ∝ p(z_t | y_{0:t}) beta_t
    sm = bf.filtered * np.exp(log_beta)
    np.testing.assert_allclose(sm / sm.sum(1, keepdims=True), bf.smoothed, atol=1e-10)
    np.testing.assert_allclose(jax.scipy.special.logsumexp(log_beta, axis=1), 0.0, atol=1e-12)
    np.testing.assert_allclose(log_beta[-1], -np.log(K), atol=1e-12)


@pytest.mark.parametrize("K,T", SHAPES)
def test_missing_observations(K, T):
    lp, lt, ll = draw(K, T, 4)
    mask = np.ones(T, bool)
    mask[1] = False
    mask[-1] = False
    ll_garbage = ll.copy()
    ll_garbage[~mask] = np.nan  # ignored at missing steps
    bf = Brute(lp, lt, ll, mask)
    post = inf.smoother(lp, lt, ll_garbage, mask)
    np.testing.assert_allclose(post.log_marginal, bf.log_marginal, atol=1e-10)
    np.testing.assert_allclose(post.smoothed, bf.smoothed, atol=1e-10)
    np.testing.assert_allclose(post.pairwise, bf.pairwise, atol=1e-10)
    np.testing.assert_allclose(np.exp(post.log_filtered), bf.filtered, atol=1e-10)
    np.testing.assert_array_equal(inf.viterbi(lp, lt, ll_garbage, mask), bf.map_path)


@pytest.mark.parametrize("stationary", [False, True])
def test_length_truncates(stationary):
    K, T, L = 3, 5, 3
    lp, lt, ll = draw(K, T, 5, stationary)
    bf = Brute(lp, lt if stationary else lt[: L - 1], ll[:L])
    post = inf.smoother(lp, lt, ll, length=L)
    np.testing.assert_allclose(post.log_marginal, bf.log_marginal, atol=1e-10)
    np.testing.assert_allclose(post.smoothed[:L], bf.smoothed, atol=1e-10)
    np.testing.assert_allclose(post.pairwise[: L - 1], bf.pairwise, atol=1e-10)
    assert np.all(np.asarray(post.smoothed[L:]) == 0.0)
    assert np.all(np.asarray(post.pairwise[L - 1 :]) == 0.0)
    assert np.all(np.isneginf(np.asarray(post.log_filtered[L:])))
    path = np.asarray(inf.viterbi(lp, lt, ll, length=L))
    np.testing.assert_array_equal(path[:L], bf.map_path)
    np.testing.assert_array_equal(path[L:], -1)


@pytest.mark.parametrize("stationary", [False, True])
def test_sampler_frequencies_match_posterior(stationary):
    K, T, S = 3, 5, 20_000
    lp, lt, ll = draw(K, T, 6, stationary, scale=0.7)
    bf = Brute(lp, lt, ll)
    samples = np.asarray(inf.sample_posterior(jax.random.key(0), lp, lt, ll, num_samples=S))
    assert samples.shape == (S, T) and samples.dtype == np.int32
    codes = samples @ (K ** np.arange(T)[::-1])  # same order as itertools.product
    counts = np.bincount(codes, minlength=K**T)
    expected = S * bf.w
    big = expected >= 5  # pool small cells into one
    obs = np.append(counts[big], counts[~big].sum())
    exp = np.append(expected[big], expected[~big].sum())
    chi2 = np.sum((obs - exp) ** 2 / exp)
    df = len(obs) - 1
    assert chi2 < df + 5 * np.sqrt(2 * df), (chi2, df)
    single = inf.sample_posterior(jax.random.key(1), lp, lt, ll)
    assert single.shape == (T,)
    # a truncated sequence samples -1 at padded steps and valid states before
    pad = np.asarray(inf.sample_posterior(jax.random.key(2), lp, lt, ll, length=3, num_samples=4))
    assert np.all(pad[:, 3:] == -1) and np.all(pad[:, :3] >= 0)


def test_sampler_respects_structural_zeros():
    K, T = 3, 5
    lp, lt, ll = draw(K, T, 7, zeros=True)
    s = np.asarray(inf.sample_posterior(jax.random.key(3), lp, lt, ll, num_samples=2000))
    assert not np.any(s[:, 1:] == (s[:, :-1] + 1) % K)


def test_online_filter_step_reproduces_forward_filter():
    K, T = 3, 5
    lp, lt, ll = draw(K, T, 8)
    filt = inf.forward_filter(lp, lt, ll)
    total, belief = inf.filter_start(lp, ll[0])
    beliefs = [belief]
    step = jax.jit(inf.filter_step)
    for t in range(1, T):
        log_norm, belief = step(belief, lt[t - 1], ll[t])
        total = total + log_norm
        beliefs.append(belief)
    np.testing.assert_allclose(total, filt.log_marginal, atol=1e-12)
    np.testing.assert_allclose(np.stack(beliefs), filt.log_filtered, atol=1e-12)
    with pytest.raises(ValueError, match="log_trans_t"):
        inf.filter_step(belief, lt[0][:2], ll[0])
    with pytest.raises(ValueError, match="log_lik_t"):
        inf.filter_step(belief, lt[0], ll[0][:2])


# ------------------------------------------------------------------------------ batches


def ragged_batch(K=3, T=6, lengths=(6, 3, 1, 5), seed=9, nan_pad=True):
    N = len(lengths)
    rng = np.random.default_rng(seed)
    lp = np.asarray(lognorm(rng.normal(size=(N, K))))
    lt = np.asarray(lognorm(rng.normal(size=(N, T - 1, K, K))))
    ll = 2 * rng.normal(size=(N, T, K))
    lengths = np.asarray(lengths)
    if nan_pad:  # padding may hold anything
        for n, L in enumerate(lengths):
            ll[n, L:] = np.nan
            lt[n, max(L - 1, 0) :] = np.nan
    return lp, lt, ll, lengths


def test_ragged_batch_equals_each_sequence_alone():
    lp, lt, ll, lengths = ragged_batch()
    N, T, K = ll.shape
    mask = np.ones((N, T), bool)
    mask[0, 2] = False
    post = inf.smoother_batch(lp, lt, ll, lengths, mask)
    summed = inf.smoother_batch(lp, lt, ll, lengths, mask, sum_pairwise=True)
    filt = inf.filter_batch(lp, lt, ll, lengths, mask)
    paths = inf.viterbi_batch(lp, lt, ll, lengths, mask)
    for n, L in enumerate(lengths):
        alone = inf.smoother(lp[n], lt[n, : L - 1], ll[n, :L], mask[n, :L])
        np.testing.assert_allclose(post.log_marginal[n], alone.log_marginal, atol=1e-12)
        np.testing.assert_allclose(filt.log_marginal[n], alone.log_marginal, atol=1e-12)
        np.testing.assert_allclose(post.smoothed[n, :L], alone.smoothed, atol=1e-12)
        np.testing.assert_allclose(post.pairwise[n, : L - 1], alone.pairwise, atol=1e-12)
        np.testing.assert_allclose(summed.pairwise[n], alone.pairwise.sum(0), atol=1e-12)
        np.testing.assert_allclose(post.log_filtered[n, :L], alone.log_filtered, atol=1e-12)
        np.testing.assert_array_equal(
            paths[n, :L], inf.viterbi(lp[n], lt[n, : L - 1], ll[n, :L], mask[n, :L])
        )
        # padded steps contribute exactly nothing
        assert np.all(np.asarray(post.smoothed[n, L:]) == 0.0)
        assert np.all(np.asarray(post.pairwise[n, L - 1 :]) == 0.0)
        assert np.all(np.asarray(paths[n, L:]) == -1)
    for x in post:
        assert not np.any(np.isnan(np.asarray(x)))
    # sufficient statistics can be summed naively over the padded arrays
    np.testing.assert_allclose(post.smoothed.sum((1, 2)), lengths, atol=1e-12)
    np.testing.assert_allclose(post.pairwise.sum((1, 2, 3)), lengths - 1, atol=1e-12)


def test_batch_shared_parameters_and_stationary():
    K, T, N = 3, 5, 3
    lp, lt, _ = draw(K, T, 10, stationary=True)
    ll = np.random.default_rng(11).normal(size=(N, T, K))
    lengths = np.array([5, 2, 4])
    post = inf.smoother_batch(lp, lt, ll, lengths)
    summed = inf.smoother_batch(lp, lt, ll, lengths, sum_pairwise=True)
    for n, L in enumerate(lengths):
        bf = Brute(lp, lt, ll[n, :L])
        np.testing.assert_allclose(post.log_marginal[n], bf.log_marginal, atol=1e-10)
        np.testing.assert_allclose(post.smoothed[n, :L], bf.smoothed, atol=1e-10)
        np.testing.assert_allclose(summed.pairwise[n], bf.pairwise.sum(0), atol=1e-10)
        assert np.all(np.asarray(post.pairwise[n, L - 1 :]) == 0.0)


def test_public_functions_work_inside_jit_and_vmap():
    lp, lt, ll, lengths = ragged_batch(nan_pad=False)
    ref = inf.smoother_batch(lp, lt, ll, lengths)
    jitted = jax.jit(inf.smoother_batch)(lp, lt, ll, lengths)
    np.testing.assert_allclose(jitted.smoothed, ref.smoothed, atol=1e-14)
    vm = jax.vmap(inf.smoother)(lp, lt, ll, None, jnp.asarray(lengths))
    np.testing.assert_allclose(vm.log_marginal, ref.log_marginal, atol=1e-12)


def test_chunked_batch_equals_one_piece(monkeypatch):
    """The large-batch path (``lax.map`` over chunks, then a remainder piece) == one piece."""
    lp, lt, ll, lengths = ragged_batch(lengths=(6, 3, 1, 5, 2, 6, 4), seed=16)  # N = 7, prime
    N, T, K = ll.shape
    mask = np.ones((N, T), bool)
    mask[[1, 6], [1, 2]] = False  # missing steps in a chunk and in the remainder piece

    def kernels(*a):
        return [
            hmm.filter_batch_kernel(*a),
            hmm.smoother_batch_kernel(*a),
            hmm.smoother_batch_kernel(*a, sum_pairwise=True),
        ]

    def run():  # a fresh jit each time: the chunk size is chosen at trace time
        return jax.jit(lambda *a: kernels(*a))(lp, lt, ll, lengths, mask)

    assert batching._chunk_size(N, T, K) is None
    whole = run()
    monkeypatch.setattr(batching, "CHUNK_BYTES", 3 * 8 * (T - 1) * K * K)  # 3 sequences a chunk
    assert batching._chunk_size(N, T, K) == 3  # 2 chunks in the map, then a remainder of 1
    calls, chunked_map = [], batching._map_chunks
    monkeypatch.setattr(batching, "_map_chunks", lambda *a: calls.append(1) or chunked_map(*a))
    chunked = run()
    assert len(calls) == 3
    for one, parts in zip(whole, chunked, strict=True):
        for name, x, y in zip(one._fields, one, parts, strict=True):
            np.testing.assert_allclose(y, x, rtol=0, atol=1e-10, err_msg=name)


# ------------------------------------------------------------------------------ gradients


def test_gradients_are_posterior_marginals():
    K, T = 3, 5
    lp, lt, ll = draw(K, T, 12)
    post = inf.smoother(lp, lt, ll)

    def logZ(lp, lt, ll):
        return inf.forward_filter(lp, lt, ll).log_marginal

    g_lp, g_lt, g_ll = jax.grad(logZ, argnums=(0, 1, 2))(lp, lt, ll)
    np.testing.assert_allclose(g_ll, post.smoothed, atol=1e-10)
    np.testing.assert_allclose(g_lt, post.pairwise, atol=1e-10)
    np.testing.assert_allclose(g_lp, post.smoothed[0], atol=1e-10)
    # stationary: d/dlog_trans = pairwise summed over t
    g_st = jax.grad(logZ, argnums=1)(lp, lt[0], ll)
    st = inf.smoother(lp, lt[0], ll, sum_pairwise=True)
    np.testing.assert_allclose(g_st, st.pairwise, atol=1e-10)
    # central finite differences on a few entries of every argument
    eps = 1e-6
    for arr, g, idx in [(ll, g_ll, (2, 1)), (lt, g_lt, (1, 0, 2)), (lp, g_lp, (1,))]:
        plus, minus = arr.copy(), arr.copy()
        plus[idx] += eps
        minus[idx] -= eps
        args_p = [plus if a is arr else a for a in (lp, lt, ll)]
        args_m = [minus if a is arr else a for a in (lp, lt, ll)]
        fd = (logZ(*args_p) - logZ(*args_m)) / (2 * eps)
        np.testing.assert_allclose(g[idx], fd, rtol=1e-6, atol=1e-8)


def test_gradients_of_ragged_batch_are_finite_and_zero_on_padding():
    lp, lt, ll, lengths = ragged_batch(nan_pad=False)

    def total(lt, ll):
        return inf.filter_batch(lp, lt, ll, lengths).log_marginal.sum()

    g_lt, g_ll = jax.jit(jax.grad(total, argnums=(0, 1)))(lt, ll)
    post = inf.smoother_batch(lp, lt, ll, lengths)
    assert np.all(np.isfinite(g_lt)) and np.all(np.isfinite(g_ll))
    np.testing.assert_allclose(g_ll, post.smoothed, atol=1e-10)
    np.testing.assert_allclose(g_lt, post.pairwise, atol=1e-10)


# ------------------------------------------------------------------------------ numerics


def test_long_sequence_with_extreme_likelihoods():
    K, T = 10, 100_000
    rng = np.random.default_rng(13)
    lp = np.full(K, -np.log(K))
    lt = np.asarray(lognorm(rng.normal(size=(K, K))))
    ll = -1e4 * rng.random(size=(T, K))  # log-likelihoods down to -1e4 per step
    ll[::7, 3] = -np.inf  # and impossible states
    post = inf.smoother(lp, lt, ll, sum_pairwise=True)
    assert np.isfinite(post.log_marginal) and post.log_marginal < -1e4 * T / 100
    for x in (post.smoothed, post.pairwise):
        assert np.all(np.isfinite(np.asarray(x)))
    np.testing.assert_allclose(post.smoothed.sum(1), 1.0, atol=1e-9)
    np.testing.assert_allclose(post.pairwise.sum(), T - 1, rtol=1e-9)
    assert np.all(np.asarray(post.smoothed[::7, 3]) == 0.0)
    path = np.asarray(inf.viterbi(lp, lt, ll))
    assert path.min() >= 0 and path.max() < K


# ------------------------------------------------------------------------------ validation


@pytest.mark.parametrize(
    "fn, args, pattern",
    [
        ("smoother", dict(ll=np.zeros((5,))), "log_lik: expected shape"),
        ("smoother", dict(lp=np.zeros((4,))), r"log_pi0: expected shape \(K,\) with K=3"),
        ("smoother", dict(lt=np.zeros((3, 3, 3))), r"log_trans: expected shape .* got \(3, 3, 3\)"),
        ("smoother", dict(lt=np.zeros((3, 2))), "log_trans: expected shape"),
        ("smoother", dict(mask=np.ones(4, bool)), r"mask: expected shape \(T,\)"),
        ("smoother", dict(length=np.array([2])), "length: expected a scalar integer"),
        ("smoother", dict(length=6), r"length: must lie in \[1, T\]"),
        ("smoother", dict(length=0), r"length: must lie in \[1, T\]"),
        ("smoother", dict(lt_scale=1.1), "log_trans: each row .* log-normalised"),
        ("smoother", dict(lp_scale=1.1), "log_pi0: .* log-normalised"),
        ("smoother", dict(lt_nan=True), "log_trans: contains NaN"),
        ("smoother", dict(ll_nan=True), "log_lik: contains NaN"),
        ("smoother", dict(ll_posinf=True), r"log_lik: contains \+inf"),
        ("smoother", dict(ll_impossible=True), "log_lik: every state has log-likelihood -inf"),
        ("viterbi", dict(lp=np.zeros((3, 1))), "log_pi0: expected shape"),
        ("forward_filter", dict(lt_nan=True), "log_trans: contains NaN"),
    ],
)
def test_bad_inputs_raise_naming_the_argument(fn, args, pattern):
    K, T = 3, 5
    lp, lt, ll = draw(K, T, 14)
    lp, lt, ll = args.get("lp", lp), args.get("lt", lt), args.get("ll", ll)
    if "lt_scale" in args:
        lt = lt * args["lt_scale"]
    if "lp_scale" in args:
        lp = lp * args["lp_scale"]
    if args.get("lt_nan"):
        lt = lt.copy()
        lt[1, 0, 0] = np.nan
    if args.get("ll_nan"):
        ll = ll.copy()
        ll[2, 1] = np.nan
    if args.get("ll_posinf"):
        ll = ll.copy()
        ll[2, 1] = np.inf
    if args.get("ll_impossible"):
        ll = ll.copy()
        ll[3] = -np.inf
    kwargs = {k: args[k] for k in ("mask", "length") if k in args}
    with pytest.raises(ValueError, match=pattern):
        getattr(inf, fn)(lp, lt, ll, **kwargs)


def test_bad_batch_inputs_raise_naming_the_argument():
    lp, lt, ll, lengths = ragged_batch()
    N, T, K = ll.shape
    with pytest.raises(ValueError, match=r"log_trans: expected shape .*N=4, K=3, T=6"):
        inf.smoother_batch(lp, lt[:, 1:], ll, lengths)
    with pytest.raises(ValueError, match="log_pi0: expected shape"):
        inf.smoother_batch(lp[:2], lt, ll, lengths)
    with pytest.raises(ValueError, match="lengths: expected an integer array"):
        inf.smoother_batch(lp, lt, ll, lengths[:2])
    with pytest.raises(ValueError, match=r"lengths: must lie in \[1, T\] .* lengths\[1\] = 7"):
        inf.smoother_batch(lp, lt, ll, np.array([6, 7, 1, 1]))
    with pytest.raises(ValueError, match="mask: expected shape"):
        inf.filter_batch(lp, lt, ll, lengths, np.ones((N, T + 1), bool))
    bad = lt.copy()
    bad[0, 0, 0, 0] += 1.0  # a real (non-padded) transition row
    with pytest.raises(ValueError, match="log_trans: each row"):
        inf.smoother_batch(lp, bad, ll, lengths)
    bad = ll.copy()
    bad[1, 0, 0] = np.nan  # a real step
    with pytest.raises(ValueError, match="log_lik: contains NaN"):
        inf.smoother_batch(lp, lt, bad, lengths)


def test_value_checks_are_skipped_under_jit():
    """Inside jit only static shape checks run; no host sync, no error on traced values."""
    lp, lt, ll = draw(3, 5, 15)
    f = jax.jit(lambda lt: inf.smoother(lp, lt, ll).log_marginal)
    assert np.isfinite(f(lt * 1.0001))  # not normalised, but not checked when traced
    with pytest.raises(ValueError, match="log_trans: expected shape"):
        jax.jit(lambda lt: inf.smoother(lp, lt, ll))(lt[:2])


# ------------------------------------------------------------------------------ shared helpers


def test_logspace_helpers_match_numpy_and_have_finite_gradients():
    """The one ``logsumexp`` (sequential, parallel and online passes) and the log-semiring
    product: exact against numpy, ``-inf`` for an all ``-inf`` slice with zero, not NaN, grads."""
    from hybrid_ppl.inference import logspace

    rng = np.random.default_rng(17)
    x = rng.normal(size=(3, 4)) * 50.0
    x[1] = -np.inf
    ref = np.array(jax.scipy.special.logsumexp(x, axis=1))
    assert ref[1] == -np.inf
    for flat in (False, True):
        np.testing.assert_allclose(logspace._lse(jnp.asarray(x), 1, flat=flat), ref, rtol=1e-14)
    g = jax.grad(lambda x: jnp.sum(jnp.where(jnp.arange(3) == 1, 0.0, logspace._lse(x, 1))))(
        jnp.asarray(x)
    )
    assert np.all(np.isfinite(g)) and np.all(g[1] == 0)
    a, b = rng.normal(size=(2, 3, 4)), rng.normal(size=(2, 4, 5))
    want = np.log(np.einsum("nij,njk->nik", np.exp(a), np.exp(b)))
    np.testing.assert_allclose(logspace._log_matmul(a, b), want, rtol=1e-13)


def test_valid_steps_and_neutral_padding_for_one_sequence_and_a_batch():
    from hybrid_ppl.inference import batching

    assert batching._valid_steps(None, 4) is None
    np.testing.assert_array_equal(batching._valid_steps(2, 4), [True, True, False, False])
    v = batching._valid_steps(jnp.array([1, 4]), 4)
    np.testing.assert_array_equal(v, [[True, False, False, False], [True] * 4])
    lt = jnp.full((2, 3, 2, 2), jnp.nan)  # (N, T-1, K, K)
    out = batching._neutral_padding(lt, v)
    assert np.all(out[0] == 0) and np.all(np.isnan(out[1]))
