"""SAC expert: shipped parameters (no rejax needed), policy, demonstrations; training smoke test
behind ``importorskip("rejax")``."""

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import hybrid_ppl
from hybrid_ppl.envs import Dataset, cartpole, pendulum, rollout
from hybrid_ppl.experts import DEMOS, DemoProtocol, sac

hybrid_ppl.enable_x64()

MODULES = {"pendulum": pendulum, "cartpole": cartpole}
DEMO_DIR = Path(__file__).resolve().parents[1] / "results" / "distill" / "demos"


@pytest.mark.parametrize("system", sac.SYSTEMS)
def test_shipped_params_load(system):
    params = sac.load(system)
    assert isinstance(params, dict) and params["config"]["system"] == system
    hidden = tuple(params["config"]["hidden_layer_sizes"])
    d = MODULES[system].OBS_DIMS["trig"]
    sizes = (d, *hidden)
    expected = sum(a * b + b for a, b in zip(sizes[:-1], sizes[1:], strict=True))
    expected += 2 * (hidden[-1] + 1)  # mean and log-std heads
    assert sac.num_params(system) == expected
    assert sac.num_params(system) == {"pendulum": 4546, "cartpole": 17538}[system]
    for leaf in jax.tree_util.tree_leaves(params["actor"]):
        assert isinstance(leaf, np.ndarray) and leaf.dtype == np.float32
        assert np.all(np.isfinite(leaf))


@pytest.mark.parametrize("system", sac.SYSTEMS)
def test_policy_shape_and_bounds(system):
    mod = MODULES[system]
    params = sac.load(system)
    policy = sac.policy_fn(system)
    states = jax.random.normal(jax.random.key(0), (64, mod.STATE_DIM)) * 5.0
    keys = jax.random.split(jax.random.key(1), 64)
    u = jax.jit(jax.vmap(lambda k, x: policy(k, x, jnp.int32(0), params)))(keys, states)
    assert u.shape == (64, mod.ACT_DIM) and u.dtype == jnp.float64
    assert np.all(np.abs(np.asarray(u)) <= mod.Params().umax)
    # deterministic: the key and t are ignored; the bare actor dict works too
    u2 = policy(jax.random.key(7), states[0], 3, params["actor"])
    np.testing.assert_allclose(np.asarray(u2), np.asarray(u[0]), rtol=1e-12, atol=1e-12)
    # DAgger's labels: the same mean action at a batch of states (shipped params by default)
    np.testing.assert_allclose(sac.label(system, states), np.asarray(u), rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("system", sac.SYSTEMS)
def test_short_rollout_deterministic(system):
    params = sac.load(system)
    policy = sac.policy_fn(system)
    kw = dict(init="local", feed="state", policy_args=(params,))
    a = rollout(system, policy, 3, 2, 60, **kw)
    b = rollout(system, policy, 3, 2, 60, **kw)
    np.testing.assert_array_equal(a.state, b.state)
    np.testing.assert_array_equal(a.act, b.act)
    assert np.all(np.isfinite(a.state)) and a.act.shape == (2, 60, 1)


@pytest.mark.parametrize("system", sac.SYSTEMS)
def test_save_load_round_trip(system, tmp_path):
    params = sac.load(system)
    path = sac.save(system, params, tmp_path / "p.npz")
    again = sac.load(system, path)
    assert again["config"] == params["config"]
    flat_a, tree_a = jax.tree_util.tree_flatten(params["actor"])
    flat_b, tree_b = jax.tree_util.tree_flatten(again["actor"])
    assert tree_a == tree_b
    for x, y in zip(flat_a, flat_b, strict=True):
        assert x.dtype == y.dtype
        np.testing.assert_array_equal(x, y)
    with pytest.raises(ValueError, match="system"):
        sac.save("cartpole" if system == "pendulum" else "pendulum", params, tmp_path / "q.npz")


def test_demonstrations_small_protocol():
    proto = DemoProtocol(num_rollouts=3, num_steps=DEMOS.num_steps)
    ds = sac.demonstrations("pendulum", proto)
    assert ds.obs.shape == (3, DEMOS.num_steps, 2) and ds.state.shape == (3, DEMOS.num_steps, 2)
    assert ds.meta["expert"] == "sac" and ds.meta["feed"] == "state"
    assert ds.meta["num_params"] == sac.num_params("pendulum")
    assert ds.meta["config"]["system"] == "pendulum"
    assert len(ds.meta["success"]) == 3 and all(ds.meta["success"])
    assert np.all(np.abs(ds.act) <= pendulum.Params().umax)
    # the recorded action is the policy's plus noise: not exactly the policy's
    policy = sac.policy_fn("pendulum")
    u0 = np.asarray(policy(None, jnp.asarray(ds.state[0, 0]), 0, sac.load("pendulum")))
    assert not np.array_equal(u0, ds.act[0, 0])
    assert np.abs(u0 - ds.act[0, 0]).max() < 6 * 0.05 * 2.5


@pytest.mark.parametrize("system", sac.SYSTEMS)
def test_committed_demonstrations(system):
    path = DEMO_DIR / f"sac-{system}.npz"
    if not path.exists():
        pytest.skip(f"{path} not generated")
    ds = Dataset.load(path)
    assert ds.meta["expert"] == "sac" and ds.meta["env"] == system
    assert ds.obs.shape == (DEMOS.num_rollouts, DEMOS.num_steps, MODULES[system].OBS_DIMS["joint"])
    assert ds.meta["config"] == sac.load(system)["config"]
    assert ds.meta["success_rate"] == np.mean(ds.meta["success"])


@pytest.mark.parametrize(
    "call",
    [
        lambda: sac.load("ball"),
        lambda: sac.policy_fn("ball"),
        lambda: sac.num_params("ball"),
        lambda: sac.demonstrations("ball"),
        lambda: sac.save("ball", sac.load("pendulum")),
        lambda: sac.train("ball"),
    ],
)
def test_unknown_system_raises(call):
    with pytest.raises(ValueError, match="system"):
        call()


def test_bad_arguments_raise(tmp_path):
    with pytest.raises(ValueError, match="protocol"):
        sac.demonstrations("pendulum", protocol={"num_rollouts": 2})
    with pytest.raises(ValueError, match="path"):
        sac.load("pendulum", tmp_path / "missing.npz")
    with pytest.raises(ValueError, match="params"):
        sac.save("pendulum", {"actor": {}}, tmp_path / "x.npz")


def test_train_bad_arguments_raise_before_importing_rejax():
    with pytest.raises(ValueError, match="total_timesteps"):
        sac.train("pendulum", total_timesteps=0)
    with pytest.raises(ValueError, match="overrides"):
        sac.train("pendulum", not_a_key=1)
    with pytest.raises(ValueError, match="seed"):
        sac.train("pendulum", seed=-1)


def test_train_smoke(tmp_path):
    pytest.importorskip("rejax")
    params = sac.train("pendulum", total_timesteps=256, eval_freq=128, fill_buffer=64,
                       batch_size=16, hidden_layer_sizes=[8, 8], progress=False)
    assert params["config"]["total_timesteps"] == 256 and len(params["config"]["eval_successes"])
    assert sac.num_params("pendulum", params) == (3 * 8 + 8) + (8 * 8 + 8) + 2 * 9
    again = sac.load("pendulum", sac.save("pendulum", params, tmp_path / "p.npz"))
    u = sac.policy_fn("pendulum")(None, jnp.array([np.pi, 0.0]), 0, again)
    assert u.shape == (1,) and abs(float(u[0])) <= 2.5
