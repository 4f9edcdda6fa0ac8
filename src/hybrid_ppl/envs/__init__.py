"""Bouncing ball, pendulum and cart-pole (docs/protocol.md, "Systems") as pure JAX + gymnasium.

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

Gymnasium ids ``hybrid_ppl/BouncingBall-v0``, ``hybrid_ppl/Pendulum-v0``,
``hybrid_ppl/CartPole-v0``, registered by :func:`register` (or by importing :mod:`.gym_env`, e.g.
``from hybrid_ppl.envs import JaxEnv``, or by gymnasium's module prefix
``gymnasium.make("hybrid_ppl.envs.gym_env:hybrid_ppl/Pendulum-v0")``)::

    import gymnasium, hybrid_ppl
    hybrid_ppl.envs.register()
    env = gymnasium.make("hybrid_ppl/Pendulum-v0", observation="trig")

``import hybrid_ppl`` neither imports gymnasium nor touches its registry, and gymnasium >= 1.0
has no plugin entry points, so the ids exist once one of these ran. Keyword options
``observation=`` (``"joint"``/``"trig"``), ``init=`` (``"global"``/``"local"``, the
hanging-down reset ``th ~ U[pi ± pi/18]`` with zero velocities), ``params=``; per episode
``env.reset(options={"init": "local"})`` or ``{"state": x0}``. Default ``max_episode_steps``
is the protocol's rollout length (150 ball, 250 others); pass ``max_episode_steps=`` to change.
"""

from hybrid_ppl.data import Box
from hybrid_ppl.envs import ball, base, cartpole, collect, pendulum
from hybrid_ppl.envs.collect import Dataset, open_loop, random_rollouts, rollout, simulate, splits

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


def limits(env, observation: str = "joint", params=None) -> Box:
    """``Box(low (D,), high (D,), periodic (D,))``: the system's state limits in an observation
    space, the box its deterministic ``step`` never leaves (the process noise, added after it,
    can take an observation a few noise sds past it), with the joint angles periodic (wrapped
    into ``[-pi, pi)``, as the observation is); ``params``: the system's, default ``Params()``.
    For forecasts that respect them: ``fit.forecast(..., bounds=hp.envs.limits("pendulum",
    "trig"))``."""
    system = get_system(env)
    return system.limits(base.check_params(system, params), observation)


def register() -> list[str]:
    """Register the gymnasium ids (idempotent: ids already registered are left as they are);
    returns them. Imports gymnasium."""
    import gymnasium

    for system in SYSTEMS.values():
        if system.ENV_ID not in gymnasium.registry:
            gymnasium.register(
                id=system.ENV_ID,
                entry_point="hybrid_ppl.envs.gym_env:JaxEnv",
                kwargs={"system": system.NAME},
                max_episode_steps=system.NUM_STEPS,
            )
    return [system.ENV_ID for system in SYSTEMS.values()]


def __getattr__(name):
    """``JaxEnv`` on first use: it is a gymnasium class, and importing this package does not
    import gymnasium."""
    if name == "JaxEnv":
        from hybrid_ppl.envs.gym_env import JaxEnv

        return JaxEnv
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = [
    "SYSTEMS",
    "Dataset",
    "JaxEnv",
    "ball",
    "base",
    "cartpole",
    "collect",
    "get_system",
    "limits",
    "open_loop",
    "pendulum",
    "random_rollouts",
    "register",
    "rollout",
    "simulate",
    "splits",
]
