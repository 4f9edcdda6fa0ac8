"""Baselines fitted with a periodic box: an angle that wraps is learned from its increments taken
the short way round (no jump of 2 pi at the wrap), and forecasts wrap it. One tiny rotor system
(D = 2, U = 1), one shape per family."""

import dataclasses

import jax
import numpy as np
import pytest

from hybrid_ppl.baselines import gp, neural
from hybrid_ppl.data import Box
from hybrid_ppl.experiments import sysid

N, T = 4, 60
# (theta, omega): theta wraps into [-pi, pi); omega is a plain column
BOX = (np.array([-np.pi, -np.inf]), np.array([np.pi, np.inf]), np.array([True, False]))


def wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


def rotor(seed, n=N):
    """theta_{t+1} = wrap(theta_t + omega_t), omega_{t+1} = 0.9 omega_t + 0.1 u_t + 0.1: a
    wheel spinning at ~1 rad per step, so theta wraps every few steps."""
    rng = np.random.default_rng(seed)
    act = rng.uniform(-1, 1, (n, T, 1))
    obs = np.zeros((n, T, 2))
    obs[:, 0] = np.stack([rng.uniform(-np.pi, np.pi, n), rng.uniform(0.5, 1.5, n)], -1)
    for t in range(T - 1):
        th, om = obs[:, t].T
        obs[:, t + 1, 0] = wrap(th + om)
        obs[:, t + 1, 1] = 0.9 * om + 0.1 * act[:, t, 0] + 0.1
    return obs, act


def test_increment_takes_a_periodic_column_the_short_way_round():
    rng = np.random.default_rng(0)
    x, y = rng.uniform(-np.pi, np.pi, (2, 500, 2))
    y[:, 1] *= 10  # a plain column, not wrapped
    box = Box(*(jax.numpy.asarray(b) for b in BOX))
    d = np.asarray(box.increment(x, y))
    np.testing.assert_allclose(d[:, 0], wrap(y[:, 0] - x[:, 0]), atol=1e-12)
    np.testing.assert_array_equal(d[:, 1], y[:, 1] - x[:, 1])
    assert np.all(np.abs(d[:, 0]) <= np.pi)
    np.testing.assert_allclose(np.asarray(box.apply(x + d))[:, 0], y[:, 0], atol=1e-12)
    plain = Box(box.low, box.high, None)  # no periodic column: the plain difference
    np.testing.assert_array_equal(np.asarray(plain.increment(x, y)), y - x)


@pytest.fixture(scope="module")
def fnn_fits():
    spec = neural.FNN(32, num_steps=1500, batch_size=128, eval_every=50, patience=10)
    data = [rotor(0)]
    return spec.fit_many(data, seed=0), spec.fit_many(data, seed=0, bounds=BOX)


def test_neural_targets_are_the_wrapped_increments():
    obs, _ = rotor(1)
    box = Box(*(jax.numpy.asarray(b) for b in BOX))
    d = np.asarray(neural._targets("delta", obs, box))
    np.testing.assert_allclose(d[..., 0], wrap(obs[:, 1:, 0] - obs[:, :-1, 0]), atol=1e-12)
    raw = np.asarray(neural._targets("delta", obs))
    assert np.abs(raw[..., 0]).max() > 5 and np.abs(d[..., 0]).max() < np.pi  # the jump is gone
    nxt = np.asarray(neural._targets("next", obs, box))  # the next observation, unwrapped
    np.testing.assert_allclose(nxt, obs[:, :-1] + d, atol=1e-12)
    np.testing.assert_allclose(wrap(nxt[..., 0]), obs[:, 1:, 0], atol=1e-12)


def test_fnn_with_the_box_learns_the_wrapping_rotor(fnn_fits):
    raw, wrapped = (f[0] for f in fnn_fits)
    obs, act = rotor(7, n=3)
    s_raw = raw.nmse(obs, act, [1, 10], bounds=BOX)
    s_wrapped = wrapped.nmse(obs, act, [1, 10])  # the fit's own box by default
    assert s_wrapped[10] < 0.05 and s_wrapped[10] < s_raw[10] / 5, (s_wrapped, s_raw)
    pred = wrapped.forecast(obs, act, 10)
    np.testing.assert_array_equal(pred, wrapped.forecast(obs, act, 10, bounds=BOX))
    ok = ~np.isnan(pred)
    assert np.all((pred[..., 0][ok[..., 0]] >= -np.pi) & (pred[..., 0][ok[..., 0]] < np.pi))
    assert raw.bounds is None and np.array_equal(wrapped.bounds.periodic, BOX[2])


def test_rnn_with_the_box_learns_from_wrapped_increments():
    """The recurrent nets' teacher-forced loss takes the same targets (RNN here; the LSTM shares
    the loss): the wrap's jump no longer swamps the rotor's dynamics."""
    spec = neural.RNN(16, num_steps=300, batch_size=8, window=10, eval_every=25)
    raw, wrapped = (spec.fit_many([rotor(0)], bounds=b)[0] for b in (None, BOX))
    obs, act = rotor(7, n=3)
    s_raw, s_wrapped = raw.nmse(obs, act, [1, 10], bounds=BOX), wrapped.nmse(obs, act, [1, 10])
    assert s_wrapped[1] < s_raw[1] / 5 and s_wrapped[10] < s_raw[10] / 3, (s_wrapped, s_raw)


def test_a_box_without_periodic_columns_trains_the_same_net():
    spec = neural.FNN(8, num_steps=40, batch_size=32, eval_every=20)
    data = [rotor(2)]
    plain = (np.full(2, -10.0), np.full(2, 10.0))
    a, b = spec.fit_many(data, seed=1)[0], spec.fit_many(data, seed=1, bounds=plain)[0]
    jax.tree.map(np.testing.assert_array_equal, a.params, b.params)
    with pytest.raises(ValueError, match="bounds"):
        spec.fit_many(data, bounds=(np.zeros(3), np.ones(3)))


def test_gp_with_the_box_learns_the_wrapping_rotor():
    spec = gp.GP(subset=80, steps=10)
    (obs, act), (tobs, tact) = rotor(3), rotor(8, n=3)
    box = Box(*(jax.numpy.asarray(b) for b in BOX))
    _, Y = gp.pairs(obs, act, box)
    np.testing.assert_allclose(Y, (obs[:, :-1] + np.asarray(box.increment(
        obs[:, :-1], obs[:, 1:]))).reshape(-1, 2), atol=1e-12)
    raw, wrapped = spec.fit(obs, act), spec.fit(obs, act, bounds=BOX)
    s_raw = raw.nmse(tobs, tact, [1, 10], bounds=BOX)
    s_wrapped = wrapped.nmse(tobs, tact, [1, 10])
    assert s_wrapped[10] < 0.05 and s_wrapped[10] < s_raw[10] / 5, (s_wrapped, s_raw)
    np.testing.assert_array_equal(wrapped.forecast(tobs, tact, 4),
                                  wrapped.forecast(tobs, tact, 4, bounds=BOX))


def test_the_study_fits_wrapped_baselines_only_where_an_angle_wraps():
    assert all(sysid.applies(w, "pendulum-joint") and sysid.applies(w, "cartpole-joint")
               for w in sysid.WRAPPED)
    assert not any(sysid.applies(w, t) for w in sysid.WRAPPED
                   for t in ("ball", "pendulum-trig", "cartpole-trig"))
    assert not sysid.applies("gp", "ball") and sysid.applies("fnn", "ball")
    assert sysid.FULL.sizes("lstm-wrapped", "pendulum-joint") == sysid.FULL.sizes("lstm", "ball")
    assert sysid.family("gp-wrapped", 0, "pendulum-joint", 2, 1, sysid.FULL) == sysid.family(
        "gp", 0, "pendulum-joint", 2, 1, sysid.FULL)
    # the HMMs: the paper's spec with the task's wrapped angle among the angles, and their
    # dynamics shrunk to the pooled fit (on the circle)
    for task, D, angles in (("pendulum-joint", 2, (0,)), ("cartpole-joint", 4, (1,))):
        for m in ("rarhmm", "arhmm"):
            wrapped = sysid.family(f"{m}-wrapped", 5, task, D, 1, sysid.FULL)
            paper = sysid.family(m, 5, task, D, 1, sysid.FULL)
            assert wrapped.spec.angles == angles and paper.spec.angles == ()
            assert wrapped.spec.dynamics.prior.shrinkage == sysid.WRAPPED_SHRINKAGE
            assert paper.spec.dynamics.prior.shrinkage == sysid.TASKS[task].shrinkage
            assert dataclasses.replace(wrapped.spec, angles=(),
                                       dynamics=paper.spec.dynamics) == paper.spec
