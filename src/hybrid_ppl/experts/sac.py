"""Soft Actor-Critic expert: rejax SAC trained on our JAX dynamics, shipped as actor weights.

Training (:func:`train`, needs the ``[experts]`` extra: rejax + gymnax) wraps a system's pure JAX
``step`` as a gymnax environment: the agent's action is held ``action_repeat`` simulator steps
(each one :func:`~hybrid_ppl.envs.base.noisy_step`, ``dt = 0.01``), the reward is minus the mean
of the system's ``cost`` over those steps, episodes start from a mix of the global and the
hanging-down (``"local"``) reset, and the observation is the scaled trig observation
(:data:`OBS_SCALE`). rejax's SAC trains in float32; every ``eval_freq`` agent steps the current
actor is scored on 32 fresh local-reset rollouts at the protocol's length (no action noise) and
the best checkpoint is kept.

Using the policy needs only jax + numpy: :func:`load` reads the shipped weights
(``experts/data/sac-<system>.npz``: the actor's arrays + a JSON config, no pickle) and
:func:`policy_fn` rebuilds the actor's forward pass in ``jax.numpy``: the deterministic action
``umax * tanh(mean(obs))`` of the squashed Gaussian. The shipped policy is evaluated at EVERY
100 Hz step (a pure ``policy(key, state, t)`` cannot hold an action), though trained with the
action held; the success rates in the shipped config were measured that way.
"""

import io
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from hybrid_ppl.envs import base
from hybrid_ppl.experts import DEMOS, DemoProtocol

SYSTEMS = ("pendulum", "cartpole")
DATA_DIR = Path(__file__).parent / "data"

# Scale of each coordinate of the trig observation fed to the actor.
OBS_SCALE = {
    "pendulum": (1.0, 1.0, 1.0 / 8.0),  # [cos th, sin th, thdot]
    "cartpole": (1.0 / 2.0, 1.0, 1.0, 1.0 / 5.0, 1.0 / 10.0),  # [x, cos, sin, xdot, thdot]
}

# Training recipes (rejax SAC hyper-parameters + our environment wrapper's settings).
RECIPES = {
    "pendulum": {
        "hidden_layer_sizes": [64, 64],
        "action_repeat": 5,
        "episode_steps": 200,  # agent steps per training episode (= 10 s at repeat 5)
        "p_local": 0.5,  # probability of the hanging-down reset (else the global one)
        "reward_scale": 1.0,
        "total_timesteps": 60_000,
        "eval_freq": 5_000,
        "num_envs": 1,
        "buffer_size": 100_000,
        "fill_buffer": 2_000,
        "batch_size": 256,
        "learning_rate": 1e-3,
        "gamma": 0.99,
        "polyak": 0.995,
        "num_epochs": 1,
    },
    "cartpole": {
        "hidden_layer_sizes": [128, 128],
        "action_repeat": 5,
        "episode_steps": 200,
        "p_local": 0.5,
        "reward_scale": 1.0,
        "total_timesteps": 100_000,
        "eval_freq": 10_000,
        "num_envs": 1,
        "buffer_size": 200_000,
        "fill_buffer": 5_000,
        "batch_size": 256,
        "learning_rate": 1e-3,
        "gamma": 0.99,
        "polyak": 0.995,
        "num_epochs": 1,
    },
}
_EVAL_ROLLOUTS = 32  # local-reset rollouts scoring each training checkpoint


class SACParams(dict):
    """``{"actor": nested dict of float32 arrays, "config": dict}``; a JAX pytree whose leaves
    are the actor's arrays (the config is static), so it can be passed to jitted code as is."""


jax.tree_util.register_pytree_node(
    SACParams,
    lambda p: ((p["actor"],), json.dumps(p["config"], sort_keys=True)),
    lambda aux, children: SACParams(actor=children[0], config=json.loads(aux)),
)


def _system(system: str):
    from hybrid_ppl.envs import SYSTEMS as ALL

    if system not in SYSTEMS:
        raise ValueError(f"system must be one of {list(SYSTEMS)}, got {system!r}")
    return ALL[system]


def _actor_of(params):
    actor = params["actor"] if "actor" in params else params
    hidden = actor["features"]
    return [hidden[f"Dense_{i}"] for i in range(len(hidden))], actor["action_mean"]


def _forward(system: str, actor, state: jax.Array) -> jax.Array:
    """Deterministic action ``(..., U)`` of the actor at raw states ``(..., S)``."""
    mod = _system(system)
    layers, head = _actor_of(actor)
    x = mod.observe(state, "trig") * jnp.asarray(OBS_SCALE[system], state.dtype)
    for layer in layers:
        x = jax.nn.relu(x @ jnp.asarray(layer["kernel"], x.dtype) + layer["bias"].astype(x.dtype))
    mean = x @ jnp.asarray(head["kernel"], x.dtype) + head["bias"].astype(x.dtype)
    return mod.Params().umax * jnp.tanh(mean)


def policy_fn(system: str):
    """The pure JAX expert ``policy(key, state, t, params) -> (U,)`` for ``envs.rollout(...,
    feed="state", policy_args=(params,))``: the deterministic (mean) action of the trained actor
    at the raw state ``(S,)``, squashed into ``±umax``; ``key`` and ``t`` are unused. ``params``
    is :func:`load`'s (or :func:`train`'s) result or its ``"actor"`` entry."""
    _system(system)

    def policy(key, state, t, params):
        return _forward(system, params, state)

    policy.__qualname__ = f"sac_{system}"
    return policy


def label(system: str, states, params=None) -> np.ndarray:
    """The deterministic (mean) action ``(..., U)`` of the actor at raw states ``(..., S)``
    (DAgger's labels); ``params`` defaults to the shipped ones."""
    params = load(system) if params is None else params
    return np.asarray(_forward(system, params, jnp.asarray(states, dtype=jnp.float64)))


def num_params(system: str, params=None) -> int:
    """Number of actor parameters (both heads of the squashed Gaussian, as rejax builds it);
    ``params`` defaults to the shipped ones."""
    params = load(system) if params is None else params
    actor = params["actor"] if "actor" in params else params
    return int(sum(np.size(a) for a in jax.tree_util.tree_leaves(actor)))


# --- save / load ------------------------------------------------------------------------------


def _path(system: str, path) -> Path:
    return DATA_DIR / f"sac-{system}.npz" if path is None else Path(path)


def _flatten(tree, prefix=""):
    out = {}
    for k, v in tree.items():
        if isinstance(v, dict):
            out.update(_flatten(v, f"{prefix}{k}/"))
        else:
            out[f"{prefix}{k}"] = np.asarray(v)
    return out


def _unflatten(flat):
    tree: dict = {}
    for name, arr in flat.items():
        node = tree
        *parents, leaf = name.split("/")
        for p in parents:
            node = node.setdefault(p, {})
        node[leaf] = arr
    return tree


def save(system: str, params, path=None) -> Path:
    """Write ``params`` (:func:`train`'s result) to ``path`` (default: the shipped
    ``experts/data/sac-<system>.npz``): ``actor/...`` arrays + ``config`` JSON, no pickle."""
    _system(system)
    if not isinstance(params, dict) or "actor" not in params or "config" not in params:
        raise ValueError("params must be a dict with 'actor' and 'config' (train()'s result)")
    if params["config"].get("system") != system:
        raise ValueError(
            f"params are for system {params['config'].get('system')!r}, not {system!r}"
        )
    path = _path(system, path)
    arrays = {f"actor/{k}": v for k, v in _flatten(params["actor"]).items()}
    buf = io.BytesIO()
    np.savez_compressed(buf, config=np.array(json.dumps(params["config"], sort_keys=True)),
                        **arrays)
    path.write_bytes(buf.getvalue())
    return path


def load(system: str, path=None) -> SACParams:
    """The shipped (or ``path``'s) parameters: ``{"actor": arrays, "config": dict}``."""
    _system(system)
    path = _path(system, path)
    if not path.exists():
        raise ValueError(f"path {path} does not exist (no SAC parameters for {system})")
    with np.load(path, allow_pickle=False) as data:
        config = json.loads(str(data["config"]))
        flat = {k[len("actor/"):]: data[k] for k in data.files if k.startswith("actor/")}
    if config.get("system") != system:
        raise ValueError(f"path {path} holds parameters for {config.get('system')!r}")
    return SACParams(actor=_unflatten(flat), config=config)


# --- evaluation and demonstrations ------------------------------------------------------------


def _evaluate(system: str, actor, key, num_rollouts: int, num_steps: int, hold: int = 1):
    """Local-reset rollouts of the deterministic actor (action recomputed every ``hold`` steps,
    held in between), no action noise. Returns ``(success (N,), mean cost (N,))``."""
    mod = _system(system)
    p = mod.Params()

    def one(k):
        k_reset, k_steps = jax.random.split(k)
        x0 = mod.reset(k_reset, p, "local")

        def body(carry, t):
            x, u_prev = carry
            u = jnp.where(t % hold == 0, _forward(system, actor, x), u_prev)
            x_next = base.noisy_step(mod, p, jax.random.fold_in(k_steps, t), x, u)
            return (x_next, u), (x, mod.cost(x, u))

        u0 = jnp.zeros((mod.ACT_DIM,), x0.dtype)
        _, (states, costs) = jax.lax.scan(body, (x0, u0), jnp.arange(num_steps))
        return base.upright(mod, states), costs.mean()

    return jax.vmap(one)(jax.random.split(key, num_rollouts))


def evaluate(system: str, params=None, *, seed: int = 1, num_rollouts: int = 50,
             num_steps: int = DEMOS.num_steps, hold: int = 1) -> dict:
    """Success rate of the noiseless deterministic policy from the local reset (float64).
    ``hold > 1`` recomputes the action only every ``hold`` steps (as in training)."""
    base.ensure_x64()
    params = load(system) if params is None else params
    success, cost = jax.jit(_evaluate, static_argnums=(0, 3, 4, 5))(
        system, params["actor"], jax.random.key(seed), num_rollouts, num_steps, hold
    )
    return {"success": int(np.sum(success)), "num_rollouts": num_rollouts,
            "mean_cost": float(np.mean(cost)), "hold": hold}


def demonstrations(system: str, protocol: DemoProtocol = DEMOS, *, params=None):
    """Demonstrations under ``protocol``: ``envs.rollout(feed="state")`` of the SAC policy plus
    ``N(0, (action_noise * umax)^2)`` noise (clipped), recorded in the JOINT observation.

    Returns a :class:`~hybrid_ppl.envs.Dataset` ``obs (N, T, D)``, ``act (N, T, 1)``,
    ``state (N, T, S)`` whose meta adds ``expert="sac"``, the training ``config``,
    ``num_params``, the protocol, and per-rollout ``success`` (:func:`envs.base.upright`).
    """
    from dataclasses import asdict

    from hybrid_ppl.envs import rollout

    mod = _system(system)
    if not isinstance(protocol, DemoProtocol):
        raise ValueError(f"protocol must be a DemoProtocol, got {type(protocol).__name__}")
    base.ensure_x64()
    params = load(system) if params is None else params
    actor = jax.tree_util.tree_map(np.asarray, dict(params["actor"]))
    noise_std = float(protocol.action_noise) * float(mod.Params().umax)

    def noisy_policy(key, state, t, actor):
        u = _forward(system, actor, state)
        return u + noise_std * jax.random.normal(key, u.shape, u.dtype)

    noisy_policy.__qualname__ = f"sac_{system}_demo"
    ds = rollout(system, noisy_policy, protocol.seed, protocol.num_rollouts, protocol.num_steps,
                 observation="joint", init=protocol.init, feed="state", policy_args=(actor,))
    success = np.asarray(base.upright(mod, ds.state)).tolist()
    meta = dict(ds.meta, expert="sac", config=params["config"],
                num_params=num_params(system, params), demo_protocol=asdict(protocol),
                action_noise_std=noise_std, success=success,
                success_rate=float(np.mean(success)))
    return type(ds)(ds.obs, ds.act, ds.state, meta)


# --- training (needs rejax + gymnax) ----------------------------------------------------------


def _gymnax_env(system: str, recipe: dict):
    """Our ``system`` as a gymnax environment (float32 under ``jax.enable_x64(False)``)."""
    from flax import struct
    from gymnax.environments import environment, spaces

    mod = _system(system)
    p = mod.Params()
    repeat = int(recipe["action_repeat"])
    scale = np.asarray(OBS_SCALE[system], np.float32)

    @struct.dataclass
    class EnvState(environment.EnvState):
        x: jax.Array

    @struct.dataclass
    class EnvParams(environment.EnvParams):
        max_steps_in_episode: int = int(recipe["episode_steps"])

    class Env(environment.Environment):
        @property
        def default_params(self):
            return EnvParams()

        def step_env(self, key, state, action, params):
            u = jnp.clip(jnp.reshape(action, (mod.ACT_DIM,)), -p.umax, p.umax)

            def sub(x, k):
                nxt = base.noisy_step(mod, p, k, x, u)
                return nxt, mod.cost(nxt, u)

            x, costs = jax.lax.scan(sub, state.x, jax.random.split(key, repeat))
            t = state.time + 1
            new = EnvState(time=t, x=x)
            done = t >= params.max_steps_in_episode
            reward = -recipe["reward_scale"] * jnp.mean(costs)
            return self.get_obs(new), new, reward, done, {}

        def reset_env(self, key, params):
            k_mix, k_global, k_local = jax.random.split(key, 3)
            local = jax.random.uniform(k_mix) < recipe["p_local"]
            x = jnp.where(local, mod.reset(k_local, p, "local"),
                          mod.reset(k_global, p, "global"))
            state = EnvState(time=0, x=x)
            return self.get_obs(state), state

        def get_obs(self, state, params=None, key=None):
            return mod.observe(state.x, "trig") * scale

        @property
        def name(self):
            return f"hybrid_ppl-{system}"

        @property
        def num_actions(self):
            return mod.ACT_DIM

        def action_space(self, params=None):
            return spaces.Box(-p.umax, p.umax, (mod.ACT_DIM,), jnp.float32)

        def observation_space(self, params):
            d = mod.OBS_DIMS["trig"]
            return spaces.Box(-jnp.inf, jnp.inf, (d,), jnp.float32)

    return Env(), EnvParams()


def train(system: str, *, seed: int = 0, total_timesteps: int | None = None,
          progress: bool = True, **overrides) -> SACParams:
    """Train SAC (rejax) on ``system``; returns ``{"actor": float32 arrays, "config": dict}``.

    ``total_timesteps`` counts agent steps (each ``action_repeat`` simulator steps; default the
    recipe's, :data:`RECIPES`); ``overrides`` replace other recipe entries. The returned actor is
    the checkpoint (one per ``eval_freq`` steps) with the most successes on local-reset rollouts
    of ``DEMOS.num_steps`` steps, the policy applied every simulator step (ties: the lower mean
    cost).
    """
    _system(system)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ValueError(f"seed must be a non-negative int, got {seed!r}")
    recipe = dict(RECIPES[system])
    unknown = set(overrides) - set(recipe)
    if unknown:
        raise ValueError(f"overrides must be recipe keys {sorted(recipe)}, got {sorted(unknown)}")
    recipe.update(overrides)
    if total_timesteps is not None:
        if isinstance(total_timesteps, bool) or not isinstance(total_timesteps, int) or (
            total_timesteps < 1
        ):
            raise ValueError(f"total_timesteps must be a positive int, got {total_timesteps!r}")
        recipe["total_timesteps"] = total_timesteps

    import gymnax
    import rejax

    def eval_callback(algo, ts, rng):
        actor = ts.actor_ts.params["params"]
        success, cost = _evaluate(system, actor, rng, _EVAL_ROLLOUTS, DEMOS.num_steps)
        if progress:
            jax.debug.print("sac " + system + " step {s}: success {n}/" + str(_EVAL_ROLLOUTS)
                            + ", mean cost {c:.3f}", s=ts.global_step, n=success.sum(),
                            c=cost.mean())
        return success.sum(), cost.mean(), actor

    start = time.perf_counter()
    with jax.enable_x64(False):
        env, env_params = _gymnax_env(system, recipe)
        algo = rejax.SAC.create(
            env=env, env_params=env_params,
            total_timesteps=int(recipe["total_timesteps"]), eval_freq=int(recipe["eval_freq"]),
            num_envs=int(recipe["num_envs"]), buffer_size=int(recipe["buffer_size"]),
            fill_buffer=int(recipe["fill_buffer"]), batch_size=int(recipe["batch_size"]),
            learning_rate=float(recipe["learning_rate"]), gamma=float(recipe["gamma"]),
            polyak=float(recipe["polyak"]), num_epochs=int(recipe["num_epochs"]),
            hidden_layer_sizes=tuple(recipe["hidden_layer_sizes"]),
            agent_kwargs={"activation": "relu"},
        )
        algo = algo.replace(eval_callback=eval_callback)
        _, (succ, cost, actors) = jax.jit(algo.train)(jax.random.key(seed))
        succ, cost = np.asarray(succ), np.asarray(cost)
    wall = time.perf_counter() - start
    # Checkpoint 0 is the untrained actor; checkpoint i follows i * eval_freq agent steps.
    best = int(max(range(len(succ)), key=lambda i: (succ[i], -cost[i])))
    actor = jax.tree_util.tree_map(lambda a: np.asarray(a[best], np.float32), actors)
    actor = jax.tree_util.tree_map(np.asarray, _to_dict(actor))
    config = {
        "system": system, "algorithm": "SAC (rejax)", "seed": seed, "activation": "relu",
        "observation": "trig", "obs_scale": list(OBS_SCALE[system]),
        "action": "umax * tanh(mean head)", "umax": float(_system(system).Params().umax),
        "reset": "local with probability p_local, else global", **recipe,
        "checkpoint_step": best * int(recipe["eval_freq"]),
        "checkpoint_eval": f"{int(succ[best])}/{_EVAL_ROLLOUTS} local-reset successes "
                           f"(policy every step, no action noise)",
        "eval_successes": succ.tolist(), "train_wall_s": round(wall, 1),
        "versions": {"jax": jax.__version__, "rejax": _version("rejax"),
                     "gymnax": gymnax.__version__ if hasattr(gymnax, "__version__")
                     else _version("gymnax")},
    }
    return SACParams(actor=actor, config=config)


def _to_dict(tree):
    if hasattr(tree, "items"):
        return {k: _to_dict(v) for k, v in tree.items()}
    return tree


def _version(dist: str) -> str:
    from importlib.metadata import version

    return version(dist)


__all__ = ["OBS_SCALE", "RECIPES", "SYSTEMS", "SACParams", "demonstrations", "evaluate", "load",
           "num_params", "policy_fn", "save", "train"]
