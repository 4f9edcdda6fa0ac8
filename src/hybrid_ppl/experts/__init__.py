"""Expert controllers to distil (optional extra: ``pip install -e ".[experts]"``).

- :mod:`.ilqr`: receding-horizon trajectory optimisation on the true dynamics with crocoddyl's
  box-constrained FDDP, our JAX step and its ``jax.jacfwd`` derivatives as the action model.
- :mod:`.sac`: Soft Actor-Critic (rejax) trained on our JAX dynamics; the trained policies ship as
  package data (``experts/data/``), so using them needs no training.

Importing this package imports neither crocoddyl nor rejax; the submodules do. Every expert
produces demonstrations under the same protocol (:data:`DEMOS`): ``num_rollouts`` noisy rollouts
from the hanging-down reset (``init="local"``, ``th ~ pi ± pi/18``, zero velocities) of
``num_steps`` steps, the expert's action plus ``N(0, (action_noise * umax)^2)`` noise, clipped,
recorded as a :class:`~hybrid_ppl.envs.Dataset` of the joint observation with the raw states.
Success is :func:`hybrid_ppl.envs.base.upright` (``|wrap(th)| < 15 deg`` over the last 100 steps).
"""

from dataclasses import dataclass

EXPERTS = ("ilqr", "sac")
SYSTEMS = ("pendulum", "cartpole")


@dataclass(frozen=True)
class DemoProtocol:
    """How demonstrations are recorded (the same for every expert and system)."""

    num_rollouts: int = 50
    num_steps: int = 750
    init: str = "local"
    action_noise: float = 0.05  # std of the added Gaussian action noise, as a fraction of umax
    seed: int = 0


DEMOS = DemoProtocol()

__all__ = ["DEMOS", "EXPERTS", "SYSTEMS", "DemoProtocol"]
