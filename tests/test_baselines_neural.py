"""Neural baselines (hybrid_ppl.baselines.neural): learning, forecasting convention, causality,
parameter counts, batching over datasets and input validation. Few tiny shapes, few compiles."""

import dataclasses

import jax
import numpy as np
import pytest

from hybrid_ppl.baselines.neural import FNN, LSTM, RNN

D, U, N, T = 3, 1, 6, 60
A = np.array([[0.9, -0.2, 0.0], [0.2, 0.9, 0.1], [0.0, -0.1, 0.8]])
Bm = np.array([[0.5], [0.0], [-0.3]])


def linear_data(seed, n=N, t=T):
    """Noise-free x_{t+1} = A x_t + B u_t with u ~ U[-1, 1]."""
    rng = np.random.default_rng(seed)
    act = rng.uniform(-1, 1, (n, t, U))
    obs = np.zeros((n, t, D))
    obs[:, 0] = rng.normal(0, 1, (n, D))
    for k in range(t - 1):
        obs[:, k + 1] = obs[:, k] @ A.T + act[:, k] @ Bm.T
    return obs, act


def mlp_step(fit, x, u):
    """The FNN one-step map written out in NumPy from the fitted parameters."""
    p = jax.tree.map(lambda a: np.asarray(a, np.float64), fit.params)["params"]
    inp = (np.concatenate([x, u], -1) - fit.norm.inp.loc) / fit.norm.inp.scale
    h = inp
    for i in range(fit.spec.layers):
        h = np.maximum(h @ p[f"hidden_{i}"]["kernel"] + p[f"hidden_{i}"]["bias"], 0.0)
    y = (h @ p["out"]["kernel"] + p["out"]["bias"]) * fit.norm.out.scale + fit.norm.out.loc
    x = x + y if fit.spec.target == "delta" else y
    pad = fit.spec.clip_margin * (fit.norm.hi - fit.norm.lo)
    return np.clip(x, fit.norm.lo - pad, fit.norm.hi + pad)


@pytest.fixture(scope="module")
def fnn_fit():
    spec = FNN(32, num_steps=1500, batch_size=128, eval_every=50, patience=10)
    return spec.fit_many([linear_data(0)], seed=0)[0]


@pytest.fixture(scope="module")
def recurrent_fits():
    obs, act = linear_data(1)
    kw = dict(num_steps=50, batch_size=4, window=10, eval_every=25)
    return [RNN(8, **kw).fit_many([(obs, act)])[0], LSTM(8, **kw).fit_many([(obs, act)])[0]]


def test_fnn_learns_a_linear_system(fnn_fit):
    obs, act = linear_data(7, n=3)
    scores = fnn_fit.nmse(obs, act, [1, 10])
    assert scores[1] < 1e-3 and scores[10] < 1e-2, scores


def test_fnn_forecast_iterates_its_one_step_map(fnn_fit):
    obs, act = linear_data(8, n=2, t=12)
    pred = fnn_fit.forecast(obs, act, 3)
    assert pred.shape == (2, 12, 3, D)
    x1 = mlp_step(fnn_fit, obs[:, :-1], act[:, :-1])
    np.testing.assert_allclose(pred[:, :-1, 0], x1, rtol=1e-4, atol=1e-5)
    x2 = mlp_step(fnn_fit, x1[:, :-1], act[:, 1:-1])
    np.testing.assert_allclose(pred[:, :-2, 1], x2, rtol=1e-4, atol=1e-5)


def test_forecasts_stay_near_the_training_range(fnn_fit, recurrent_fits):
    """Forecast states are clipped to the training range widened by clip_margin of it (what
    keeps an iterated net from diverging); clip_margin=None turns it off."""
    obs, act = linear_data(12, n=2, t=8)
    obs = obs * 50.0  # far outside the training data
    for fit in (fnn_fit, *recurrent_fits):
        lo, hi = fit.norm.lo, fit.norm.hi
        pred = fit.forecast(obs, act, 3)[:, :5]
        pad = fit.spec.clip_margin * (hi - lo) * (1 + 1e-6)
        assert np.all(pred >= lo - pad) and np.all(pred <= hi + pad)
        free = dataclasses.replace(fit, spec=dataclasses.replace(fit.spec, clip_margin=None))
        assert np.any(np.abs(free.forecast(obs, act, 3)[:, :5]) > np.abs(hi - lo).max() * 2)


def test_bounds_clip_every_forecast_state(fnn_fit, recurrent_fits):
    """``bounds`` clips every fed-back state to a known box on top of the training range: the
    FNN's forecast is its one-step map clipped to the box at every step; an infinite box
    changes nothing; a malformed one is a ValueError naming it."""
    obs, act = linear_data(8, n=2, t=12)
    lo, hi = fnn_fit.norm.lo, fnn_fit.norm.hi
    box = (lo + 0.3 * (hi - lo), hi - 0.3 * (hi - lo))
    pred = fnn_fit.forecast(obs, act, 3, bounds=box)
    x1 = np.clip(mlp_step(fnn_fit, obs[:, :-1], act[:, :-1]), *box)
    np.testing.assert_allclose(pred[:, :-1, 0], x1, rtol=1e-4, atol=1e-5)
    x2 = np.clip(mlp_step(fnn_fit, x1[:, :-1], act[:, 1:-1]), *box)
    np.testing.assert_allclose(pred[:, :-2, 1], x2, rtol=1e-4, atol=1e-5)
    inf = (np.full(D, -np.inf), np.full(D, np.inf))
    for fit in (fnn_fit, *recurrent_fits):
        free = fit.forecast(obs, act, 3)
        np.testing.assert_array_equal(fit.forecast(obs, act, 3, bounds=inf), free)
        boxed = fit.forecast(obs, act, 3, bounds=box)[:, :-3]
        assert np.all((boxed >= box[0]) & (boxed <= box[1]))
        assert not np.allclose(boxed, free[:, :-3])
        assert fit.nmse(obs, act, [2], bounds=box)[2] != fit.nmse(obs, act, [2])[2]
    with pytest.raises(ValueError, match="bounds"):
        fnn_fit.forecast(obs, act, 3, bounds=(hi, lo))
    with pytest.raises(ValueError, match="bounds"):
        fnn_fit.nmse(obs, act, [1], bounds=(lo[:2], hi[:2]))


def test_nan_exactly_past_the_end(fnn_fit, recurrent_fits):
    obs, act = linear_data(9, n=2, t=10)
    t, h = np.meshgrid(np.arange(10), np.arange(1, 5), indexing="ij")
    for fit in (fnn_fit, *recurrent_fits):
        pred = fit.forecast(obs, act, 4)
        assert pred.shape == (2, 10, 4, D)
        expect = np.broadcast_to((t + h > 9)[None, :, :, None], pred.shape)
        np.testing.assert_array_equal(np.isnan(pred), expect)


@pytest.mark.parametrize("which", [0, 1])
def test_recurrent_forecast_is_causal(recurrent_fits, which):
    fit = recurrent_fits[which]
    obs, act = linear_data(10, n=2, t=20)
    H, t0 = 4, 8
    base = fit.forecast(obs, act, H)[:, t0]
    obs2, act2 = obs.copy(), act.copy()
    obs2[:, t0 + 1:] += 5.0  # future observations
    act2[:, t0 + H:] -= 1.0  # actions after the last one the forecast uses
    np.testing.assert_array_equal(fit.forecast(obs2, act2, H)[:, t0], base)
    # ... but it does depend on the past and on the actions it is fed
    obs3 = obs.copy()
    obs3[:, t0 - 3] += 1.0
    assert np.all(np.abs(fit.forecast(obs3, act, H)[:, t0] - base) > 0)
    act3 = act.copy()
    act3[:, t0 + 1] += 0.5
    moved = np.abs(fit.forecast(obs, act3, H)[:, t0] - base).max(-1)  # (N, H)
    assert np.all(moved[:, 0] == 0) and np.all(moved[:, 1:] > 0)


def test_recurrent_horizon_one_is_the_filtered_prediction(recurrent_fits):
    """h = 1 from start t uses only x_0..x_t, u_0..u_t: a prefix gives the same numbers."""
    obs, act = linear_data(11, n=2, t=20)
    for fit in recurrent_fits:
        full = fit.forecast(obs, act, 3)
        pre = fit.forecast(obs[:, :12], act[:, :12], 3)
        np.testing.assert_allclose(pre[:, :11, 0], full[:, :11, 0], rtol=1e-6, atol=1e-7)
        np.testing.assert_allclose(pre[:, :9], full[:, :9], rtol=1e-6, atol=1e-7)


def test_num_params(fnn_fit, recurrent_fits):
    leaves = lambda f: sum(np.size(a) for a in jax.tree.leaves(f.params))  # noqa: E731
    W = 32
    assert fnn_fit.num_params == leaves(fnn_fit) == 1315  # the paper's count for D=3, U=1
    assert 1315 == (D + U) * W + W + W * W + W + W * D + D
    W = 8
    rnn, lstm = recurrent_fits
    cell1, cell2 = (D + U) * W + W * W + W, 2 * W * W + W
    assert rnn.num_params == leaves(rnn) == cell1 + cell2 + W * D + D
    assert lstm.num_params == leaves(lstm) == 4 * (cell1 + cell2) + W * D + D


def test_fit_many_equals_fitting_each_alone():
    spec = FNN(16, num_steps=60, eval_every=20, batch_size=64)
    a, b = linear_data(2), linear_data(3)
    both = spec.fit_many([a, b], seed=3)
    for fit, data in zip(both, (a, b), strict=True):
        alone = spec.fit_many([data], seed=3)[0]
        jax.tree.map(lambda x, y: np.testing.assert_allclose(x, y, rtol=1e-4, atol=1e-5),
                     fit.params, alone.params)
        np.testing.assert_allclose(fit.norm.inp.loc, alone.norm.inp.loc, rtol=1e-6)
        np.testing.assert_allclose(fit.history, alone.history, rtol=1e-4)
    assert not np.allclose(both[0].norm.inp.loc, both[1].norm.inp.loc)
    # the training history: one held-back loss per evaluation, NaN after an early stop
    assert both[0].history.shape == (3,)


def test_sequential_and_vmapped_splits_agree():
    """split_batch=1 (datasets in sequence) and 0 (all vmapped) train the same nets."""
    data = [linear_data(2), linear_data(3)]
    kw = dict(num_steps=30, batch_size=4, window=6, eval_every=10)
    seq = RNN(4, split_batch=1, **kw).fit_many(data, seed=1)
    vec = RNN(4, split_batch=0, **kw).fit_many(data, seed=1)
    for a, b in zip(seq, vec, strict=True):
        jax.tree.map(lambda x, y: np.testing.assert_allclose(x, y, rtol=1e-4, atol=1e-5),
                     a.params, b.params)


def test_default_budget_by_width():
    assert FNN(32).resolved().num_steps == 3000 and FNN(512).resolved().num_steps == 150
    assert FNN(2048).resolved().num_steps == 150  # beyond the table: its last row
    assert LSTM(128).resolved().num_steps < LSTM(16).resolved().num_steps
    assert RNN(64, num_steps=7).resolved() == RNN(64, num_steps=7)


def test_no_inputs():
    obs, _ = linear_data(4)
    fit = RNN(4, num_steps=25, batch_size=2, window=8, eval_every=25).fit_many(
        [(obs, np.zeros((N, T, 0)))])[0]
    assert fit.act_dim == 0
    pred = fit.forecast(obs[:2, :10], None, 2)
    assert pred.shape == (2, 10, 2, D) and np.isfinite(pred[:, :8]).all()
    np.testing.assert_array_equal(pred, fit.forecast(obs[:2, :10], np.zeros((2, 10, 0)), 2))
    assert set(fit.nmse(obs, None, [1, 2])) == {1, 2}


@pytest.mark.parametrize("kw, name", [
    (dict(width=0), "width"), (dict(width=2.0), "width"), (dict(width=True), "width"),
    (dict(width=4, layers=0), "layers"), (dict(width=4, target="diff"), "target"),
    (dict(width=4, learning_rate=-1e-3), "learning_rate"),
    (dict(width=4, learning_rate=float("nan")), "learning_rate"),
    (dict(width=4, num_steps=0), "num_steps"), (dict(width=4, heldback=0), "heldback"),
    (dict(width=4, split_batch=-1), "split_batch"), (dict(width=4, batch_size=0), "batch_size"),
    (dict(width=4, dtype="float16"), "dtype"), (dict(width=4, clip_margin=-0.1), "clip_margin"),
])
def test_spec_validation(kw, name):
    with pytest.raises(ValueError, match=name):
        FNN(**kw)


def test_spec_validation_family_fields():
    with pytest.raises(ValueError, match="activation"):
        FNN(4, activation="sigmoidal")
    with pytest.raises(ValueError, match="window"):
        LSTM(4, window=0)
    assert hash(RNN(4)) == hash(RNN(4)) and RNN(4) != LSTM(4)


def test_data_validation(fnn_fit):
    spec = FNN(4, num_steps=1)
    obs, act = linear_data(5)
    bad = obs.copy()
    bad[0, 3, 1] = np.nan
    cases = [
        ([], "datasets"), ([(obs, act), (obs[:, :50], act[:, :50])], "datasets"),
        ([(bad, act)], r"datasets\[0\]\.obs"), ([(obs, act[:4])], r"datasets\[0\]\.act"),
        ([(obs[0], act[0])], r"datasets\[0\]\.obs"), ([(obs[:2], act[:2])], "heldback"),
        ([obs], r"datasets\[0\]"),
    ]
    for data, match in cases:
        with pytest.raises(ValueError, match=match):
            spec.fit_many(data)
    with pytest.raises(ValueError, match="seed"):
        spec.fit_many([(obs, act)], seed=-1)
    with pytest.raises(ValueError, match="obs"):
        fnn_fit.forecast(obs[..., :2], act, 1)
    with pytest.raises(ValueError, match="act"):
        fnn_fit.forecast(obs, None, 1)
    with pytest.raises(ValueError, match="act"):
        fnn_fit.forecast(obs, np.zeros((N, T, 2)), 1)
    with pytest.raises(ValueError, match="horizon"):
        fnn_fit.forecast(obs, act, 0)
    with pytest.raises(ValueError, match="horizons"):
        fnn_fit.nmse(obs, act, [1, 0])
