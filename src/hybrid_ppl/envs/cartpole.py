"""Cart-pole with a continuous force input, ``th = 0`` upright (docs/protocol.md, "Systems").

State ``[x, th, xdot, thdot]``, action ``[u]`` (force on the cart), no friction:
``thddot = [g sin th + cos th (-u - mp l thdot^2 sin th) / mt] / [l (4/3 - mp cos^2 th / mt)]``,
``xddot = [u + mp l (thdot^2 sin th - thddot cos th)] / mt`` with ``mt = mc + mp`` and ``l`` the
pole's half-length. RK4 with ``dt = 0.01``, ``|u| <= 5`` (clipped), state clipped to
``[±5, ∞, ±5, ±10]`` after each step.
Observations: joint ``[x, wrap(th), xdot, thdot]``, trig ``[x, cos th, sin th, xdot, thdot]``.
"""

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from hybrid_ppl.data import Box
from hybrid_ppl.envs.base import clip_action, rk4, wrap

NAME = "cartpole"
ENV_ID = "hybrid_ppl/CartPole-v0"
STATE_DIM = 4
ACT_DIM = 1
OBS_DIMS = {"joint": 4, "trig": 5}
INITS = ("global", "local")
NUM_STEPS = 250
ANGLE_INDEX = 1  # th in the state (upright at 0); also cos th in the trig observation
VELOCITY_INDEX = 3  # thdot in the state
COST_WEIGHTS = (1.0, 2.0, 0.1, 0.1)  # on [x, wrap(th), xdot, thdot] squared
ACTION_WEIGHT = 1e-2


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class Params:
    """Cart-pole constants; override with ``dataclasses.replace(Params(), ...)``."""

    g: float = 9.81
    mc: float = 0.37  # cart mass
    mp: float = 0.127  # pole mass
    l: float = 0.3365  # pole half-length
    x_max: float = 5.0
    xdot_max: float = 5.0
    thdot_max: float = 10.0
    umax: float = 5.0
    dt: float = 0.01
    noise_var: float = 1e-4  # process-noise variance per state coordinate


def dynamics(params: Params, state: jax.Array, action: jax.Array) -> jax.Array:
    """``[xdot, thdot, xddot, thddot]`` for state ``(4,)`` and action ``(1,)``; no clipping."""
    p = params
    _, th, xdot, thdot = state[0], state[1], state[2], state[3]
    u = action[0]
    mt = p.mc + p.mp
    sin, cos = jnp.sin(th), jnp.cos(th)
    thddot = (p.g * sin + cos * (-u - p.mp * p.l * thdot**2 * sin) / mt) / (
        p.l * (4.0 / 3.0 - p.mp * cos**2 / mt)
    )
    xddot = (u + p.mp * p.l * (thdot**2 * sin - thddot * cos)) / mt
    return jnp.stack([xdot, thdot, xddot, thddot])


def step(params: Params, state: jax.Array, action: jax.Array) -> jax.Array:
    """Deterministic ``(4,), (1,) -> (4,)``: clip ``u``, RK4 over ``dt``, clip the state."""
    p = params
    u = clip_action(p, action)
    nxt = rk4(lambda x, a: dynamics(p, x, a), state, u, p.dt)
    bound = jnp.stack([p.x_max, jnp.inf, p.xdot_max, p.thdot_max])
    return jnp.clip(nxt, -bound, bound)


def reset(key: jax.Array, params: Params, init: str = "global") -> jax.Array:
    """Initial state ``(4,)``: global ``x ~ U[±0.1]``, ``th ~ U[±pi]``, ``xdot ~ U[±5]``,
    ``thdot ~ U[±10]``; local (hanging down) ``x ~ U[±0.1]``, ``th ~ U[pi ± pi/18]``, zero
    velocities."""
    if init == "global":
        high = jnp.stack([0.1, jnp.pi, params.xdot_max, params.thdot_max])
        low = -high
    elif init == "local":
        low = jnp.array([-0.1, jnp.pi - jnp.pi / 18.0, 0.0, 0.0])
        high = jnp.array([0.1, jnp.pi + jnp.pi / 18.0, 0.0, 0.0])
    else:
        raise ValueError(f"init must be one of {list(INITS)}, got {init!r}")
    return jax.random.uniform(key, (STATE_DIM,), minval=low, maxval=high)


def limits(params: Params, observation: str = "joint") -> Box:
    """The observation's box: the state clip ``±x_max``, ``±xdot_max``, ``±thdot_max``, the
    angle wrapped into ``[-pi, pi)`` (joint, periodic) or ``cos``, ``sin`` in ``[-1, 1]``."""
    p = params
    if observation == "joint":
        high = np.array([p.x_max, np.pi, p.xdot_max, p.thdot_max])
        periodic = np.array([False, True, False, False])
    elif observation == "trig":
        high = np.array([p.x_max, 1.0, 1.0, p.xdot_max, p.thdot_max])
        periodic = np.zeros(5, bool)
    else:
        raise ValueError(f"observation must be one of {sorted(OBS_DIMS)}, got {observation!r}")
    return Box(-high, high, periodic)


def observe(state: jax.Array, observation: str = "joint") -> jax.Array:
    """``(..., 4) -> (..., 4)`` joint or ``(..., 5)`` trig."""
    x, th, xdot, thdot = (state[..., i] for i in range(4))
    if observation == "joint":
        return jnp.stack([x, wrap(th), xdot, thdot], axis=-1)
    if observation == "trig":
        return jnp.stack([x, jnp.cos(th), jnp.sin(th), xdot, thdot], axis=-1)
    raise ValueError(f"observation must be one of {sorted(OBS_DIMS)}, got {observation!r}")


def cost(state: jax.Array, action: jax.Array) -> jax.Array:
    """``x^2 + 2 wrap(th)^2 + 0.1 xdot^2 + 0.1 thdot^2 + 1e-2 u^2``, shapes
    ``(..., 4), (..., 1) -> (...)``."""
    err = jnp.stack(
        [state[..., 0], wrap(state[..., 1]), state[..., 2], state[..., 3]], axis=-1
    )
    quadratic = jnp.sum(jnp.asarray(COST_WEIGHTS) * err**2, axis=-1)
    return quadratic + ACTION_WEIGHT * action[..., 0] ** 2


def energy(params: Params, state: jax.Array) -> jax.Array:
    """Energy of cart + uniform pole (centre of mass at height ``l cos th``), ``(...)``."""
    p = params
    th, xdot, thdot = state[..., 1], state[..., 2], state[..., 3]
    kinetic = (
        0.5 * (p.mc + p.mp) * xdot**2
        + p.mp * p.l * jnp.cos(th) * xdot * thdot
        + 2.0 / 3.0 * p.mp * p.l**2 * thdot**2
    )
    return kinetic + p.mp * p.g * p.l * jnp.cos(th)


def observation_bounds(observation: str) -> tuple[np.ndarray, np.ndarray]:
    """Box bounds of the observation space (clipped coordinates unbounded: process noise)."""
    if observation == "joint":
        inf = np.inf
        return np.array([-inf, -np.pi, -inf, -inf]), np.array([inf, np.pi, inf, inf])
    return (
        np.array([-np.inf, -1.0, -1.0, -np.inf, -np.inf]),
        np.array([np.inf, 1.0, 1.0, np.inf, np.inf]),
    )
