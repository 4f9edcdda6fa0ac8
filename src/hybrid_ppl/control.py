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
   copies of ``x_0``; a spec's angles are read as in the model (:meth:`RARHMM.ctrl_features`).

Functional core (jittable, vmappable): :attr:`~HybridController.policy` with the carry
:meth:`HybridController.init`, which plugs into :func:`hybrid_ppl.envs.rollout`
(``policy_state=ctrl.init()``, ``policy_args=ctrl.policy_args``). From Python (a gymnasium loop),
:meth:`HybridController.step` ``(carry, x, key) -> (u, carry)`` is the same function compiled
for the lowest per-call latency: what depends on the fit alone (covariance factorisations,
log-probabilities) is computed once when the step is compiled rather than on every call, and the
carry is one buffer (:class:`ControllerState`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import cached_property, partial

import jax
import jax.numpy as jnp
import numpy as np
from jax.extend.core import jaxpr_as_fun
from jax.interpreters.partial_eval import partial_eval_jaxpr_nounits

from .data import is_int
from .fit.result import FitResult
from .model import RARHMM

CHOICES = ("mode", "sample", "average")


@partial(jax.tree_util.register_dataclass, data_fields=["packed"], meta_fields=["layout"])
@dataclass(frozen=True)
class ControllerState:
    """Carry of the controller: one flat vector ``packed (..., S)`` (one buffer is the cheapest
    carry to pass in and out of a jitted call) read through the views ``log_belief (K,)`` (of the
    last step), ``history (W, D)`` (``x_{t-1}, ..., x_{t-W}``, W = max(L, M, 1)),
    ``last_action (U,)``, ``regime ()`` (the one the last action came from) and ``t ()`` (both
    int32, stored exactly as floats). ``layout = (K, W, D, U)``. Build one with :meth:`pack`."""

    packed: jax.Array
    layout: tuple[int, int, int, int] = field(metadata={"static": True})

    @classmethod
    def pack(cls, log_belief, history, last_action, regime, t) -> ControllerState:
        history = jnp.asarray(history)
        (W, D), batch = history.shape[-2:], history.shape[:-2]
        parts = [log_belief, history.reshape(batch + (W * D,)), last_action,
                 jnp.asarray(regime)[..., None], jnp.asarray(t)[..., None]]
        packed = jnp.concatenate([jnp.asarray(p, float) for p in parts], -1)
        return cls(packed, (jnp.shape(log_belief)[-1], W, D, jnp.shape(last_action)[-1]))

    @property
    def log_belief(self) -> jax.Array:
        return self.packed[..., : self.layout[0]]

    @property
    def history(self) -> jax.Array:
        K, W, D, _ = self.layout
        return self.packed[..., K : K + W * D].reshape(self.packed.shape[:-1] + (W, D))

    @property
    def last_action(self) -> jax.Array:
        K, W, D, U = self.layout
        return self.packed[..., K + W * D : K + W * D + U]

    @property
    def regime(self) -> jax.Array:
        return self.packed[..., -2].astype(jnp.int32)

    @property
    def t(self) -> jax.Array:
        return self.packed[..., -1].astype(jnp.int32)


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
        log_T = spec.transitions.log_trans(params, spec.trans_input(hist[0], u_prev, stats))
        pred = jnp.where(first, spec.initial.log_pi0(params),
                         jax.nn.logsumexp(carry.log_belief[:, None] + log_T, axis=0))
        ll_dyn = spec.dynamics.log_lik(params, spec.dyn_features(hist, u_prev),
                                       spec.to_target(x, hist[0]))
        ll = jnp.where(carry.t < L, spec.initial.log_lik(params, x), ll_dyn)
        b = pred + ll
        b = b - jax.nn.logsumexp(b)
        z = jnp.argmax(b) if self.choice != "sample" else jax.random.categorical(key, b)
        G = spec.ctrl_features(x, hist)
        means = spec.controls.mean(params, G)  # (K, U)
        u = jnp.exp(b) @ means if self.choice == "average" else means[z]
        u = jnp.clip(u, -umax, umax)
        if self.actions:  # p(z_t | x_{0:t}, u_{0:t}): the applied action's likelihood too
            b = b + jnp.where(carry.t >= M, spec.controls.log_lik(params, G, u), 0.0)
            b = b - jax.nn.logsumexp(b)
        new_hist = jnp.concatenate([x[None], hist[:-1]])
        return u, ControllerState.pack(b, new_hist, u, z, carry.t + 1)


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
        if not isinstance(self.actions, (bool, np.bool_)):
            raise ValueError(f"actions: expected a bool, got {self.actions!r}")
        if self.umax is not None:
            u = np.asarray(self.umax)  # numbers only: a bool or a string is no bound
            if not (u.dtype.kind in "iuf" and u.shape in ((), (self.fit.spec.act_dim,))
                    and np.all(u > 0) and np.all(np.isfinite(u))):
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
        return ControllerState.pack(jnp.zeros(s.num_states), jnp.zeros((W, s.obs_dim)),
                                    jnp.zeros(s.act_dim), 0, 0)

    @cached_property
    def _step(self):
        """The Python-call step ``(packed, x[, key]) -> (u, packed)``: the policy with the fit's
        arguments folded in (their own work hoisted, see :func:`_hoisted_jit`) and the carry as
        one buffer."""
        policy, carry0 = self.policy, self.init()
        example = (carry0.packed, np.zeros(self.spec.obs_dim))
        if self.choice == "sample":
            example += (jax.random.key(0),)

        def step(args, packed, x, key=None):
            key = jax.random.key(0) if key is None else key  # the choice draws nothing
            carry = ControllerState(packed, carry0.layout)
            u, carry = policy(key, x, carry.t, carry, *args)
            return u, carry.packed

        return _hoisted_jit(step, self.policy_args, *example)

    @cached_property
    def _checks(self):
        """What :meth:`step` compares its inputs with: ``(layout, x shape, zeros (D,))``."""
        D = self.spec.obs_dim
        return self.init().layout, (D,), np.zeros(D)

    def step(self, carry: ControllerState, x, key=None):
        """One control step (jitted): ``x (D,)`` -> ``(u (U,), carry)``. ``key`` is needed for
        ``choice="sample"`` only. For a gymnasium loop::

            carry = ctrl.init()
            for t in range(T):
                u, carry = ctrl.step(carry, obs)
                obs, *_ = env.step(np.asarray(u))

        The same function as :attr:`policy` (and :meth:`trace`), compiled for the lowest
        per-call latency (benchmarks/README.md, "Hybrid controller step latency").
        """
        layout, shape, zeros = self._checks
        if type(carry) is not ControllerState or carry.layout != layout:
            raise ValueError(f"carry: expected a ControllerState of this controller "
                             f"(ctrl.init() or ctrl.step's), got {type(carry).__name__}")
        x = np.asarray(x, np.float64)  # no copy when it is one already
        # x . 0 is NaN exactly when x has a NaN or an infinite entry (and never overflows)
        if x.shape != shape or not math.isfinite(x.dot(zeros)):
            raise ValueError(f"x: expected a finite ({self.spec.obs_dim},) observation, "
                             f"got shape {x.shape}")
        if self.choice == "sample":
            if key is None:
                raise ValueError("key: choice='sample' needs a jax random key")
            if not (isinstance(key, jax.Array)
                    and jax.dtypes.issubdtype(key.dtype, jax.dtypes.prng_key)):
                try:  # a legacy uint32 key (jax.random.PRNGKey): the same draws once wrapped
                    key = jax.random.wrap_key_data(jnp.asarray(key, jnp.uint32))
                except (TypeError, ValueError) as e:
                    raise ValueError(f"key: expected a jax random key, got {key!r}") from e
            if key.shape != ():
                raise ValueError(f"key: expected one jax random key, got shape {key.shape}")
            u, packed = self._step(carry.packed, x, key)
        else:
            u, packed = self._step(carry.packed, x)
        return u, ControllerState(packed, layout)

    def trace(self, obs, seed: int = 0):
        """Replay the controller over recorded observations ``obs (N, T, D)``: ``(act (N, T, U),
        regimes (N, T), belief (N, T, K))``. With ``choice="mode"`` it reproduces the actions of
        its own closed-loop rollouts exactly."""
        obs = np.asarray(obs, float)
        if obs.ndim != 3 or obs.shape[-1] != self.spec.obs_dim or not np.all(np.isfinite(obs)):
            raise ValueError(f"obs: expected finite (N, T, {self.spec.obs_dim}), got {obs.shape}")
        if not is_int(seed, 0):
            raise ValueError(f"seed: expected an integer >= 0, got {seed!r}")
        keys = jax.random.split(jax.random.key(seed), obs.shape[0])
        act, z, b = _trace(self.policy, keys, jnp.asarray(obs), self.init(), *self.policy_args)
        return np.asarray(act), np.asarray(z), np.exp(np.asarray(b))

    def belief(self, carry: ControllerState) -> np.ndarray:
        """The regime belief ``(K,)`` after the last step (``actions=True``: including that
        step's action)."""
        return np.exp(np.asarray(carry.packed)[..., : carry.layout[0]])


def _hoisted_jit(fn, consts, *example):
    """``jax.jit(functools.partial(fn, consts))`` for calls from Python, with every operation of
    ``fn`` that depends on ``consts`` alone evaluated once, here, instead of on every call.

    With the fit's parameters baked into a jitted step, XLA does not constant-fold what depends
    on them alone: the covariances' Cholesky factorisations and triangular solves (LAPACK calls)
    of the initial-state and dynamics likelihoods ran on every call, more than half of a step's
    latency from Python. A compiled scan hoists them out of its loop; this does the same for a
    single call, by partial evaluation of ``fn``'s jaxpr with ``consts`` known: the known part is
    run once (jitted, as in the scan), its results become constants of the compiled rest.
    ``example``: arguments with the shapes and dtypes of the calls.
    """
    c_leaves, c_tree = jax.tree.flatten(consts)
    a_leaves, a_tree = jax.tree.flatten(example)
    n = len(c_leaves)
    out_tree = None

    def flat(*leaves):
        nonlocal out_tree
        out = fn(jax.tree.unflatten(c_tree, leaves[:n]), *jax.tree.unflatten(a_tree, leaves[n:]))
        out_leaves, out_tree = jax.tree.flatten(out)
        return out_leaves

    closed = jax.make_jaxpr(flat)(*c_leaves, *a_leaves)
    known, rest, _, _ = partial_eval_jaxpr_nounits(closed, [False] * n + [True] * len(a_leaves),
                                                   instantiate=True)
    residuals = jax.jit(jaxpr_as_fun(known))(*c_leaves)  # instantiate=True: residuals only
    rest = jaxpr_as_fun(rest)

    @jax.jit
    def hoisted(*args):
        return jax.tree.unflatten(out_tree, rest(*residuals, *jax.tree.leaves(args)))

    return hoisted


@partial(jax.jit, static_argnums=0)
def _trace(policy, keys, obs, carry0, params, stats, umax):
    def one(key, xs):
        def body(carry, x):
            k = jax.random.fold_in(key, carry.t)
            u, carry = policy(k, x, carry.t, carry, params, stats, umax)
            return carry, (u, carry.regime, carry.log_belief)

        return jax.lax.scan(body, carry0, xs)[1]

    return jax.vmap(one)(keys, obs)
