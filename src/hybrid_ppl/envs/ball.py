"""Bouncing ball (docs/protocol.md, "Systems").

State ``[h, hdot]``, ``hddot = -g + u``, RK4 with ``dt = 0.05``; after a step that ends with
``h <= 0`` and ``hdot < 0``: ``h = 0``, ``hdot = -0.8 hdot``. The ball is unactuated: the action
is one zero input (``U = 1``, ``umax = 0``, so any action is clipped to 0 and random exploration
records zeros). Observation ``[h, hdot]`` (only the ``"joint"`` space exists for the ball).
The cost is zero (no control task).
"""

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from hybrid_ppl.data import Box
from hybrid_ppl.envs.base import clip_action, rk4

NAME = "ball"
ENV_ID = "hybrid_ppl/BouncingBall-v0"
STATE_DIM = 2
ACT_DIM = 1
OBS_DIMS = {"joint": 2}
INITS = ("global",)
NUM_STEPS = 150


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class Params:
    """Bouncing-ball constants; override with ``dataclasses.replace(Params(), ...)``."""

    g: float = 9.81
    restitution: float = 0.8
    umax: float = 0.0  # unactuated; a positive value turns u into an added acceleration
    dt: float = 0.05
    noise_var: float = 1e-16  # process-noise variance per state coordinate


def dynamics(params: Params, state: jax.Array, action: jax.Array) -> jax.Array:
    """``[hdot, -g + u]`` for state ``(2,)`` and action ``(1,)``."""
    return jnp.stack([state[1], -params.g + action[0]])


def step(params: Params, state: jax.Array, action: jax.Array) -> jax.Array:
    """Deterministic ``(2,), (1,) -> (2,)``: RK4 over ``dt``, then the bounce rule."""
    u = clip_action(params, action)
    nxt = rk4(lambda x, a: dynamics(params, x, a), state, u, params.dt)
    h, hdot = nxt[0], nxt[1]
    bounce = (h <= 0.0) & (hdot < 0.0)
    return jnp.stack(
        [jnp.where(bounce, 0.0, h), jnp.where(bounce, -params.restitution * hdot, hdot)]
    )


def reset(key: jax.Array, params: Params, init: str = "global") -> jax.Array:
    """Initial state ``(2,)``: ``h ~ U[8, 10]``, ``hdot ~ U[1, 2]``."""
    if init != "global":
        raise ValueError(f"init must be one of {list(INITS)}, got {init!r}")
    return jax.random.uniform(key, (STATE_DIM,), minval=jnp.array([8.0, 1.0]),
                              maxval=jnp.array([10.0, 2.0]))


def limits(params: Params, observation: str = "joint") -> Box:
    """The observation's box: none (the ball's states are not clipped)."""
    if observation != "joint":
        raise ValueError(f"observation must be one of {sorted(OBS_DIMS)}, got {observation!r}")
    return Box(np.full(2, -np.inf), np.full(2, np.inf), np.zeros(2, bool))


def observe(state: jax.Array, observation: str = "joint") -> jax.Array:
    """``(..., 2) -> (..., 2)``: the state itself."""
    if observation != "joint":
        raise ValueError(f"observation must be one of {sorted(OBS_DIMS)}, got {observation!r}")
    return jnp.asarray(state)


def cost(state: jax.Array, action: jax.Array) -> jax.Array:
    """Zero, ``(..., 2), (..., 1) -> (...)``."""
    return jnp.zeros(jnp.shape(state)[:-1])


def energy(params: Params, state: jax.Array) -> jax.Array:
    """Energy per unit mass ``hdot^2 / 2 + g h``, ``(...)``."""
    return 0.5 * state[..., 1] ** 2 + params.g * state[..., 0]


def observation_bounds(observation: str) -> tuple[np.ndarray, np.ndarray]:
    """Box bounds (unbounded: process noise may take ``h`` a hair below 0)."""
    return np.full(2, -np.inf), np.full(2, np.inf)
