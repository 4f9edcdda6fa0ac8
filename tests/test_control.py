"""The hybrid controller against the model's own filter, its rollouts, and the distillation
runner end to end on a tiny configuration (a hand-written expert: no optional extra needed)."""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import hybrid_ppl as hp
from hybrid_ppl import envs
from hybrid_ppl.control import ControllerState
from hybrid_ppl.envs import base, pendulum
from hybrid_ppl.experiments import distill, distill_figures

P = pendulum.Params()
UMAX = float(P.umax)
SPEC = hp.RARHMM(3, 3, 1, transitions=hp.transitions.Neural((8,)),
                 controls=hp.LinearFeedback(lags=1))


def pump_law(s):
    """Energy pumping far from the top, a PD law near it (unclipped)."""
    th, thd = base.wrap(s[0]), s[1]
    excess = pendulum.energy(P, s) - pendulum.energy(P, jnp.zeros(2))
    return jnp.where(jnp.abs(th) < 0.6, -(20.0 * th + 4.0 * thd),
                     UMAX * jnp.sign(-excess * thd + 1e-9))


def pump_expert(key, s, t):
    """The pump law plus the protocol's action noise."""
    u = pump_law(s)
    return jnp.clip(u + 0.05 * UMAX * jax.random.normal(key, ()), -UMAX, UMAX)[None]


@pytest.fixture(scope="module")
def demos():
    return envs.rollout("pendulum", pump_expert, 0, 6, 120, init="local", feed="state")


@pytest.fixture(scope="module")
def fit(demos):
    obs = np.asarray(pendulum.observe(demos.state, "trig"))
    return SPEC.fit(obs, demos.act, num_iters=5, progress=False)


@pytest.fixture(scope="module")
def closed_loop(fit):
    ctrl = hp.HybridController(fit, umax=UMAX)
    data = envs.rollout("pendulum", ctrl.policy, 3, 3, 60, observation="trig", init="local",
                        policy_args=ctrl.policy_args, policy_state=ctrl.init())
    return ctrl, data


def test_rollout_is_the_controller(closed_loop):
    ctrl, data = closed_loop
    act, regimes, belief = ctrl.trace(data.obs)
    np.testing.assert_array_equal(act, data.act)  # the rollout ran exactly this controller
    assert np.all(np.abs(act) <= UMAX) and regimes.shape == data.obs.shape[:2]
    np.testing.assert_allclose(belief.sum(-1), 1.0, atol=1e-12)
    # stepping from Python is the same function as the compiled trace
    carry = ctrl.init()
    for t in range(10):
        u, carry = ctrl.step(carry, data.obs[1, t])
        np.testing.assert_allclose(np.asarray(u), act[1, t], atol=1e-12)
        assert int(carry.regime) == regimes[1, t]
    np.testing.assert_allclose(ctrl.belief(carry), belief[1, 9], atol=1e-12)


def test_fast_step_is_the_policy(fit, closed_loop):
    """``step`` (the fit's own work hoisted out of the compiled call, the carry packed in one
    buffer) is the same function as ``trace`` (the ``policy`` in a scan), here with a sampled
    regime (the key's path; the mode's is checked above) and the actions' likelihood: actions,
    regimes and beliefs at every step, and the carry's views."""
    _, data = closed_loop
    obs = data.obs[:, :5]
    ctrl = hp.HybridController(fit, choice="sample", umax=UMAX, actions=True)
    act, regimes, belief = ctrl.trace(obs, seed=2)
    key = jax.random.split(jax.random.key(2), obs.shape[0])[1]  # trace's key of sequence 1
    carry = ctrl.init()
    for t in range(obs.shape[1]):
        u, carry = ctrl.step(carry, obs[1, t], jax.random.fold_in(key, t))
        np.testing.assert_allclose(np.asarray(u), act[1, t], rtol=0, atol=1e-12)
        np.testing.assert_allclose(ctrl.belief(carry), belief[1, t], rtol=0, atol=1e-12)
        assert int(carry.regime) == regimes[1, t] and int(carry.t) == t + 1
    np.testing.assert_array_equal(np.asarray(carry.history[0]), obs[1, -1])
    np.testing.assert_array_equal(np.asarray(carry.last_action), np.asarray(u))
    legacy = ctrl.step(carry, obs[1, 0], jax.random.key_data(key))  # a raw uint32 key
    typed = ctrl.step(carry, obs[1, 0], key)
    np.testing.assert_array_equal(np.asarray(legacy[1].packed), np.asarray(typed[1].packed))
    for bad in ("not a key", jax.random.split(key)):
        with pytest.raises(ValueError, match="key"):
            ctrl.step(carry, obs[1, 0], bad)
    np.testing.assert_array_equal(np.exp(np.asarray(carry.log_belief)), ctrl.belief(carry))


def test_belief_is_the_models_filter(fit, closed_loop):
    """``actions=True``: the online belief equals the batch filter of the closed-loop model on
    the rollout; ``actions=False``: the filter of the same model without the control term."""
    _, data = closed_loop
    exact = hp.HybridController(fit, umax=UMAX, actions=True)
    act, _, belief = exact.trace(data.obs)
    log_f = np.asarray(fit.filter(data.obs, act).log_filtered)
    np.testing.assert_allclose(belief, np.exp(log_f), rtol=1e-8, atol=1e-12)
    act, _, belief = hp.HybridController(fit, umax=UMAX).trace(data.obs)
    open_loop = dataclasses.replace(fit, spec=dataclasses.replace(fit.spec, controls=None))
    log_f = np.asarray(open_loop.filter(data.obs, act).log_filtered)
    np.testing.assert_allclose(belief, np.exp(log_f), rtol=1e-8, atol=1e-12)
    assert not np.allclose(log_f, np.asarray(fit.filter(data.obs, act).log_filtered))


def test_mode_choice_is_the_argmax(closed_loop):
    ctrl, data = closed_loop
    _, regimes, belief = ctrl.trace(data.obs)
    np.testing.assert_array_equal(regimes, belief.argmax(-1))
    sampled = hp.HybridController(ctrl.fit, choice="sample", umax=UMAX)
    _, z, b = sampled.trace(data.obs, seed=1)
    assert z.shape == regimes.shape and np.all((z >= 0) & (z < SPEC.num_states))


def test_controllers_reconstruct_the_mean(fit):
    C = fit.controllers()
    K, U, D = SPEC.num_states, SPEC.act_dim, SPEC.obs_dim
    assert C["K"].shape == (K, U, D) and C["H"].shape == (K, 1, U, D)
    assert C["k"].shape == (K, U) and C["Sigma"].shape == (K, U, U)
    x, prev = np.array([0.9, 0.3, -1.0]), np.array([0.8, 0.4, -0.5])
    direct = C["K"] @ x + C["H"][:, 0] @ prev + C["k"]
    G = SPEC.controls.features(jnp.asarray(x), jnp.asarray(prev)[None])
    np.testing.assert_allclose(direct, np.asarray(SPEC.controls.mean(fit.params, G)), atol=1e-12)
    with pytest.raises(ValueError, match="controllers"):
        dataclasses.replace(fit, spec=dataclasses.replace(fit.spec, controls=None)).controllers()


def test_bad_input(fit):
    open_loop = dataclasses.replace(fit, spec=dataclasses.replace(fit.spec, controls=None))
    with pytest.raises(ValueError, match="fit"):
        hp.HybridController(open_loop)
    with pytest.raises(ValueError, match="fit"):
        hp.HybridController("not a fit")
    with pytest.raises(ValueError, match="choice"):
        hp.HybridController(fit, choice="best")
    with pytest.raises(ValueError, match="umax"):
        hp.HybridController(fit, umax=-1.0)
    ctrl = hp.HybridController(fit)
    with pytest.raises(ValueError, match="x"):
        ctrl.step(ctrl.init(), np.zeros(2))
    with pytest.raises(ValueError, match="x"):
        ctrl.step(ctrl.init(), np.array([1.0, np.nan, 0.0]))
    with pytest.raises(ValueError, match="key"):
        hp.HybridController(fit, choice="sample").step(ctrl.init(), np.zeros(3))
    with pytest.raises(ValueError, match="carry"):
        ctrl.step(ctrl.init().packed, np.zeros(3))
    with pytest.raises(ValueError, match="carry"):  # a carry of another layout (W = 2)
        ctrl.step(ControllerState.pack(np.zeros(3), np.zeros((2, 3)), np.zeros(1), 0, 0),
                  np.zeros(3))
    with pytest.raises(ValueError, match="obs"):
        ctrl.trace(np.zeros((2, 5, 2)))


def test_upright_and_wilson():
    T = 150
    up = np.zeros((2, T, 2))
    up[1, -50, 0] = np.deg2rad(16.0)  # one step out of the window's tolerance
    up[0, :T - 100, 0] = np.pi  # hanging down before the window does not matter
    np.testing.assert_array_equal(np.asarray(base.upright(pendulum, up)), [True, False])
    up[0, -1, 0] = 2 * np.pi + 0.1  # angles are wrapped
    assert bool(base.upright(pendulum, up[0]))
    with pytest.raises(ValueError, match="states"):
        base.upright(pendulum, up[:, :50])
    lo, hi = distill.wilson(5, 10)
    assert lo == pytest.approx(0.2366, abs=1e-4) and hi == pytest.approx(0.7634, abs=1e-4)
    assert distill.wilson(0, 10) == pytest.approx((0.0, 0.2775), abs=1e-4)
    assert distill.wilson(50, 50)[1] == 1.0
    with pytest.raises(ValueError, match="successes"):
        distill.wilson(11, 10)


# the family and sizes of SPEC, so the runner reuses the fixture's compiled EM program
TINY = distill.Protocol(num_states=3, hidden=8, num_demos=6, em_iters=3, fit_seeds=(0, 1),
                        num_eval=3, eval_steps=110, families=("ar1",))


def test_distill_runner_end_to_end(tmp_path, demos):
    demos_dir = tmp_path / "demos"
    demos_dir.mkdir()
    data = dataclasses.replace(demos, meta=dict(demos.meta, num_params=7, success=[True] * 6))
    data.save(demos_dir / "sac-pendulum.npz")
    out = tmp_path / "out"
    res = distill.run(["pendulum"], ["sac"], TINY, out, progress=False, demos_dir=demos_dir)
    stored = json.loads((out / "pendulum-sac.json").read_text())
    assert stored == json.loads(json.dumps(res["pendulum-sac"]))
    assert set(stored["entries"]) == {"ar1"}
    for e in stored["entries"].values():
        flags = np.asarray(e["success_flags"])
        assert flags.shape == (TINY.num_eval,) and e["successes"] == flags.sum()
        lo, hi = e["wilson95"]
        assert 0 <= lo <= e["success_rate"] <= hi <= 1
        assert e["expert_num_params"] == 7 and e["expert_demo_success"] == 1.0
        assert e["latency"]["in_scan_us"] > 0 and e["hybrid_num_params"] > 0
        assert [r["seed"] for r in e["runs"]] == [0, 1] and e["seed"] in (0, 1)
        head = max(e["runs"], key=lambda r: r["objective"])
        assert head["success_flags"] == e["success_flags"]
        assert e["success_worst_over_seeds"] == min(r["successes"] for r in e["runs"]) / 3
    assert (out / "fits" / "pendulum-sac-ar1.npz").exists()
    paths = distill_figures.write_all(out)
    assert [p.name for p in paths] == ["portraits-pendulum.png", "trajectories.png", "table.md"]
    assert all(p.stat().st_size > 10_000 for p in paths[:2])
    assert "| pendulum | sac (7) | 1-step auto-regressive |" in paths[2].read_text()
    # 3 regimes x (1 x (3 + 3 + 1) gains + 1 variance): 1-step AR feedback on trig (D = 3)
    assert stored["entries"]["ar1"]["controller_num_params"] == 3 * 8
    # resume: a deleted entry is recomputed identically
    del stored["entries"]["ar1"]
    (out / "pendulum-sac.json").write_text(json.dumps(stored))
    again = distill.run(["pendulum"], ["sac"], TINY, out, progress=False, demos_dir=demos_dir)
    e1, e0 = again["pendulum-sac"]["entries"]["ar1"], res["pendulum-sac"]["entries"]["ar1"]
    for r1, r0 in zip(e1["runs"], e0["runs"], strict=True):
        assert r1["success_flags"] == r0["success_flags"] and r1["objective"] == r0["objective"]
    with pytest.raises(ValueError, match="protocol"):
        distill.run(["pendulum"], ["sac"], dataclasses.replace(TINY, em_iters=4), out,
                    progress=False, demos_dir=demos_dir)
    with pytest.raises(ValueError, match="systems"):
        distill.run(["ball"], ["sac"], TINY, out, progress=False)
    with pytest.raises(ValueError, match="expert"):
        distill.demonstrations("pendulum", "mpc", demos_dir)


def test_cli_distill_arguments():
    from hybrid_ppl import cli

    args = cli._parser().parse_args(["distill", "--quick", "--system", "pendulum"])
    assert args.quick and args.system == ["pendulum"] and args.expert == list(distill.EXPERTS)
    assert args.demos == "results/distill/demos"  # the committed demonstrations, whatever --out
    with pytest.raises(SystemExit):
        cli._parser().parse_args(["distill", "--system", "ball"])


def test_dagger_relabels_the_learners_rollouts_and_refits(tmp_path, demos, fit):
    """DAgger (``Protocol.dagger_rounds``): the learner's rollouts carry the labeller's actions
    at the states they visited, are aggregated with the demonstrations and every seed is
    refitted; without it the stored protocol has no DAgger fields (older results resume)."""

    def label(states):  # the pump expert without its noise, at every visited state
        law = jax.vmap(jax.vmap(lambda s: jnp.clip(pump_law(s), -UMAX, UMAX)[None]))
        return np.asarray(law(jnp.asarray(states)))

    one = dataclasses.replace(TINY, fit_seeds=(0,))
    proto = dataclasses.replace(one, dagger_rounds=1, dagger_rollouts=2)
    ctrl = hp.HybridController(fit, umax=UMAX)
    obs, acts, info = distill.relabelled(ctrl, "pendulum", proto, label, 0, 120)
    again = envs.rollout("pendulum", ctrl.policy, proto.dagger_seed, 2, 120, observation="trig",
                         init="local", policy_args=ctrl.policy_args, policy_state=ctrl.init())
    np.testing.assert_array_equal(obs, again.obs)  # the learner's own rollouts
    np.testing.assert_array_equal(acts, label(again.state))  # relabelled by the expert
    assert info["learner_successes"] in (0, 1, 2) and info["label_seconds"] >= 0
    entry = distill.run_entry("pendulum", "sac", "ar1", proto, demos, label=label)
    plain = distill.run_entry("pendulum", "sac", "ar1", one, demos)
    assert [d["round"] for d in entry["dagger"]] == [0, 1] and "dagger" not in plain
    assert entry["dagger"][0]["seed_successes"] == [r["successes"] for r in plain["runs"]]
    assert entry["dagger"][1]["seed_successes"] == [r["successes"] for r in entry["runs"]]
    assert [r["objective"] for r in entry["runs"]] != [r["objective"] for r in plain["runs"]]
    assert "dagger_rounds" not in distill.stored_protocol(TINY)
    assert distill.stored_protocol(proto)["dagger_rollouts"] == 2
    with pytest.raises(ValueError, match="dagger_rollouts"):
        distill.run(["pendulum"], ["sac"], dataclasses.replace(TINY, dagger_rollouts=0),
                    tmp_path, progress=False)
