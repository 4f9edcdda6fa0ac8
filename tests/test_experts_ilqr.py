"""The trajectory-optimisation expert (crocoddyl FDDP on the JAX dynamics): node derivatives,
a swing-up plan, short demonstrations (shapes, meta, reproducibility), input checks."""

import pytest

pytest.importorskip("crocoddyl")

import jax  # noqa: E402
import numpy as np  # noqa: E402

from hybrid_ppl.envs import Dataset, base, cartpole, pendulum  # noqa: E402
from hybrid_ppl.experts import DemoProtocol, ilqr  # noqa: E402


def _fd_jac(f, z, eps=1e-6):
    """Central finite-difference Jacobian ``(out, in)`` of ``f`` at ``z``."""
    cols = []
    for i in range(z.size):
        dz = np.zeros_like(z)
        dz[i] = eps
        cols.append((np.asarray(f(z + dz)) - np.asarray(f(z - dz))) / (2 * eps))
    return np.stack(cols, axis=-1)


@pytest.mark.parametrize("system", [pendulum, cartpole])
def test_action_model_derivatives_match_finite_differences(system):
    s, u = system.STATE_DIM, system.ACT_DIM
    params = system.Params()
    step = jax.jit(lambda x, a: system.step(params, x, a))
    node = ilqr.node_function(system)
    model = ilqr.JaxActionModel(system, node, weight=2.0)
    terminal = ilqr.JaxActionModel(system, node, weight=7.0, terminal=True)
    data, tdata = model.createData(), terminal.createData()
    rng = np.random.default_rng(0)
    for _ in range(3):
        x = rng.normal(size=s) * 0.5
        x[system.ANGLE_INDEX] = rng.uniform(-3.0, 3.0)
        a = rng.uniform(-0.8, 0.8, size=u) * params.umax  # inside the box: step == model step
        model.calc(data, x, a)
        model.calcDiff(data, x, a)
        np.testing.assert_allclose(np.asarray(data.xnext), step(x, a), rtol=1e-12, atol=1e-14)
        assert data.cost == pytest.approx(2.0 * float(system.cost(x, a)), rel=1e-12)
        fx = _fd_jac(lambda z, a=a: step(z, a), x)
        fu = _fd_jac(lambda z, x=x: step(x, z), a)
        np.testing.assert_allclose(np.asarray(data.Fx), fx, atol=1e-7)
        np.testing.assert_allclose(np.reshape(data.Fu, (s, u)), fu, atol=1e-7)

        def cost_xu(z):
            return 2.0 * system.cost(z[:s], z[s:])

        z = np.concatenate([x, a])
        grad = _fd_jac(lambda w: cost_xu(w)[None], z)[0]
        hess = _fd_jac(lambda w: jax.grad(cost_xu)(w), z, eps=1e-5)
        np.testing.assert_allclose(np.asarray(data.Lx), grad[:s], atol=1e-6)
        np.testing.assert_allclose(np.reshape(data.Lu, (u,)), grad[s:], atol=1e-6)
        np.testing.assert_allclose(np.asarray(data.Lxx), hess[:s, :s], atol=1e-6)
        np.testing.assert_allclose(np.reshape(data.Lxu, (s, u)), hess[:s, s:], atol=1e-6)
        np.testing.assert_allclose(np.reshape(data.Luu, (u, u)), hess[s:, s:], atol=1e-6)

        terminal.calc(tdata, x)
        terminal.calcDiff(tdata, x)
        assert tdata.cost == pytest.approx(7.0 * float(system.cost(x, np.zeros(u))), rel=1e-12)
        np.testing.assert_allclose(np.asarray(tdata.Lx), 3.5 * grad[:s], atol=1e-5)


def test_pendulum_swing_up_plan_reaches_upright():
    settings = ilqr.SETTINGS["pendulum"]
    (xs, us, gains), stats = ilqr.nominal_plan("pendulum", settings)
    h = settings.horizon
    assert xs.shape == (h + 1, 2) and us.shape == (h, 1) and gains.shape == (h, 1, 2)
    assert np.all(np.abs(us) <= pendulum.Params().umax + 1e-12)
    assert np.isclose(xs[0, 0], np.pi - np.pi / 36)
    th_end = base.wrap(xs[-50:, 0])
    assert np.all(np.abs(th_end) < np.deg2rad(5.0))  # upright for the last 0.5 s of the plan
    assert 0 < stats["iterations"] <= settings.maxiter_nominal
    # the plan is dynamically feasible: its rollout under its own feedback law is itself
    xc, uc = ilqr.Planner(pendulum, h, settings.terminal_weight).closed_loop(
        xs[0], xs[:-1], us, gains)
    np.testing.assert_allclose(xc, xs, atol=1e-6)


def test_demonstrations_shapes_meta_and_reproducible(tmp_path):
    protocol = DemoProtocol(num_rollouts=2, num_steps=60, seed=3)
    data, gains = ilqr.demonstrations("pendulum", protocol, progress=False)
    n, t = 2, 60
    assert data.obs.shape == (n, t, 2) and data.act.shape == (n, t, 1)
    assert data.state.shape == (n, t, 2) and gains.shape == (n, t, 1, 2)
    np.testing.assert_allclose(data.obs, np.asarray(pendulum.observe(data.state, "joint")))
    assert np.all(np.abs(data.act) <= pendulum.Params().umax)
    key = base.base_key(3)
    for i in range(n):  # the protocol's reset of rollout i
        k_reset, _ = base.split_episode_key(base.episode_key(key, i))
        x0 = pendulum.reset(k_reset, pendulum.Params(), "local")
        np.testing.assert_allclose(data.state[i, 0], x0)
    m = data.meta
    assert m["expert"] == "ilqr" and m["env"] == "pendulum" and m["observation"] == "joint"
    assert m["num_rollouts"] == n and m["num_steps"] == t and m["seed"] == 3
    assert len(m["success"]) == n and all(isinstance(s, bool) for s in m["success"])
    assert m["solver"]["name"] == "crocoddyl.SolverBoxFDDP"
    assert m["mean_solve_seconds"] > 0 and m["wall_seconds"] > 0
    assert ilqr.num_params("pendulum", 120) == 120 * (2 + 1 + 2)
    # reproducible: a second run (saved, 1 rollout: the first does not depend on how many are
    # drawn) gives the same rollout bit for bit
    path, gains_path = ilqr.save_demonstrations(
        "pendulum", tmp_path, DemoProtocol(num_rollouts=1, num_steps=60, seed=3),
        progress=False)
    assert path == tmp_path / "ilqr-pendulum.npz"
    assert gains_path == tmp_path / "ilqr-pendulum-gains.npz"
    one = Dataset.load(path)
    np.testing.assert_array_equal(one.state[0], data.state[0])
    np.testing.assert_array_equal(one.act[0], data.act[0])
    assert one.meta["success"] == data.meta["success"][:1]
    with np.load(gains_path) as f:
        np.testing.assert_array_equal(f["gains"][0], gains[0])
        assert f["u_ref"].shape == (1, t, 1) and f["x_ref"].shape == (1, t, 2)
        # the recorded law reproduces the expert's action up to the added noise
        u_law = f["u_ref"][0] + np.einsum("tus,ts->tu", f["gains"][0],
                                          one.state[0] - f["x_ref"][0])
    u_law = np.clip(u_law, -2.5, 2.5)
    assert np.std(one.act[0] - u_law) < 3 * 0.05 * 2.5


@pytest.mark.parametrize("fn", [ilqr.demonstrations, ilqr.num_params])
@pytest.mark.parametrize("name", ["ball", "acrobot", 3])
def test_bad_system_raises(fn, name):
    with pytest.raises(ValueError, match="system"):
        fn(name)


def test_bad_protocol_raises():
    with pytest.raises(ValueError, match="protocol"):
        ilqr.demonstrations("pendulum", {"num_rollouts": 2}, progress=False)
    with pytest.raises(ValueError, match="num_steps"):
        ilqr.demonstrations("pendulum", DemoProtocol(num_steps=0), progress=False)
    with pytest.raises(ValueError, match="init"):
        ilqr.demonstrations("pendulum", DemoProtocol(init="sideways"), progress=False)
    with pytest.raises(ValueError, match="num_steps"):
        ilqr.num_params("cartpole", 0)


def test_label_along_a_trajectory_is_the_experts_law(tmp_path):
    """Driven by the states of its own rollout, the expert's law (DAgger's labeller) gives the
    actions it applied there before the noise; driven by other states it re-plans from them."""
    path, gains_path = ilqr.save_demonstrations(
        "pendulum", tmp_path, DemoProtocol(num_rollouts=1, num_steps=60, seed=3),
        progress=False)
    states = Dataset.load(path).state[0]
    with np.load(gains_path) as f:
        law = f["u_ref"][0] + np.einsum("tus,ts->tu", f["gains"][0], states - f["x_ref"][0])
    umax = float(pendulum.Params().umax)
    expert = ilqr.Expert(pendulum, ilqr.SETTINGS["pendulum"])
    labels = expert.label(states)
    assert labels.shape == (60, 1)
    np.testing.assert_allclose(labels, np.clip(law, -umax, umax), atol=1e-9)
    other = states + np.array([0.0, 0.3])  # a trajectory the expert did not produce
    moved = expert.label(other)
    assert np.all(np.abs(moved) <= umax) and not np.allclose(moved, labels)
    with pytest.raises(ValueError, match="states"):
        expert.label(states[:, :1])


@pytest.mark.parametrize("system", [pendulum, cartpole])
def test_action_weight_replaces_the_costs_weight_on_u(system):
    s, u = system.STATE_DIM, system.ACT_DIM
    rng = np.random.default_rng(1)
    x, a = rng.normal(size=s), rng.uniform(-1.0, 1.0, size=u)
    same = ilqr.unpack(np.asarray(ilqr.node_function(system)(x, a)), s, u)
    heavy = ilqr.unpack(np.asarray(ilqr.node_function(system, 0.5)(x, a)), s, u)
    state_cost = float(system.cost(x, np.zeros(u)))
    assert float(same["cost"]) == pytest.approx(float(system.cost(x, a)), rel=1e-12)
    assert float(heavy["cost"]) == pytest.approx(state_cost + 0.5 * float(a @ a), rel=1e-12)
    np.testing.assert_allclose(heavy["Luu"], 1.0 * np.eye(u), atol=1e-12)
    np.testing.assert_allclose(heavy["Lx"], same["Lx"], atol=1e-12)
    np.testing.assert_allclose(heavy["xnext"], same["xnext"], atol=1e-14)
