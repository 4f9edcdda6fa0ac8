"""The public boundary: user components through save/load and ArviZ, the FitResult repr, and an
import of the library that leaves gymnasium alone."""

import dataclasses
import json
import os
import subprocess
import sys
import textwrap

import jax.numpy as jnp
import numpy as np
import numpyro
import numpyro.distributions as dist
import pytest

import hybrid_ppl as hp
from hybrid_ppl.fit.result import _to_json


# ---- user components (module level: importable as test_boundary:<name>)
class SharedMeanPrior(hp.GaussianRegression):
    """A hierarchical prior: every regime's weights are centred on one shared mean (an extra
    site ``{prefix}_shared_mean (D, F)``)."""

    def sample(self, prefix, num_states, out_dim, in_dim, pooled=None):
        mean = numpyro.sample(f"{prefix}_shared_mean",
                              dist.Normal(0.0, 1.0).expand([out_dim, in_dim]).to_event(2))
        out = super().sample(prefix, num_states, out_dim, in_dim, pooled)
        return out | {f"{prefix}_shared_mean": mean}


@dataclasses.dataclass(frozen=True)
class DampedStationary(hp.Stationary):
    """A subclass with a field of its own."""

    damping: float = 0.5
    tag: tuple[str, ...] = ("a", "b")


@dataclasses.dataclass(frozen=True)
class DistributionPrior(hp.GaussianRegression):
    base: object = None  # a numpyro Distribution: not JSON


def _user_spec():
    return hp.RARHMM(2, 1, transitions=DampedStationary(damping=0.25),
                     dynamics=hp.AutoRegressive(prior=SharedMeanPrior(noise_scale=None,
                                                                      noise_dof=24.0)))


def _params(K=2, D=1, F=2):
    """Parameters of every site of a (K, D) spec with F dynamics features, the user prior's
    ``dyn_shared_mean`` included (plain arrays: no prior draw to compile)."""
    rng = np.random.default_rng(0)
    return {"init_probs": np.full(K, 1 / K), "init_weights": rng.normal(size=(K, D, 1)),
            "init_cov": np.tile(np.eye(D), (K, 1, 1)), "trans_probs": np.full((K, K), 1 / K),
            "dyn_weights": rng.normal(size=(K, D, F)), "dyn_cov": np.tile(np.eye(D), (K, 1, 1)),
            "dyn_shared_mean": rng.normal(size=(D, F))}


def _fit(spec, params=None):
    return hp.FitResult(spec=spec, params=_params() if params is None else params,
                        history=np.array([-3.0, -2.0, -1.5]), converged=True, seconds=0.25)


def _rewrite_meta(path, change):
    """Rewrite the JSON metadata of a saved FitResult (what another process would have written)."""
    with np.load(path) as f:
        arrays = {k: f[k] for k in f.files}
    arrays["meta"] = np.asarray(change(str(arrays["meta"])))
    with open(path, "wb") as f:
        np.savez(f, **arrays)


# ---- 1. save / load of user classes
def test_user_components_round_trip(tmp_path):
    fit = _fit(_user_spec())
    assert "dyn_shared_mean" in fit.params
    fit.save(tmp_path / "fit.npz")
    back = hp.FitResult.load(tmp_path / "fit.npz")
    assert back.spec == fit.spec  # dataclass equality: same classes, same fields
    assert type(back.spec.dynamics.prior) is SharedMeanPrior
    assert type(back.spec.transitions) is DampedStationary
    assert back.spec.transitions.tag == ("a", "b")
    for k, v in fit.params.items():
        np.testing.assert_array_equal(back.params[k], v)


def test_library_classes_keep_the_name_only_format():
    """Specs of the library's own classes are written as before (loadable by older versions)."""
    spec = hp.RARHMM(2, 2, 1, controls=hp.LinearFeedback())
    names = set()

    def walk(obj):
        if isinstance(obj, dict):
            names.add(obj.get("__class__"))
            [walk(v) for v in obj.values()]

    walk(_to_json(spec))
    names.discard(None)
    assert names == {"RARHMM", "Recurrent", "AutoRegressive", "GaussianRegression",
                     "InitialState", "LinearFeedback"}
    assert ':"' not in json.dumps(_to_json(hp.ARHMM(2, 1)))
    user = json.dumps(_to_json(_user_spec()))
    assert '"test_boundary:SharedMeanPrior"' in user and '"test_boundary:DampedStationary"' in user


def test_local_class_refused_at_save(tmp_path):
    class LocalPrior(hp.GaussianRegression):
        pass

    fit = _fit(hp.ARHMM(2, 1, dynamics=hp.AutoRegressive(prior=LocalPrior())))
    with pytest.raises(ValueError, match=r"LocalPrior.*importable module") as err:
        fit.save(tmp_path / "fit.npz")
    assert "spec.dynamics.prior" in str(err.value)
    assert not (tmp_path / "fit.npz").exists()


def test_main_class_warns_at_save_and_fails_to_load_elsewhere(tmp_path, monkeypatch):
    main = sys.modules["__main__"]
    cls = type("NotebookPrior", (hp.GaussianRegression,), {"__module__": "__main__"})
    cls = dataclasses.dataclass(frozen=True)(cls)
    monkeypatch.setattr(main, "NotebookPrior", cls, raising=False)
    fit = _fit(hp.ARHMM(2, 1, dynamics=hp.AutoRegressive(prior=cls(noise_dof=3.0))))
    with pytest.warns(UserWarning, match=r"__main__:NotebookPrior.*importable module"):
        fit.save(tmp_path / "fit.npz")
    assert hp.FitResult.load(tmp_path / "fit.npz").spec == fit.spec  # where it is defined
    monkeypatch.delattr(main, "NotebookPrior")  # another process: __main__ lacks it
    with pytest.raises(ValueError, match=r"__main__:NotebookPrior.*define NotebookPrior"):
        hp.FitResult.load(tmp_path / "fit.npz")


def test_missing_module_and_non_dataclass_refused_at_load(tmp_path):
    fit = _fit(_user_spec())
    fit.save(tmp_path / "fit.npz")
    _rewrite_meta(tmp_path / "fit.npz",
                  lambda m: m.replace("test_boundary:SharedMeanPrior", "gone_module:Prior"))
    with pytest.raises(ValueError, match=r"gone_module:Prior.*gone_module is importable"):
        hp.FitResult.load(tmp_path / "fit.npz")
    fit.save(tmp_path / "fit.npz")
    _rewrite_meta(tmp_path / "fit.npz",
                  lambda m: m.replace("test_boundary:SharedMeanPrior", "os.path:join"))
    with pytest.raises(ValueError, match="os.path:join is not a dataclass"):
        hp.FitResult.load(tmp_path / "fit.npz")


def test_non_json_field_refused_at_save(tmp_path):
    prior = DistributionPrior(base=dist.Normal(0.0, 1.0))
    fit = _fit(hp.ARHMM(2, 1, dynamics=hp.AutoRegressive(prior=prior)))
    with pytest.raises(ValueError, match=r"spec\.dynamics\.prior\.base: .*Normal cannot be saved"):
        fit.save(tmp_path / "fit.npz")
    assert not (tmp_path / "fit.npz").exists()


def test_arviz_names_unknown_and_reshaped_sites():
    fit = _fit(_user_spec())
    post = fit.to_arviz()["posterior"]
    assert post["dyn_shared_mean"].dims == ("chain", "draw", "dyn_shared_mean_dim_0",
                                            "dyn_shared_mean_dim_1")
    assert post["dyn_weights"].dims == ("chain", "draw", "state", "obs_dim", "dyn_feature")
    # a user's site that reuses a known name with another shape: generic dims, no failure
    params = dict(fit.params, dyn_var=jnp.ones(1), trans_probs=jnp.full((3, 3), 1 / 3))
    post = _fit(fit.spec, params).to_arviz()["posterior"]
    assert post["dyn_var"].dims == ("chain", "draw", "dyn_var_dim_0")
    assert post["trans_probs"].dims == ("chain", "draw", "trans_probs_dim_0", "trans_probs_dim_1")
    assert post["init_probs"].dims == ("chain", "draw", "state")


# ---- 2. a short repr
@pytest.mark.parametrize(("spec", "kind", "loop"), [
    (hp.ARHMM(2, 1), "transitions=stationary,", "open loop"),
    (hp.RARHMM(2, 1, 1, transitions=hp.components.Polynomial(3),
               dynamics=hp.AutoRegressive(lags=2), controls=hp.LinearFeedback()),
     "transitions=polynomial degree 3, lags=2,", "closed loop"),
    (_user_spec(), "transitions=DampedStationary (stationary),", "open loop"),
])
def test_repr_is_a_short_summary(spec, kind, loop):
    fit = _fit(spec)
    text = repr(fit)
    assert text.startswith(f"FitResult(RARHMM K=2, D=1, U={spec.act_dim}, ")
    assert kind in text and loop in text
    assert ("method='em', objective=-1.5, converged=True, iterations=2, "
            f"num_params={fit.num_params}, seconds=0.25)") in text
    assert len(text) < 250 and text.count("\n") == 1 and "array" not in text
    assert repr(dataclasses.replace(fit, history=np.zeros(0))).count("objective=nan") == 1


# ---- 3. import hybrid_ppl leaves gymnasium alone
def _fresh(code: str) -> str:
    out = subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True,
                         text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    return out.stdout


def test_import_does_not_import_gymnasium_and_register_does():
    out = _fresh("""
        import sys
        import hybrid_ppl as hp
        assert "gymnasium" not in sys.modules, "import hybrid_ppl imported gymnasium"
        hp.envs.random_rollouts  # the data side of envs needs no gymnasium
        hp.envs.get_system("hybrid_ppl/Pendulum-v0")
        assert "gymnasium" not in sys.modules
        import gymnasium
        assert "hybrid_ppl/Pendulum-v0" not in gymnasium.registry  # no registration behind it
        hp.enable_x64()
        ids = hp.envs.register()
        assert hp.envs.register() == ids  # idempotent
        env = gymnasium.make("hybrid_ppl/Pendulum-v0", observation="trig")
        assert env.spec.max_episode_steps == 250 and env.observation_space.shape == (3,)
        assert hp.envs.JaxEnv is type(env.unwrapped)
        print(ids)
    """)
    assert "hybrid_ppl/CartPole-v0" in out


def test_import_leaves_the_xla_backend_alone():
    # XLA reads XLA_FLAGS when its backend starts: importing the library (and its studies) must
    # not start it, so flags a user sets after the import still apply. An unknown flag aborts
    # the process at that moment.
    env = {**os.environ, "XLA_FLAGS": "--xla_not_a_flag"}
    code = ("import hybrid_ppl, hybrid_ppl.cli, hybrid_ppl.experiments.sysid, "
            "hybrid_ppl.experiments.distill, hybrid_ppl.baselines.neural")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                         timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    out = subprocess.run([sys.executable, "-c", code + "; hybrid_ppl.enable_x64(); "
                          "import jax.numpy as jnp; jnp.zeros(1).block_until_ready()"], env=env,
                         capture_output=True, text=True, timeout=300)
    assert out.returncode != 0 and "xla_not_a_flag" in out.stderr  # the check can fail


def test_gymnasium_module_prefix_registers_in_a_fresh_process():
    _fresh("""
        import gymnasium, jax
        jax.config.update("jax_enable_x64", True)
        env = gymnasium.make("hybrid_ppl.envs.gym_env:hybrid_ppl/BouncingBall-v0")
        assert env.spec.max_episode_steps == 150
        gymnasium.make("hybrid_ppl/CartPole-v0")  # all three are registered
    """)


# ---- argument validation at construction and at the entry points
C = hp.components


@pytest.mark.parametrize(("make", "name"), [
    (lambda: hp.AutoRegressive(lags=True), "lags"),
    (lambda: hp.AutoRegressive(affine="no"), "affine"),
    (lambda: hp.AutoRegressive(affine=2), "affine"),
    (lambda: hp.AutoRegressive(prior=None), "prior"),
    (lambda: hp.LinearFeedback(lags=True), "lags"),
    (lambda: hp.LinearFeedback(lags=0.5), "lags"),
    (lambda: hp.LinearFeedback(degree=1.5), "degree"),
    (lambda: hp.LinearFeedback(degree="2"), "degree"),
    (lambda: hp.LinearFeedback(degree=None), "degree"),
    (lambda: hp.GaussianRegression(weight_precision=True), "weight_precision"),
    (lambda: hp.GaussianRegression(weight_precision="1"), "weight_precision"),
    (lambda: hp.InitialState(concentration="2"), "concentration"),
    (lambda: hp.InitialState(concentration=float("inf")), "concentration"),
    (lambda: hp.Stationary(concentration=None), "concentration"),
    (lambda: hp.Stationary(concentration=float("inf")), "concentration"),
    (lambda: C.Neural(weight_scale=True), "weight_scale"),
    (lambda: C.Neural(weight_scale="a"), "weight_scale"),
    (lambda: C.Neural(learning_rate=float("inf")), "learning_rate"),
    (lambda: C.Neural(activation="Dense"), "activation"),
    (lambda: C.Neural(activation="Module"), "activation"),
    (lambda: C.Linear(hidden=(5,)), "hidden"),
    (lambda: C.Linear(degree=0), "degree"),
    (lambda: C.Polynomial(activation="tanh"), "activation"),
])
def test_component_settings_are_checked_at_construction(make, name):
    with pytest.raises(ValueError, match=f"^{name}:"):
        make()


def test_numpy_integers_are_integers():
    assert hp.AutoRegressive(lags=np.int64(2)).lags == 2
    assert hp.LinearFeedback(degree=np.int64(2), lags=np.int64(1)).lags == 1


@pytest.mark.parametrize(("kw", "role"), [
    (dict(dynamics=C.Neural()), "dynamics"), (dict(dynamics=None), "dynamics"),
    (dict(transitions=hp.AutoRegressive()), "transitions"),
    (dict(controls=hp.GaussianRegression()), "controls"),
    (dict(initial=hp.Stationary()), "initial"),
])
def test_a_component_in_the_wrong_role_is_refused(kw, role):
    from hybrid_ppl.components.base import check_roles

    check_roles(hp.RARHMM(2, 2, 1, controls=hp.LinearFeedback()))  # the right roles pass
    with pytest.raises(ValueError, match=f"^{role}:"):  # at construction once model.py calls it
        check_roles(hp.RARHMM(2, 2, 1, **kw))


def _point(spec):
    import jax

    return hp.FitResult(spec=spec, params=spec.init_params(jax.random.key(0)),
                        history=np.zeros(1))


@pytest.mark.parametrize(("kw", "name"), [
    (dict(target_accept_prob=1.5), "target_accept_prob"),
    (dict(target_accept_prob=True), "target_accept_prob"),
    (dict(max_tree_depth=0), "max_tree_depth"),
    (dict(max_tree_depth=(1, 2, 3)), "max_tree_depth"),
    (dict(max_tree_depth=True), "max_tree_depth"),
    (dict(nuts_kwargs={"bogus": 1}), "nuts_kwargs"),
])
def test_nuts_settings_are_checked(kw, name):
    obs = np.zeros((1, 10, 1))
    with pytest.raises(ValueError, match=f"^{name}:.*{'bogus' if name == 'nuts_kwargs' else ''}"):
        hp.ARHMM(2, 1).fit(obs, method="nuts", **kw)


@pytest.mark.parametrize(("kw", "name"), [
    (dict(seed=-1), "seed"), (dict(seed=True), "seed"), (dict(seed=1.5), "seed"),
    (dict(num_steps=0), "num_steps"), (dict(num_steps=-1), "num_steps"),
    (dict(num_steps=5.0), "num_steps"), (dict(num_sequences=0), "num_sequences"),
    (dict(num_sequences=True), "num_sequences"),
    (dict(act=np.full((1, 5, 1), np.nan)), "act"), (dict(act=np.full((1, 5, 1), np.inf)), "act"),
])
def test_sample_arguments_are_checked(kw, name):
    args = dict(seed=0, num_steps=5, num_sequences=1, act=np.zeros((1, 5, 1))) | kw
    with pytest.raises(ValueError, match=f"^{name}:"):
        _point(hp.ARHMM(2, 1, 1)).sample(**args)


def test_controller_arguments_are_checked():
    from hybrid_ppl.control import HybridController

    fit = _point(hp.ARHMM(2, 1, 1, controls=hp.LinearFeedback()))
    for kw, name in ((dict(umax=True), "umax"), (dict(umax="1"), "umax"),
                     (dict(actions="no"), "actions")):
        with pytest.raises(ValueError, match=f"^{name}:"):
            HybridController(fit, **kw)
    for seed in (-1, 1.5, True):
        with pytest.raises(ValueError, match="^seed:"):
            HybridController(fit).trace(np.zeros((1, 5, 1)), seed=seed)


def test_fit_tol_and_ensemble_seed_are_not_booleans():
    obs = np.random.default_rng(0).normal(size=(1, 20, 1))
    with pytest.raises(ValueError, match="^seed:"):
        hp.fit_ensemble(hp.ARHMM(2, 1), obs, members=1, seed=True)
    with pytest.raises(ValueError, match="^tol:"):
        hp.ARHMM(2, 1).fit(obs, tol=True, progress=False)


@pytest.mark.parametrize("splits", ["0", "-3"])
def test_cli_splits_is_a_usage_error_before_anything_is_written(tmp_path, capsys, splits):
    from hybrid_ppl.cli import main

    with pytest.raises(SystemExit) as exit_:
        main(["sysid", "--task", "ball", "--models", "arhmm", "--splits", splits,
              "--out", str(tmp_path / "out"), "--no-cache"])
    assert exit_.value.code == 2 and "--splits" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_parameters_of_another_shape_refused_at_load(tmp_path):
    """A file whose parameters do not fit its spec (here: saved before the spec's angle was
    seen on the circle, which widens the dynamics' features) is refused by name at load, not
    deep inside a compiled forecast."""
    params = {k: v for k, v in _params().items() if k != "dyn_shared_mean"}
    fit = _fit(hp.ARHMM(2, 1), params)
    fit.save(tmp_path / "fit.npz")
    assert hp.FitResult.load(tmp_path / "fit.npz").spec == fit.spec
    _rewrite_meta(tmp_path / "fit.npz", lambda m: m.replace('"angles": {"__tuple__": []}',
                                                            '"angles": {"__tuple__": [0]}'))
    shapes = r"'dyn_weights' with shape \(2, 1, 2\).*shape \(2, 1, 3\)"
    with pytest.raises(ValueError, match="path: .*" + shapes):
        hp.FitResult.load(tmp_path / "fit.npz")
