"""A fitted closed-loop rAR-HMM used as a policy: the hybrid controller.

At every control step t, with the new observation ``x_t``:

1. belief ``b_t = p(z_t | x_{0:t}, u_{0:t-1})`` by ONE online filter update (never re-filtering
   the history) with the learned initial state (t < L), transitions (driven by the standardised
   ``[x_{t-1}, u_{t-1}]``) and dynamics. By default the controllers' likelihood of the past
   actions is left out (``actions=False``): those actions are the controller's own choices, and
   counting them confirms the regimes it picked (measured: lower swing-up success).
   ``actions=True`` is the model's exact filter, equal to :meth:`FitResult.filter` on the
   rollout.
2. regime ``z_t = argmax b_t`` (``choice="mode"``, the paper's rule) or ``z_t ~ b_t``
   (``choice="sample"``);
3. action ``u_t = K_{z_t} [phi(x_t), x_{t-1}, ..., x_{t-M}, 1]`` (the regime's mean action), or
   the belief-weighted mean over regimes ``sum_k b_t[k] K_k [...]`` (``choice="average"``, what
   the authors' code deploys), clipped to ``±umax``. Steps t < M see the missing history as
   copies of ``x_0``.

Functional core (jittable, vmappable): :meth:`HybridController.init` -> carry,
:meth:`HybridController.step` ``(carry, x, key) -> (u, carry)``; :attr:`~HybridController.policy`
plugs into :func:`hybrid_ppl.envs.rollout` (``policy_state=ctrl.init()``,
``policy_args=ctrl.policy_args``).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property, partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .fit.result import FitResult
from .model import RARHMM

CHOICES = ("mode", "sample", "average")


class ControllerState(NamedTuple):
    """Carry of the controller: ``log_belief (K,)`` (of the last step), ``history (W, D)``
    (``x_{t-1}, ..., x_{t-W}``, W = max(L, M, 1)), ``last_action (U,)``, ``regime ()`` (the one
    the last action came from), ``t ()`` int32."""

    log_belief: jax.Array
    history: jax.Array
    last_action: jax.Array
    regime: jax.Array
    t: jax.Array


@dataclass(frozen=True)
class HybridPolicy:
    """The pure step function, hashable by its fields so one compiled rollout serves every
    fit of a spec. ``policy(key, x, t, carry, params, stats, umax) -> (u, carry)``."""

    spec: RARHMM
    choice: str = "mode"
    actions: bool = False

    def __call__(self, key, x, t, carry: ControllerState, params, stats, umax):
        spec = self.spec
        L, M = spec.dynamics.lags, spec.controls.lags
        first = carry.t == 0
        hist = jnp.where(first, jnp.broadcast_to(x, carry.history.shape), carry.history)
        u_prev = carry.last_action
        log_T = spec.transitions.log_trans(params, stats(jnp.concatenate([hist[0], u_prev])))
        pred = jnp.where(first, spec.initial.log_pi0(params),
                         jax.nn.logsumexp(carry.log_belief[:, None] + log_T, axis=0))
        ll_dyn = spec.dynamics.log_lik(params, spec.dynamics.features(hist[:L], u_prev), x)
        ll = jnp.where(carry.t < L, spec.initial.log_lik(params, x), ll_dyn)
        b = pred + ll
        b = b - jax.nn.logsumexp(b)
        z = jnp.argmax(b) if self.choice != "sample" else jax.random.categorical(key, b)
        G = spec.controls.features(x, hist[:M])
        means = spec.controls.mean(params, G)  # (K, U)
        u = jnp.exp(b) @ means if self.choice == "average" else means[z]
        u = jnp.clip(u, -umax, umax)
        if self.actions:  # p(z_t | x_{0:t}, u_{0:t}): the applied action's likelihood too
            b = b + jnp.where(carry.t >= M, spec.controls.log_lik(params, G, u), 0.0)
            b = b - jax.nn.logsumexp(b)
        new_hist = jnp.concatenate([x[None], hist[:-1]])
        return u, ControllerState(b, new_hist, u, z.astype(jnp.int32), carry.t + 1)


@dataclass(frozen=True)
class HybridController:
    """Policy from a closed-loop fit (``spec.controls`` set).

    Args:
        fit: the :class:`~hybrid_ppl.FitResult` of a closed-loop rAR-HMM.
        choice: "mode" (most likely regime), "sample" (a regime drawn from the belief) or
            "average" (the belief-weighted mean action; ``regime`` is then the argmax).
        umax: action bound (scalar or ``(U,)``); ``None``: no clipping.
        actions: also condition the belief on the applied actions (see the module docstring).
    """

    fit: FitResult
    choice: str = "mode"
    umax: float | None = None
    actions: bool = False

    def __post_init__(self):
        if not isinstance(self.fit, FitResult):
            raise ValueError(f"fit: expected a FitResult, got {type(self.fit).__name__}")
        if self.fit.spec.controls is None:
            raise ValueError("fit: the model has no controls; fit a closed-loop rAR-HMM "
                             "(RARHMM(..., controls=LinearFeedback(...)))")
        if self.choice not in CHOICES:
            raise ValueError(f"choice: expected one of {CHOICES}, got {self.choice!r}")
        if self.umax is not None:
            u = np.asarray(self.umax, float)
            if not (u.shape in ((), (self.fit.spec.act_dim,)) and np.all(u > 0)
                    and np.all(np.isfinite(u))):
                raise ValueError(f"umax: expected a positive scalar or ({self.fit.spec.act_dim},)"
                                 f" array, got {self.umax!r}")

    @property
    def spec(self) -> RARHMM:
        return self.fit.spec

    @property
    def policy(self) -> HybridPolicy:
        return HybridPolicy(self.spec, self.choice, self.actions)

    @property
    def policy_args(self) -> tuple:
        """``(params, stats, umax)``: traced arguments of :attr:`policy`."""
        umax = jnp.inf if self.umax is None else jnp.asarray(self.umax, float)
        return (self.fit.params, self.fit.input_stats, jnp.broadcast_to(umax, (self.spec.act_dim,)))

    def init(self) -> ControllerState:
        """The carry before the first step."""
        s = self.spec
        W = max(s.dynamics.lags, s.controls.lags, 1)
        zero = jnp.zeros((), jnp.int32)
        return ControllerState(jnp.zeros(s.num_states), jnp.zeros((W, s.obs_dim)),
                               jnp.zeros(s.act_dim), zero, zero)

    @cached_property
    def _compiled(self):
        """One jitted step with the parameters baked in: only ``(carry, x, key)`` cross the
        dispatch boundary (the lowest per-call latency from Python)."""
        args = self.policy_args
        return jax.jit(lambda carry, x, key: self.policy(key, x, carry.t, carry, *args))

    def step(self, carry: ControllerState, x, key=None):
        """One control step (jitted): ``x (D,)`` -> ``(u (U,), carry)``. ``key`` is needed for
        ``choice="sample"`` only. For a gymnasium loop::

            carry = ctrl.init()
            for t in range(T):
                u, carry = ctrl.step(carry, obs)
                obs, *_ = env.step(np.asarray(u))
        """
        x = np.asarray(x, float)
        if x.shape != (self.spec.obs_dim,) or not np.all(np.isfinite(x)):
            raise ValueError(f"x: expected a finite ({self.spec.obs_dim},) observation, "
                             f"got shape {x.shape}")
        if key is None:
            if self.choice == "sample":
                raise ValueError("key: choice='sample' needs a jax random key")
            key = _KEY
        return self._compiled(carry, x, key)

    def trace(self, obs, seed: int = 0):
        """Replay the controller over recorded observations ``obs (N, T, D)``: ``(act (N, T, U),
        regimes (N, T), belief (N, T, K))``. With ``choice="mode"`` it reproduces the actions of
        its own closed-loop rollouts exactly."""
        obs = np.asarray(obs, float)
        if obs.ndim != 3 or obs.shape[-1] != self.spec.obs_dim or not np.all(np.isfinite(obs)):
            raise ValueError(f"obs: expected finite (N, T, {self.spec.obs_dim}), got {obs.shape}")
        keys = jax.random.split(jax.random.key(seed), obs.shape[0])
        act, z, b = _trace(self.policy, keys, jnp.asarray(obs), self.init(), *self.policy_args)
        return np.asarray(act), np.asarray(z), np.exp(np.asarray(b))

    def belief(self, carry: ControllerState) -> np.ndarray:
        """The regime belief ``(K,)`` after the last step (``actions=True``: including that
        step's action)."""
        return np.exp(np.asarray(carry.log_belief))


_KEY = jax.random.key(0)


@partial(jax.jit, static_argnums=0)
def _trace(policy, keys, obs, carry0, params, stats, umax):
    def one(key, xs):
        def body(carry, x):
            k = jax.random.fold_in(key, carry.t)
            u, carry = policy(k, x, carry.t, carry, params, stats, umax)
            return carry, (u, carry.regime, carry.log_belief)

        return jax.lax.scan(body, carry0, xs)[1]

    return jax.vmap(one)(keys, obs)
