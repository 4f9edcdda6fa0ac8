"""Environments: gymnasium API, JAX/gym agreement, physics checks, data collection, splits."""

import dataclasses
import warnings

import gymnasium
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import hybrid_ppl
from hybrid_ppl.envs import (
    Dataset,
    JaxEnv,
    ball,
    cartpole,
    get_system,
    open_loop,
    pendulum,
    random_rollouts,
    rollout,
    simulate,
    splits,
)

hybrid_ppl.envs.register()  # the gymnasium ids (import hybrid_ppl leaves gymnasium alone)

COMBOS = [
    ("hybrid_ppl/BouncingBall-v0", "joint"),
    ("hybrid_ppl/Pendulum-v0", "joint"),
    ("hybrid_ppl/Pendulum-v0", "trig"),
    ("hybrid_ppl/CartPole-v0", "joint"),
    ("hybrid_ppl/CartPole-v0", "trig"),
]
# check_env advice we accept on purpose: noisy coordinates are unbounded, actions are physical
# (±2.5 N m, ±5 N) and the unactuated ball's action space is the single point 0.
ALLOWED_WARNINGS = ("infinity", "symmetric and normalized", "maximum and minimum values are equal")


def _deterministic(params):
    return dataclasses.replace(params, noise_var=0.0)


@pytest.fixture(scope="module")
def pendulum_data():
    """The protocol's pendulum training pool: 25 rollouts x 250 steps of uniform exploration."""
    return random_rollouts("pendulum", seed=0)


# ---------------------------------------------------------------- gymnasium API


@pytest.mark.filterwarnings("ignore:.*maximum and minimum values are equal")
@pytest.mark.parametrize(("env_id", "observation"), COMBOS)
def test_check_env_passes(env_id, observation):
    env = gymnasium.make(env_id, observation=observation)
    system = get_system(env_id)
    assert env.spec.max_episode_steps == system.NUM_STEPS
    assert env.observation_space.shape == (system.OBS_DIMS[observation],)
    assert env.action_space.shape == (1,)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped)
    unexpected = [
        str(w.message) for w in caught if not any(a in str(w.message) for a in ALLOWED_WARNINGS)
    ]
    assert unexpected == []


def test_ball_has_no_trig_space_and_no_local_reset():
    with pytest.raises(ValueError, match="observation"):
        JaxEnv("ball", observation="trig")
    with pytest.raises(ValueError, match="init"):
        JaxEnv("ball", init="local")


@pytest.mark.parametrize("name", ["pendulum", "cartpole"])
def test_local_reset_hangs_down(name):
    system = get_system(name)
    th_lo, th_hi = np.pi - np.pi / 18, np.pi + np.pi / 18
    env = gymnasium.make(system.ENV_ID, init="local").unwrapped
    env_global = JaxEnv(name)
    states, states_opt, states_global = [], [], []
    for seed in range(20):
        states.append(env.reset(seed=seed)[1]["state"])
        states_opt.append(env_global.reset(seed=seed, options={"init": "local"})[1]["state"])
        states_global.append(env_global.reset(seed=seed)[1]["state"])
    states, states_opt, states_global = map(np.array, (states, states_opt, states_global))
    np.testing.assert_array_equal(states, states_opt)
    th = states[:, 0 if name == "pendulum" else 1]
    assert np.all((th >= th_lo) & (th <= th_hi))
    assert np.ptp(th) > 0.05  # randomised, not a constant
    velocities = states[:, system.STATE_DIM // 2:]
    np.testing.assert_array_equal(velocities, 0.0)
    assert np.abs(states_global[:, system.STATE_DIM // 2:]).max() > 1.0  # global reset differs
    data = random_rollouts(name, seed=1, num_rollouts=8, num_steps=2, init="local")
    th0 = data.state[:, 0, 0 if name == "pendulum" else 1]
    assert np.all((th0 >= th_lo) & (th0 <= th_hi))
    same = random_rollouts(name, seed=np.int64(1), num_rollouts=8, num_steps=2, init="local")
    np.testing.assert_array_equal(same.obs, data.obs)  # a numpy integer is an int seed
    assert same.meta["seed"] == 1 and type(same.meta["seed"]) is int


def test_reset_with_given_state():
    env = JaxEnv("pendulum", observation="trig")
    obs, info = env.reset(seed=0, options={"state": [0.3, -1.0]})
    np.testing.assert_allclose(obs, [np.cos(0.3), np.sin(0.3), -1.0], rtol=0, atol=1e-15)
    with pytest.raises(ValueError, match="state"):
        env.reset(options={"state": [0.3]})
    with pytest.raises(ValueError, match="options"):
        env.reset(options={"th0": 1.0})


@pytest.mark.parametrize(
    ("name", "observation"), [("ball", "joint"), ("pendulum", "trig"), ("cartpole", "joint")]
)
def test_gym_class_agrees_with_jax_rollouts(name, observation):
    """Episode i after reset(seed=s) is rollout i of open_loop(..., seed=s), to 1e-12."""
    system = get_system(name)
    params = system.Params()
    umax = max(float(params.umax), 1.0)
    actions = np.random.default_rng(0).uniform(-1.5 * umax, 1.5 * umax, size=(2, 30, 1))
    data = open_loop(name, actions, seed=7, observation=observation)
    np.testing.assert_array_equal(data.act, np.clip(actions, -params.umax, params.umax))
    env = JaxEnv(name, observation=observation)
    for i in range(2):
        obs, info = env.reset(seed=7) if i == 0 else env.reset()
        observations, states, rewards = [obs], [info["state"]], []
        for t in range(29):
            obs, reward, terminated, truncated, info = env.step(actions[i, t])
            assert not terminated and not truncated
            observations.append(obs)
            states.append(info["state"])
            rewards.append(reward)
        np.testing.assert_allclose(np.array(observations), data.obs[i], rtol=0, atol=1e-12)
        np.testing.assert_allclose(np.array(states), data.state[i], rtol=0, atol=1e-12)
        expected = -np.asarray(system.cost(data.state[i, :29], data.act[i, :29]))
        np.testing.assert_allclose(rewards, expected, rtol=0, atol=1e-12)


# ---------------------------------------------------------------- physics


def _trajectory(system, params, x0, u, num_steps=100):
    """Deterministic states (T + 1, S) under a constant action u, via lax.scan."""
    params = _deterministic(params)
    data = open_loop(system.NAME, np.full((1, num_steps + 1, 1), u), seed=0, params=params,
                     init_state=np.asarray(x0)[None])
    return data.state[0]


@pytest.mark.parametrize(
    ("system", "x0"),
    [
        (pendulum, [np.pi - 0.5, 0.0]),
        (pendulum, [np.pi - 2.5, 0.3]),
        (cartpole, [0.0, np.pi - 0.5, 0.0, 0.0]),
        (cartpole, [0.1, np.pi - 2.0, 0.2, 0.5]),
    ],
)
def test_energy_conserved_without_input_and_work_balance_with_input(system, x0):
    params = system.Params()
    if system is pendulum:
        params = dataclasses.replace(params, k=0.0)
    xs = _trajectory(system, params, x0, 0.0)  # 1 s
    speed_limit = params.max_speed if system is pendulum else params.thdot_max
    assert np.abs(xs[:, -1]).max() < speed_limit  # the velocity clip never acts
    energy = np.asarray(system.energy(params, xs))
    assert np.ptp(energy) < 1e-6
    # constant input u: dE/dt = u * (generalised velocity it drives) => dE = u * dq
    u = 0.5
    xs = _trajectory(system, params, x0, u)
    energy = np.asarray(system.energy(params, xs))
    assert abs(energy[-1] - energy[0]) > 0.1
    np.testing.assert_allclose(energy[-1] - energy[0], u * (xs[-1, 0] - xs[0, 0]), atol=1e-6)


def test_pendulum_friction_dissipates_energy():
    params = pendulum.Params()  # k = 1e-3
    xs = _trajectory(pendulum, params, [np.pi - 2.5, 0.3], 0.0)
    energy = np.asarray(pendulum.energy(params, xs))
    assert np.all(np.diff(energy) < 0)
    dissipated = params.k * np.trapezoid(xs[:, 1] ** 2, dx=params.dt)  # dE/dt = -k thdot^2
    np.testing.assert_allclose(energy[0] - energy[-1], dissipated, rtol=1e-3)


def test_ball_stays_above_floor_and_bounces_with_restitution():
    params = ball.Params()
    data = random_rollouts("ball", seed=3, num_rollouts=5, params=_deterministic(params))
    h, hdot = data.state[..., 0], data.state[..., 1]
    assert np.all(h >= 0.0)
    dt, g = params.dt, params.g
    # RK4 is exact for constant acceleration: the ballistic prediction of each step
    h_pred = h[:, :-1] + hdot[:, :-1] * dt - 0.5 * g * dt**2
    v_pred = hdot[:, :-1] - g * dt
    bounce = (h_pred <= 0) & (v_pred < 0)
    assert np.all(bounce.sum(axis=1) >= 3)
    np.testing.assert_array_equal(h[:, 1:][bounce], 0.0)
    np.testing.assert_allclose(np.abs(hdot[:, 1:][bounce]) / np.abs(v_pred[bounce]), 0.8,
                               rtol=1e-12)
    assert np.all(hdot[:, 1:][bounce] > 0)
    np.testing.assert_allclose(h[:, 1:][~bounce], h_pred[~bounce], rtol=0, atol=1e-12)
    np.testing.assert_allclose(hdot[:, 1:][~bounce], v_pred[~bounce], rtol=0, atol=1e-12)
    # with the protocol's process noise (std 1e-8) the floor is kept up to the noise
    noisy = random_rollouts("ball", seed=3, num_rollouts=5)
    assert noisy.state[..., 0].min() > -10 * np.sqrt(params.noise_var)
    np.testing.assert_array_equal(noisy.act, 0.0)
    assert noisy.act.shape == (5, 150, 1)


@pytest.mark.parametrize(
    ("system", "x", "u"),
    [(pendulum, [0.7, -1.2], [0.4]), (cartpole, [0.3, 2.0, -0.5, 1.5], [1.3])],
)
def test_deterministic_step_is_differentiable(system, x, u):
    params = system.Params()
    x, u = jnp.asarray(x), jnp.asarray(u)
    jac_x, jac_u = jax.jit(jax.jacfwd(system.step, argnums=(1, 2)))(params, x, u)
    step = jax.jit(system.step)
    eps = 1e-6

    def central(fn, z):
        cols = [(fn(z + eps * e) - fn(z - eps * e)) / (2 * eps) for e in jnp.eye(z.shape[0])]
        return jnp.stack(cols, axis=-1)

    np.testing.assert_allclose(jac_x, central(lambda z: step(params, z, u), x), atol=1e-7)
    np.testing.assert_allclose(jac_u, central(lambda z: step(params, x, z), u), atol=1e-7)
    assert np.abs(jac_u).max() > 1e-3
    # the clip: an action beyond umax has zero derivative
    big = jnp.asarray([2 * params.umax])
    assert np.all(jax.jacfwd(system.step, argnums=2)(params, x, big) == 0.0)


# ---------------------------------------------------------------- collection


def test_exploration_data_conventions(pendulum_data):
    data = pendulum_data
    params = pendulum.Params()
    assert data.obs.shape == (25, 250, 2) and data.act.shape == (25, 250, 1)
    assert data.state.shape == (25, 250, 2)
    assert data.obs.dtype == data.act.dtype == data.state.dtype == np.float64
    np.testing.assert_allclose(data.obs, pendulum.observe(data.state, "joint"), atol=0)
    assert np.all((data.obs[..., 0] >= -np.pi) & (data.obs[..., 0] < np.pi))
    # exploration: u ~ U[-2.5, 2.5] independently per step
    a = data.act.ravel()
    assert np.all(np.abs(a) <= params.umax) and np.abs(a).max() > 2.49
    assert abs(a.mean()) < 0.05 and abs(a.var() / (params.umax**2 / 3) - 1) < 0.05
    assert abs(np.corrcoef(a[:-1], a[1:])[0, 1]) < 0.05
    # process noise: x[t+1] - step(x[t], u[t]) ~ N(0, 1e-4 I), i.e. std 1e-2
    step = jax.jit(jax.vmap(jax.vmap(pendulum.step, (None, 0, 0)), (None, 0, 0)))
    resid = data.state[:, 1:] - np.asarray(step(params, data.state[:, :-1], data.act[:, :-1]))
    np.testing.assert_allclose(resid.std(axis=(0, 1)), np.sqrt(params.noise_var), rtol=0.05)
    assert np.abs(resid.mean(axis=(0, 1))).max() < 5e-4
    assert data.meta["env"] == "pendulum" and data.meta["seed"] == 0
    assert data.meta["dt"] == 0.01 and data.meta["observation"] == "joint"


@pytest.mark.parametrize("system", [pendulum, cartpole, ball], ids=lambda m: m.NAME)
def test_the_deterministic_step_stays_within_the_limits(system):
    """``limits``: a box per observation space that every state after a step lies in (the
    pendulum's and cart-pole's velocity clips are reached, so the box is tight there), its
    periodic columns exactly the wrapped joint angles."""
    params = system.Params()
    key = jax.random.key(0)
    x = jax.vmap(lambda k: system.reset(k, params))(jax.random.split(key, 2000))
    x = x * 1.5  # past the resets' ranges: the clips must act
    u = jax.random.uniform(key, (2000, system.ACT_DIM), minval=-10.0, maxval=10.0)
    nxt = jax.vmap(system.step, (None, 0, 0))(params, x, u)
    for observation, dim in system.OBS_DIMS.items():
        low, high, periodic = hybrid_ppl.envs.limits(system.NAME, observation)
        obs = np.asarray(system.observe(nxt, observation))
        assert low.shape == high.shape == periodic.shape == (dim,)
        assert np.all((obs >= low) & (obs <= high))
        angle = {"pendulum": 0, "cartpole": 1}.get(system.NAME)
        expected = np.arange(dim) == angle if observation == "joint" else np.zeros(dim, bool)
        np.testing.assert_array_equal(periodic, expected)
        assert np.all(obs[:, periodic] < high[periodic])  # wrapped into [low, high)
        if system is not ball:  # the velocity clips: reached, so the box is not loose
            assert np.isclose(obs[:, -1].max(), high[-1]) and np.isclose(obs[:, -1].min(), low[-1])
    with pytest.raises(ValueError, match="observation"):
        hybrid_ppl.envs.limits(system.NAME, "polar")
    with pytest.raises(ValueError, match="params"):
        hybrid_ppl.envs.limits(system.NAME, params={"max_speed": 1.0})


def test_trig_observation_and_deterministic_transitions():
    params = _deterministic(cartpole.Params())
    data = random_rollouts("cartpole", seed=2, num_rollouts=4, num_steps=50,
                           observation="trig", params=params)
    assert data.obs.shape == (4, 50, 5)
    np.testing.assert_allclose(data.obs[..., 1] ** 2 + data.obs[..., 2] ** 2, 1.0, atol=1e-14)
    step = jax.jit(jax.vmap(jax.vmap(cartpole.step, (None, 0, 0)), (None, 0, 0)))
    np.testing.assert_allclose(
        data.state[:, 1:], step(params, data.state[:, :-1], data.act[:, :-1]), rtol=0, atol=1e-12
    )
    assert np.all(np.abs(data.state[..., [0, 2, 3]]) <= [5.0, 5.0, 10.0])


def _feedback(key, x, t):
    return -3.0 * x[:1] - x[-1:]


def _linear(key, x, t, gain, offset):
    return -gain @ x + offset[t]


def _ramp(key, x, t):
    return jnp.full((1,), 0.1 * t) + 0.0 * x[0]


def _noisy(key, x, t):
    return jax.random.normal(key, (1,))


def test_rollout_of_policies():
    data = rollout("pendulum", _feedback, seed=4, num_rollouts=3, num_steps=40)
    expected = np.clip(-3.0 * data.obs[..., :1] - data.obs[..., 1:], -2.5, 2.5)
    np.testing.assert_allclose(data.act, expected, rtol=0, atol=1e-12)
    assert data.meta["policy"] == "_feedback"
    ramp = rollout("cartpole", _ramp, seed=4, num_rollouts=2, num_steps=80, feed="state")
    np.testing.assert_allclose(ramp.act[0, :, 0], np.clip(0.1 * np.arange(80), -5, 5), atol=1e-12)
    noisy = rollout("pendulum", _noisy, seed=4, num_rollouts=3, num_steps=40)
    assert not np.allclose(noisy.act[0], noisy.act[1])
    np.testing.assert_array_equal(noisy.state[:, 0], data.state[:, 0])  # same resets per seed
    with pytest.raises(ValueError, match="policy"):
        rollout("pendulum", "not a policy", seed=0, num_rollouts=1, num_steps=5)


def test_policy_args_are_traced_not_recompiled():
    from hybrid_ppl.envs.collect import _batch

    offsets = np.linspace(-1.0, 1.0, 30)[:, None]
    results = []
    for gain in (1.0, 2.0):
        args = (np.array([[gain, 0.5]]), offsets)
        results.append(rollout("pendulum", _linear, seed=1, num_rollouts=2, num_steps=30,
                               policy_args=args))
        if gain == 1.0:
            cache_size = _batch._cache_size()
    assert _batch._cache_size() == cache_size
    for gain, data in zip((1.0, 2.0), results, strict=True):
        u = -gain * data.obs[..., :1] - 0.5 * data.obs[..., 1:] + offsets[None]
        np.testing.assert_allclose(data.act, np.clip(u, -2.5, 2.5), rtol=0, atol=1e-12)
    with pytest.raises(ValueError, match="policy_args"):
        rollout("pendulum", _linear, seed=1, num_rollouts=2, num_steps=30, policy_args=1.0)


def test_simulate_is_a_pure_jax_function():
    params = _deterministic(pendulum.Params())

    def total_cost(gain):
        def pol(key, x, t):
            return -gain * x[:1]

        states, _, act = simulate(pendulum, params, jax.random.key(0), pol, 20,
                                  init_state=jnp.array([0.3, 0.0]))
        return jnp.sum(pendulum.cost(states, act))

    value, grad = jax.jit(jax.value_and_grad(total_cost))(1.0)
    fd = (total_cost(1.0 + 1e-6) - total_cost(1.0 - 1e-6)) / 2e-6
    assert np.isfinite(value)
    np.testing.assert_allclose(grad, fd, rtol=1e-6)


def test_reproducible_seeds_and_bit_exact_save_load(tmp_path):
    kw = dict(num_steps=50, observation="trig")  # the shapes compiled in the test above
    a = random_rollouts("cartpole", seed=5, num_rollouts=4, **kw)
    b = random_rollouts("cartpole", seed=5, num_rollouts=4, **kw)
    c = random_rollouts("cartpole", seed=6, num_rollouts=4, **kw)
    for name in ("obs", "act", "state"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    assert not np.allclose(a.state, c.state)
    fewer = random_rollouts("cartpole", seed=5, num_rollouts=2, **kw)
    np.testing.assert_array_equal(fewer.state, a.state[:2])  # rollout i depends on (seed, i)
    path = a.save(tmp_path / "cartpole.npz")
    loaded = Dataset.load(path)
    for name in ("obs", "act", "state"):
        x, y = getattr(a, name), getattr(loaded, name)
        assert y.dtype == np.float64 and x.tobytes() == y.tobytes()
    assert loaded.meta == a.meta
    assert loaded.meta["versions"]["hybrid_ppl"] == hybrid_ppl.__version__
    assert loaded.meta["protocol"]["exploration"].startswith("u ~ U[-umax, umax]")
    keyed = random_rollouts("cartpole", seed=jax.random.key(5), num_rollouts=4, **kw)
    np.testing.assert_array_equal(keyed.state, a.state)
    assert keyed.meta["seed"] is None and len(keyed.meta["key_data"]) == 2
    sub = a.subset([2, 0])
    np.testing.assert_array_equal(sub.obs, a.obs[[2, 0]])
    assert sub.meta["subset"] == [2, 0]


def test_splits_reproducible_and_distinct():
    s = splits(seed=0)
    assert s.shape == (24, 10) and s.dtype == np.int64
    assert np.all((s >= 0) & (s < 25))
    assert all(len(set(row)) == 10 for row in s.tolist())
    np.testing.assert_array_equal(s, splits(seed=0))
    assert not np.array_equal(s, splits(seed=1))
    assert len({tuple(row) for row in s.tolist()}) > 20
    counts = np.bincount(s.ravel(), minlength=25)
    assert counts.min() > 0  # every rollout is used by some split
    assert splits(5, 5, 3, seed=2).tolist() == [[0, 1, 2, 3, 4]] * 3
    with pytest.raises(ValueError, match="num_per_split"):
        splits(num_total=5, num_per_split=6)


# ---------------------------------------------------------------- validation


@pytest.mark.parametrize(
    "action", [np.array([np.nan]), np.array([np.inf]), np.zeros(2), np.zeros((1, 1)), 0.5, "u"]
)
def test_bad_actions_raise(action):
    env = JaxEnv("pendulum")
    env.reset(seed=0)
    with pytest.raises(ValueError, match="action"):
        env.step(action)


def test_bad_arguments_raise():
    with pytest.raises(ValueError, match="actions"):
        open_loop("pendulum", np.full((1, 5, 1), np.nan), seed=0)
    with pytest.raises(ValueError, match="actions"):
        open_loop("pendulum", np.zeros((1, 5, 2)), seed=0)
    with pytest.raises(ValueError, match="observation"):
        random_rollouts("pendulum", seed=0, observation="polar")
    with pytest.raises(ValueError, match="init"):
        random_rollouts("pendulum", seed=0, init="upright")
    with pytest.raises(ValueError, match="env"):
        random_rollouts("acrobot", seed=0)
    with pytest.raises(ValueError, match="num_rollouts"):
        random_rollouts("pendulum", seed=0, num_rollouts=0)
    with pytest.raises(ValueError, match="seed"):
        random_rollouts("pendulum", seed=-1)
    with pytest.raises(ValueError, match="init_state"):
        random_rollouts("pendulum", seed=0, num_rollouts=2, init_state=np.zeros((3, 2)))
    with pytest.raises(ValueError, match="params"):
        random_rollouts("pendulum", seed=0, params=cartpole.Params())
    with pytest.raises(ValueError, match="obs"):
        Dataset(np.zeros((2, 3)), np.zeros((2, 3, 1)), np.zeros((2, 3, 2)))
