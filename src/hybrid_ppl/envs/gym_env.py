"""``JaxEnv``: a gymnasium view of a JAX system (the physics lives only in the system module).

Keys follow the dataset schedule: ``reset(seed=s)`` starts episode 0 with key
``fold_in(key(s), 0)``, each later ``reset()`` (no seed) the next episode index. Episode ``i``
after ``reset(seed=s)``, fed the same actions, reproduces rollout ``i`` of
``collect.open_loop(..., seed=s)`` / ``collect.rollout(..., seed=s)``.

Importing this module registers the gymnasium ids (:func:`hybrid_ppl.envs.register`), so
``gymnasium.make("hybrid_ppl.envs.gym_env:hybrid_ppl/Pendulum-v0")`` works in a fresh process.
"""

from functools import partial
from typing import Any

import gymnasium
import jax
import jax.numpy as jnp
import numpy as np

from hybrid_ppl.envs import base, register


@partial(jax.jit, static_argnames=("system", "init"))
def _reset(system, init, params, key):
    k_reset, _ = base.split_episode_key(key)
    return system.reset(k_reset, params, init)


@partial(jax.jit, static_argnames=("system",))
def _transition(system, params, key, t, state, action):
    _, k_steps = base.split_episode_key(key)
    _, k_noise = base.step_keys(k_steps, t)
    u = base.clip_action(params, action)
    nxt = base.noisy_step(system, params, k_noise, state, u)
    return nxt, system.cost(state, u)


@partial(jax.jit, static_argnames=("system", "observation"))
def _observe(system, observation, state):
    return system.observe(state, observation)


class JaxEnv(gymnasium.Env):
    """Gymnasium environment over a system module (``ball``, ``pendulum``, ``cartpole``).

    Args:
        system: a system module or its name / gymnasium id.
        observation: ``"joint"`` or ``"trig"`` (the ball has ``"joint"`` only).
        init: default reset mode, ``"global"`` or ``"local"`` (hanging down,
            ``th ~ U[pi ± pi/18]``, zero velocities); ``reset(options={"init": ...})`` overrides
            it for one episode and ``reset(options={"state": x0})`` sets the initial state.
        params: the system's ``Params`` (default constants when None).

    ``step`` takes an action of shape ``(U,)``, clips it to ``±umax``, returns the observation of
    the noisy next state, reward ``-cost(state, clipped action)``, never terminates (use
    ``max_episode_steps``), and ``info = {"state": next raw state}``.
    """

    metadata = {"render_modes": []}

    def __init__(self, system="pendulum", observation="joint", init="global", params=None,
                 render_mode=None):
        from hybrid_ppl.envs import get_system

        base.ensure_x64()
        if render_mode is not None:
            raise ValueError(f"render_mode must be None (no rendering), got {render_mode!r}")
        self.system = get_system(system)
        self.observation = base.check_observation(self.system, observation)
        self.init = base.check_init(self.system, init)
        self.params = base.check_params(self.system, params)
        self.render_mode = None
        u = float(self.params.umax)
        self.action_space = gymnasium.spaces.Box(
            -u, u, shape=(self.system.ACT_DIM,), dtype=np.float64
        )
        low, high = self.system.observation_bounds(self.observation)
        self.observation_space = gymnasium.spaces.Box(low, high, dtype=np.float64)
        self._base_key = None
        self._episode = -1
        self._key = None
        self._t = 0
        self._state = None

    @property
    def state(self) -> np.ndarray | None:
        """Current raw state ``(S,)`` (a copy)."""
        return None if self._state is None else np.array(self._state)

    def _obs(self) -> np.ndarray:
        return np.array(_observe(self.system, self.observation, self._state), dtype=np.float64)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        if seed is not None:
            self._base_key, self._episode = jax.random.key(seed), 0
        elif self._base_key is None:
            self._base_key = jax.random.key(int(self.np_random.integers(2**62)))
            self._episode = 0
        else:
            self._episode += 1
        self._key = base.episode_key(self._base_key, self._episode)
        self._t = 0
        options = {} if options is None else dict(options)
        unknown = set(options) - {"init", "state"}
        if unknown:
            raise ValueError(f"options has unknown keys {sorted(unknown)}; use 'init' or 'state'")
        if "state" in options:
            x0 = np.asarray(options["state"], dtype=np.float64)
            if x0.shape != (self.system.STATE_DIM,) or not np.all(np.isfinite(x0)):
                raise ValueError(
                    f"options['state'] must be finite with shape ({self.system.STATE_DIM},), "
                    f"got shape {x0.shape}"
                )
            self._state = jnp.asarray(x0)
        else:
            init = base.check_init(self.system, options.get("init", self.init))
            self._state = _reset(self.system, init, self.params, self._key)
        return self._obs(), {"state": np.array(self._state)}

    def step(self, action):
        if self._state is None:
            raise RuntimeError("call reset() before step()")
        a = check_action(action, self.system.ACT_DIM)
        nxt, c = _transition(
            self.system, self.params, self._key, jnp.asarray(self._t, jnp.int32), self._state,
            jnp.asarray(a),
        )
        self._state, self._t = nxt, self._t + 1
        return self._obs(), -float(c), False, False, {"state": np.array(nxt)}


def check_action(action, act_dim: int) -> np.ndarray:
    """A finite float64 action of shape ``(act_dim,)`` or a ValueError naming ``action``."""
    try:
        a = np.asarray(action, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise ValueError(f"action must be a float array of shape ({act_dim},): {err}") from err
    if a.shape != (act_dim,):
        raise ValueError(f"action must have shape ({act_dim},), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"action must be finite, got {a}")
    return a


register()
