"""Torque-limited pendulum, ``th = 0`` upright (docs/protocol.md, "Systems").

State ``[th, thdot]`` (``th`` is not wrapped in the state), action ``[u]``:
``thddot = 3 g / (2 l) sin th + 3 / (m l^2) (u - k thdot)``, RK4 with ``dt = 0.01``,
``|u| <= 2.5`` (clipped before integrating), ``thdot`` clipped to ``±8`` after it.
Observations: joint ``[wrap(th), thdot]``, trig ``[cos th, sin th, thdot]``.
"""

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from hybrid_ppl.data import Box
from hybrid_ppl.envs.base import clip_action, rk4, wrap

NAME = "pendulum"
ENV_ID = "hybrid_ppl/Pendulum-v0"
STATE_DIM = 2
ACT_DIM = 1
OBS_DIMS = {"joint": 2, "trig": 3}
INITS = ("global", "local")
NUM_STEPS = 250
ANGLE_INDEX = 0  # th in the state (upright at 0); also cos th in the trig observation
VELOCITY_INDEX = 1  # thdot in the state


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class Params:
    """Pendulum constants; override with ``dataclasses.replace(Params(), k=0.0)``."""

    g: float = 10.0
    m: float = 1.0
    l: float = 1.0
    k: float = 1e-3  # viscous friction
    max_speed: float = 8.0
    umax: float = 2.5
    dt: float = 0.01
    noise_var: float = 1e-4  # process-noise variance per state coordinate


def dynamics(params: Params, state: jax.Array, action: jax.Array) -> jax.Array:
    """``[thdot, thddot]`` for state ``(2,)`` and action ``(1,)``; no clipping."""
    th, thdot = state[0], state[1]
    p = params
    thddot = 3.0 * p.g / (2.0 * p.l) * jnp.sin(th) + 3.0 / (p.m * p.l**2) * (
        action[0] - p.k * thdot
    )
    return jnp.stack([thdot, thddot])


def step(params: Params, state: jax.Array, action: jax.Array) -> jax.Array:
    """Deterministic ``(2,), (1,) -> (2,)``: clip ``u``, RK4 over ``dt``, clip ``thdot``."""
    u = clip_action(params, action)
    nxt = rk4(lambda x, a: dynamics(params, x, a), state, u, params.dt)
    return nxt.at[1].set(jnp.clip(nxt[1], -params.max_speed, params.max_speed))


def reset(key: jax.Array, params: Params, init: str = "global") -> jax.Array:
    """Initial state ``(2,)``: global ``th ~ U[-pi, pi]``, ``thdot ~ U[-8, 8]``;
    local (hanging down) ``th ~ U[pi - pi/18, pi + pi/18]``, ``thdot = 0``."""
    if init == "global":
        low = jnp.array([-jnp.pi, -params.max_speed])
        high = jnp.array([jnp.pi, params.max_speed])
    elif init == "local":
        low = jnp.array([jnp.pi - jnp.pi / 18.0, 0.0])
        high = jnp.array([jnp.pi + jnp.pi / 18.0, 0.0])
    else:
        raise ValueError(f"init must be one of {list(INITS)}, got {init!r}")
    return jax.random.uniform(key, (STATE_DIM,), minval=low, maxval=high)


def limits(params: Params, observation: str = "joint") -> Box:
    """The observation's box: the angle wrapped into ``[-pi, pi)`` (joint, periodic) or
    ``cos``, ``sin`` in ``[-1, 1]`` (trig), the speed at its clip ``±max_speed``."""
    v = params.max_speed
    if observation == "joint":
        return Box(np.array([-np.pi, -v]), np.array([np.pi, v]), np.array([True, False]))
    if observation == "trig":
        return Box(np.array([-1.0, -1.0, -v]), np.array([1.0, 1.0, v]), np.zeros(3, bool))
    raise ValueError(f"observation must be one of {sorted(OBS_DIMS)}, got {observation!r}")


def observe(state: jax.Array, observation: str = "joint") -> jax.Array:
    """``(..., 2) -> (..., 2)`` joint or ``(..., 3)`` trig."""
    th, thdot = state[..., 0], state[..., 1]
    if observation == "joint":
        return jnp.stack([wrap(th), thdot], axis=-1)
    if observation == "trig":
        return jnp.stack([jnp.cos(th), jnp.sin(th), thdot], axis=-1)
    raise ValueError(f"observation must be one of {sorted(OBS_DIMS)}, got {observation!r}")


def cost(state: jax.Array, action: jax.Array) -> jax.Array:
    """``wrap(th)^2 + 0.1 thdot^2 + 1e-3 u^2`` for ``(..., 2), (..., 1) -> (...)``."""
    return wrap(state[..., 0]) ** 2 + 0.1 * state[..., 1] ** 2 + 1e-3 * action[..., 0] ** 2


def energy(params: Params, state: jax.Array) -> jax.Array:
    """Mechanical energy ``m l^2 thdot^2 / 6 + m g l cos(th) / 2`` of a uniform rod, ``(...)``."""
    p = params
    th, thdot = state[..., 0], state[..., 1]
    return p.m * p.l**2 * thdot**2 / 6.0 + p.m * p.g * p.l * jnp.cos(th) / 2.0


def observation_bounds(observation: str) -> tuple[np.ndarray, np.ndarray]:
    """Box bounds of the observation space (velocities unbounded: process noise)."""
    if observation == "joint":
        return np.array([-np.pi, -np.inf]), np.array([np.pi, np.inf])
    return np.array([-1.0, -1.0, -np.inf]), np.array([1.0, 1.0, np.inf])
