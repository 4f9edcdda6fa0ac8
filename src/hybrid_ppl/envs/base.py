"""Pieces shared by every system: RK4, angle wrapping, process noise, key schedule, checks.

A *system* is a module (``ball``, ``pendulum``, ``cartpole``) exposing

- ``NAME``, ``ENV_ID``, ``STATE_DIM``, ``ACT_DIM``, ``OBS_DIMS`` (``{space: D}``),
  ``INITS`` (reset modes), ``NUM_STEPS`` (protocol rollout length);
- ``Params``: a frozen dataclass registered as a JAX pytree (``dt``, ``umax``, ``noise_var``
  and the physical constants);
- ``dynamics(params, state, action) -> state_dot`` (continuous time, no clipping);
- ``step(params, state, action) -> next_state``: deterministic, jittable, differentiable
  (action clip, RK4, state clip / bounce rule);
- ``reset(key, params, init) -> state``; ``observe(state, observation) -> obs`` (any leading
  axes); ``cost(state, action)`` (any leading axes); ``energy(params, state)``;
  ``observation_bounds(observation) -> (low, high)`` for the gymnasium Box;
  ``limits(params, observation) -> hybrid_ppl.data.Box``, the states' known limits.
"""

from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

OBSERVATIONS = ("joint", "trig")


def ensure_x64() -> None:
    """The library computes in float64 (see :func:`hybrid_ppl.enable_x64`)."""
    from ..config import require_x64

    require_x64()


def wrap(angle: jax.Array) -> jax.Array:
    """Map angles to ``[-pi, pi)``."""
    return jnp.mod(angle + jnp.pi, 2.0 * jnp.pi) - jnp.pi


def rk4(f: Callable, state: jax.Array, action: jax.Array, dt) -> jax.Array:
    """One classical Runge-Kutta-4 step of ``x' = f(x, u)`` with ``u`` held over ``dt``."""
    k1 = f(state, action)
    k2 = f(state + 0.5 * dt * k1, action)
    k3 = f(state + 0.5 * dt * k2, action)
    k4 = f(state + dt * k3, action)
    return state + dt / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def clip_action(params, action: jax.Array) -> jax.Array:
    """Clip an action ``(..., U)`` to ``[-umax, umax]``."""
    return jnp.clip(action, -params.umax, params.umax)


def noisy_step(system, params, key: jax.Array, state: jax.Array, action: jax.Array) -> jax.Array:
    """``x' ~ N(step(x, u), noise_var I)``; ``noise_var`` is a variance. Shapes ``(S,), (U,)``."""
    mean = system.step(params, state, action)
    return mean + jnp.sqrt(params.noise_var) * jax.random.normal(key, mean.shape, mean.dtype)


def episode_key(base_key: jax.Array, index) -> jax.Array:
    """Key of rollout ``index`` of a dataset (episode ``index`` of an env) from ``base_key``."""
    return jax.random.fold_in(base_key, index)


def split_episode_key(key: jax.Array) -> tuple[jax.Array, jax.Array]:
    """``(reset_key, steps_key)`` of one rollout."""
    k_reset, k_steps = jax.random.split(key)
    return k_reset, k_steps


def step_keys(steps_key: jax.Array, t) -> tuple[jax.Array, jax.Array]:
    """``(policy_key, noise_key)`` of time step ``t``."""
    k_policy, k_noise = jax.random.split(jax.random.fold_in(steps_key, t))
    return k_policy, k_noise


def base_key(seed) -> jax.Array:
    """A JAX key from an int seed (or a key, returned unchanged)."""
    if isinstance(seed, (int, np.integer)) and not isinstance(seed, bool):
        if seed < 0:
            raise ValueError(f"seed must be a non-negative int or a jax key, got {seed}")
        return jax.random.key(int(seed))
    if isinstance(seed, jax.Array):
        return seed
    raise ValueError(f"seed must be a non-negative int or a jax key, got {type(seed).__name__}")


def check_observation(system, observation: str) -> str:
    """Validate an observation-space name for ``system``."""
    if observation not in system.OBS_DIMS:
        raise ValueError(
            f"observation must be one of {sorted(system.OBS_DIMS)} for {system.NAME}, "
            f"got {observation!r}"
        )
    return observation


def check_init(system, init: str) -> str:
    """Validate a reset mode for ``system``."""
    if init not in system.INITS:
        raise ValueError(
            f"init must be one of {list(system.INITS)} for {system.NAME}, got {init!r}"
        )
    return init


def check_params(system, params):
    """Default parameters when ``params`` is None; else check its type."""
    if params is None:
        return system.Params()
    if not isinstance(params, system.Params):
        raise ValueError(
            f"params must be a {system.NAME}.Params instance, got {type(params).__name__}"
        )
    return params


def upright(system, states, window: int = 100, tol_deg: float = 15.0):
    """Swing-up success per rollout: ``|wrap(th)| < tol_deg`` at every one of the last ``window``
    steps. ``states (..., T, S)`` -> bool ``(...)``; the system needs an ``ANGLE_INDEX``."""
    if not hasattr(system, "ANGLE_INDEX"):
        raise ValueError(f"system {system.NAME} has no pole angle (ANGLE_INDEX)")
    states = jnp.asarray(states)
    if states.ndim < 2 or states.shape[-1] != system.STATE_DIM or states.shape[-2] < window:
        raise ValueError(
            f"states must have shape (..., T >= {window}, {system.STATE_DIM}), got {states.shape}"
        )
    th = states[..., -window:, system.ANGLE_INDEX]
    return jnp.all(jnp.abs(wrap(th)) < jnp.deg2rad(tol_deg), axis=-1)
