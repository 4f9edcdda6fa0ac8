"""Vectorised data collection (vmap over rollouts, ``lax.scan`` over time), datasets, splits.

Conventions (float64): ``state (N, T, S)``, ``obs (N, T, D)``, ``act (N, T, U)``;
``state[:, 0]`` is the reset state, ``obs[:, t] = observe(state[:, t])`` and
``state[:, t + 1] ~ N(step(state[:, t], act[:, t]), noise_var I)``. The recorded action is the
*applied* one (clipped to ``±umax``); the last action of each rollout is recorded but its
consequence is not. The ball records a zero action (``U = 1``).

Policies are pure JAX functions ``policy(key, x, t) -> action (U,)`` on ONE rollout, where ``x``
is the observation ``(D,)`` (``feed="obs"``, default) or the raw state ``(S,)``
(``feed="state"``), ``t`` an int32 time index and ``key`` a fresh key per step. They are vmapped
over rollouts and jitted; the compilation is reused for the same function object, so pass
changing parameters (gains, network weights) as ``policy_args``: ``policy(key, x, t, *args)``.
A policy with memory (a belief, a history window) is ``policy(key, x, t, carry, *args) -> (action,
carry)`` with the initial ``carry`` passed as ``policy_state``.

Seeds: rollout ``i`` of a dataset seeded ``s`` uses key ``fold_in(key(s), i)`` (so the first ``n``
rollouts do not depend on ``num_rollouts``, and ``JaxEnv.reset(seed=s)`` replays rollout 0).
"""

import json
from dataclasses import asdict, dataclass, field
from functools import partial
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from hybrid_ppl.envs import base

FEEDS = ("obs", "state")
_EXPLORE = "uniform"


def simulate(system, params, key, policy, num_steps: int, *, observation: str = "joint",
             init: str = "global", init_state=None, feed: str = "obs", policy_args=(),
             policy_state=None):
    """One rollout as a pure JAX function (jit / vmap / grad it freely).

    Args:
        system: a system module; params: its ``Params``; key: the rollout's key.
        policy: ``policy(key, x, t, *policy_args) -> (U,)``, or with ``policy_state`` (the
            initial carry of a policy with memory) ``policy(key, x, t, carry, *policy_args) ->
            ((U,), carry)``; num_steps: ``T`` (static).
        init_state: optional ``(S,)`` initial state (else ``system.reset(..., init)``).

    Returns:
        ``(state (T, S), obs (T, D), act (T, U))`` with the conventions of the module docstring.
    """
    k_reset, k_steps = base.split_episode_key(key)
    x0 = system.reset(k_reset, params, init) if init_state is None else init_state

    def body(carry, t):
        x, memory = carry
        k_policy, k_noise = base.step_keys(k_steps, t)
        o = system.observe(x, observation)
        fed = o if feed == "obs" else x
        if policy_state is None:
            u = policy(k_policy, fed, t, *policy_args)
        else:
            u, memory = policy(k_policy, fed, t, memory, *policy_args)
        u = base.clip_action(params, u)
        return (base.noisy_step(system, params, k_noise, x, u), memory), (x, o, u)

    _, (states, obs, act) = jax.lax.scan(body, (x0, policy_state),
                                         jnp.arange(num_steps, dtype=jnp.int32))
    return states, obs, act


@partial(jax.jit, static_argnames=("system", "policy", "num_steps", "observation", "init", "feed"))
def _batch(system, policy, num_steps, observation, init, feed, params, keys, init_states,
           actions, policy_args, policy_state=None):
    def one(key, x0, acts):
        if policy == _EXPLORE:
            def pol(k, x, t):
                return jax.random.uniform(
                    k, (system.ACT_DIM,), minval=-params.umax, maxval=params.umax
                )
        elif acts is not None:
            def pol(k, x, t):
                return acts[t]
        else:
            pol = policy
        own = pol is policy
        return simulate(system, params, key, pol, num_steps, observation=observation,
                        init=init, init_state=x0, feed=feed,
                        policy_args=policy_args if own else (),
                        policy_state=policy_state if own else None)

    return jax.vmap(one)(keys, init_states, actions)


def _meta_value(x):
    return x.item() if isinstance(x, np.generic | jax.Array) else x


def _collect(env, seed, num_rollouts, num_steps, *, observation, init, params, init_state,
             feed, policy, actions, policy_name, policy_args=(), policy_state=None) -> "Dataset":
    from hybrid_ppl.envs import get_system

    base.ensure_x64()
    system = get_system(env)
    base.check_observation(system, observation)
    base.check_init(system, init)
    params = base.check_params(system, params)
    if feed not in FEEDS:
        raise ValueError(f"feed must be one of {list(FEEDS)}, got {feed!r}")
    num_rollouts = _positive_int(num_rollouts, "num_rollouts")
    num_steps = _positive_int(system.NUM_STEPS if num_steps is None else num_steps, "num_steps")
    key0 = base.base_key(seed)
    if init_state is not None:
        init_state = np.asarray(init_state, dtype=np.float64)
        if init_state.shape != (num_rollouts, system.STATE_DIM) or not np.all(
            np.isfinite(init_state)
        ):
            raise ValueError(
                f"init_state must be finite with shape ({num_rollouts}, {system.STATE_DIM}), "
                f"got shape {init_state.shape}"
            )
        init_state = jnp.asarray(init_state)
    keys = jax.vmap(lambda i: base.episode_key(key0, i))(jnp.arange(num_rollouts))
    states, obs, act = _batch(system, policy, num_steps, observation, init, feed, params, keys,
                              init_state, actions, tuple(policy_args), policy_state)
    meta = {
        "env": system.NAME,
        "env_id": system.ENV_ID,
        "observation": observation,
        "init": "given" if init_state is not None else init,
        "seed": int(seed) if isinstance(seed, int | np.integer) else None,
        "key_data": None if isinstance(seed, int | np.integer) else _key_data(key0),
        "num_rollouts": num_rollouts,
        "num_steps": num_steps,
        "dt": float(params.dt),
        "params": {k: _meta_value(v) for k, v in asdict(params).items()},
        "policy": policy_name,
        "feed": feed,
        "protocol": {
            "process_noise": "x[t+1] ~ N(step(x[t], u[t]), noise_var I), noise_var a variance",
            "exploration": "u ~ U[-umax, umax] i.i.d. per step" if policy == _EXPLORE else None,
            "action_clip": f"|u| <= umax = {float(params.umax)}",
            "convention": "obs[:, t+1] follows act[:, t] in state[:, t]; last act unused",
        },
        "versions": _versions(),
    }
    return Dataset(np.asarray(obs), np.asarray(act), np.asarray(states), meta)


def random_rollouts(env, seed, num_rollouts: int = 25, num_steps: int | None = None, *,
                    observation: str = "joint", init: str = "global", params=None,
                    init_state=None) -> "Dataset":
    """Exploration data (docs/protocol.md, "Data"): ``u ~ U[-umax, umax]`` i.i.d. at every step.

    Args:
        env: system name (``"ball"``, ``"pendulum"``, ``"cartpole"``), gymnasium id or module.
        seed: int (recorded in the metadata) or a jax key.
        num_rollouts: ``N``; num_steps: ``T`` (default: the protocol's 150 / 250).
        observation: ``"joint"`` or ``"trig"``; init: ``"global"`` or ``"local"``.
        params: the system's ``Params`` (default constants); init_state: optional ``(N, S)``.
    """
    return _collect(env, seed, num_rollouts, num_steps, observation=observation, init=init,
                    params=params, init_state=init_state, feed="obs", policy=_EXPLORE,
                    actions=None, policy_name="uniform")


def rollout(env, policy, seed, num_rollouts: int, num_steps: int | None = None, *,
            observation: str = "joint", init: str = "global", params=None, init_state=None,
            feed: str = "obs", policy_args=(), policy_state=None) -> "Dataset":
    """Closed-loop rollouts of ``policy(key, x, t, *policy_args) -> (U,)``.

    ``x`` is the observation (``feed="obs"``) or the raw state (``feed="state"``); the other
    arguments are those of :func:`random_rollouts`. ``policy_args`` (a tuple of arrays / pytrees,
    shared by all rollouts) are traced, so new values do not recompile. A policy with memory
    takes its carry after ``t`` and returns ``(action, carry)``; ``policy_state`` is the carry
    every rollout starts from (e.g. :meth:`hybrid_ppl.HybridController.init`).
    """
    if not callable(policy):
        raise ValueError(f"policy must be callable policy(key, x, t), got {type(policy).__name__}")
    if not isinstance(policy_args, tuple | list):
        raise ValueError(f"policy_args must be a tuple, got {type(policy_args).__name__}")
    name = getattr(policy, "__qualname__", type(policy).__name__)
    return _collect(env, seed, num_rollouts, num_steps, observation=observation, init=init,
                    params=params, init_state=init_state, feed=feed, policy=policy,
                    actions=None, policy_name=name, policy_args=policy_args,
                    policy_state=policy_state)


def open_loop(env, actions, seed, *, observation: str = "joint", init: str = "global",
              params=None, init_state=None) -> "Dataset":
    """Replay action sequences ``actions (N, T, U)`` (clipped to ``±umax``) from fresh resets."""
    from hybrid_ppl.envs import get_system

    system = get_system(env)
    a = np.asarray(actions, dtype=np.float64)
    if a.ndim != 3 or a.shape[2] != system.ACT_DIM or not np.all(np.isfinite(a)):
        raise ValueError(
            f"actions must be finite with shape (N, T, {system.ACT_DIM}), got shape {a.shape}"
        )
    return _collect(env, seed, a.shape[0], a.shape[1], observation=observation, init=init,
                    params=params, init_state=init_state, feed="obs", policy=None,
                    actions=jnp.asarray(a), policy_name="open_loop")


def _key_data(key) -> list[int]:
    if jnp.issubdtype(key.dtype, jax.dtypes.prng_key):
        key = jax.random.key_data(key)
    return np.asarray(key).ravel().tolist()


def _positive_int(value, name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 1:
        raise ValueError(f"{name} must be a positive int, got {value!r}")
    return int(value)


def _versions() -> dict[str, str]:
    import gymnasium

    import hybrid_ppl

    return {"hybrid_ppl": hybrid_ppl.__version__, "jax": jax.__version__,
            "numpy": np.__version__, "gymnasium": gymnasium.__version__}


@dataclass(frozen=True, eq=False)
class Dataset:
    """Rollouts: ``obs (N, T, D)``, ``act (N, T, U)``, ``state (N, T, S)`` float64 + ``meta``."""

    obs: np.ndarray
    act: np.ndarray
    state: np.ndarray
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self):
        for name in ("obs", "act", "state"):
            arr = np.asarray(getattr(self, name), dtype=np.float64)
            if arr.ndim != 3:
                raise ValueError(f"{name} must have shape (N, T, dim), got {arr.shape}")
            object.__setattr__(self, name, arr)
        if not (self.obs.shape[:2] == self.act.shape[:2] == self.state.shape[:2]):
            raise ValueError(
                f"obs, act and state must share (N, T), got {self.obs.shape}, "
                f"{self.act.shape}, {self.state.shape}"
            )
        if not isinstance(self.meta, dict):
            raise ValueError(f"meta must be a dict, got {type(self.meta).__name__}")

    @property
    def num_rollouts(self) -> int:
        return self.obs.shape[0]

    @property
    def num_steps(self) -> int:
        return self.obs.shape[1]

    def __len__(self) -> int:
        return self.num_rollouts

    def subset(self, indices) -> "Dataset":
        """The rollouts ``indices`` (e.g. one row of :func:`splits`); meta records them."""
        idx = np.asarray(indices)
        if idx.ndim != 1 or idx.dtype.kind not in "iu" or np.any(idx < 0) or np.any(
            idx >= self.num_rollouts
        ):
            raise ValueError(
                f"indices must be a 1-d int array in [0, {self.num_rollouts}), got {indices!r}"
            )
        meta = dict(self.meta, subset=idx.tolist())
        return Dataset(self.obs[idx], self.act[idx], self.state[idx], meta)

    def save(self, path) -> Path:
        """Write ``obs``, ``act``, ``state`` and ``meta`` (JSON) to an ``.npz`` file."""
        path = Path(path)
        try:
            meta_json = json.dumps(self.meta, sort_keys=True)
        except TypeError as err:
            raise ValueError(f"meta must be JSON-serialisable: {err}") from err
        with path.open("wb") as f:
            np.savez_compressed(f, obs=self.obs, act=self.act, state=self.state,
                                meta=np.array(meta_json))
        return path

    @classmethod
    def load(cls, path) -> "Dataset":
        """Read a file written by :meth:`save` (bit-exact arrays, same ``meta``)."""
        with np.load(Path(path), allow_pickle=False) as data:
            missing = {"obs", "act", "state", "meta"} - set(data.files)
            if missing:
                raise ValueError(f"path {path} is not a Dataset file: missing {sorted(missing)}")
            return cls(data["obs"], data["act"], data["state"], json.loads(str(data["meta"])))


def splits(num_total: int = 25, num_per_split: int = 10, num_splits: int = 24,
           seed: int = 0) -> np.ndarray:
    """``(num_splits, num_per_split)`` sorted rollout indices, each row distinct in
    ``[0, num_total)`` (docs/protocol.md, "Data": 24 random subsets of 10 of 25), reproducible."""
    num_total = _positive_int(num_total, "num_total")
    num_per_split = _positive_int(num_per_split, "num_per_split")
    num_splits = _positive_int(num_splits, "num_splits")
    if num_per_split > num_total:
        raise ValueError(f"num_per_split must be <= num_total={num_total}, got {num_per_split}")
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
        raise ValueError(f"seed must be a non-negative int, got {seed!r}")
    rng = np.random.default_rng(int(seed))
    order = np.argsort(rng.random((num_splits, num_total)), axis=1, kind="stable")
    return np.sort(order[:, :num_per_split], axis=1).astype(np.int64)
