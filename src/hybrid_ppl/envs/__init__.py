"""Bouncing ball, pendulum and cart-pole (PROTOCOL.md section 1) as pure JAX + gymnasium.

One source of truth: each system module (:mod:`.ball`, :mod:`.pendulum`, :mod:`.cartpole`)
holds the physics as pure functions of a frozen ``Params`` pytree::

    step(params, state, action) -> next_state     # deterministic, jit/vmap/jacfwd-able
    reset(key, params, init="global"|"local") -> state
    observe(state, observation="joint"|"trig") -> obs     # any leading axes
    cost(state, action) -> scalar                          # the experts' cost
    energy(params, state)                                  # for checks

:func:`base.noisy_step` adds the process noise ``N(0, noise_var I)`` (``noise_var`` a variance).
:class:`JaxEnv` (gymnasium) calls these jitted functions; :mod:`.collect` vmaps and scans them:
``random_rollouts``, ``rollout``, ``open_loop`` -> :class:`Dataset` (``.save`` / ``.load``),
``splits`` for the 24 training subsets.

Gymnasium ids (registered on ``import hybrid_ppl``): ``hybrid_ppl/BouncingBall-v0``,
``hybrid_ppl/Pendulum-v0``, ``hybrid_ppl/CartPole-v0``; keyword options ``observation=``
(``"joint"``/``"trig"``), ``init=`` (``"global"``/``"local"``, the hanging-down reset
``th ~ U[pi ± pi/18]`` with zero velocities), ``params=``; per episode
``env.reset(options={"init": "local"})`` or ``{"state": x0}``. Default ``max_episode_steps``
is the protocol's rollout length (150 ball, 250 others); pass ``max_episode_steps=`` to change.
"""

import gymnasium

from hybrid_ppl.envs import ball, base, cartpole, collect, pendulum
from hybrid_ppl.envs.collect import Dataset, open_loop, random_rollouts, rollout, simulate, splits
from hybrid_ppl.envs.gym_env import JaxEnv

SYSTEMS = {m.NAME: m for m in (ball, pendulum, cartpole)}


def get_system(env):
    """The system module for a name (``"ball"``, ``"pendulum"``, ``"cartpole"``), a gymnasium id
    or a module (returned as is)."""
    if isinstance(env, str):
        for system in SYSTEMS.values():
            if env in (system.NAME, system.ENV_ID):
                return system
        ids = [s.ENV_ID for s in SYSTEMS.values()]
        raise ValueError(f"env must be one of {list(SYSTEMS)} or {ids}, got {env!r}")
    if env in SYSTEMS.values():
        return env
    raise ValueError(f"env must be a system name, gymnasium id or module, got {env!r}")


for _system in SYSTEMS.values():
    if _system.ENV_ID not in gymnasium.registry:
        gymnasium.register(
            id=_system.ENV_ID,
            entry_point="hybrid_ppl.envs.gym_env:JaxEnv",
            kwargs={"system": _system.NAME},
            max_episode_steps=_system.NUM_STEPS,
        )

__all__ = [
    "SYSTEMS",
    "Dataset",
    "JaxEnv",
    "ball",
    "base",
    "cartpole",
    "collect",
    "get_system",
    "open_loop",
    "pendulum",
    "random_rollouts",
    "rollout",
    "simulate",
    "splits",
]
