"""The rAR-HMM as a declarative spec that produces a plain NumPyro model.

Time-indexing convention (the one place it is defined). A sequence is ``x_0..x_{T-1}`` with
actions ``u_0..u_{T-1}``; ``u_t`` is applied at step t and drives ``t -> t+1``. With L dynamics
lags and M control lags:

    z_0 ~ Cat(pi)
    z_t | z_{t-1}, x_{t-1}, u_{t-1}  ~  Cat(softmax_j logits_{z_{t-1}, j}(x_{t-1}, u_{t-1}))  t >= 1
    x_t | z_t ~ N(mu_{z_t}, Omega_{z_t})                                            t < L
    x_t | z_t, x_{t-1..t-L}, u_{t-1} ~ N(W_{z_t} [x_{t-1}, ..., x_{t-L}, u_{t-1}, 1], Lambda_{z_t})
    u_t | z_t, x_t, x_{t-1..t-M} ~ N(K_{z_t} [phi(x_t), x_{t-1}, ..., x_{t-M}, 1], Sigma_{z_t})
                                                            t >= M, closed loop only

so the paper's ``x_{t+1} = A_{z_{t+1}} x_t + B_{z_{t+1}} u_t + c`` with ``p(z_{t+1} | z_t, x_t,
u_t)`` is the same model indexed by the target step.

These equations are written once, as one step of the generative process (:meth:`RARHMM.step`
for ``z_t`` and ``x_t``, :meth:`RARHMM.action` for a closed loop's ``u_t``), which the ancestral
sampler (:meth:`~hybrid_ppl.fit.FitResult.sample`), the forecast rollouts
(:mod:`hybrid_ppl.forecast`) and the generative branch of :meth:`RARHMM.model` all call. The
likelihood evaluates the same densities on whole sequences at once (:meth:`RARHMM.design` and
:meth:`RARHMM.potentials`); ``tests/test_generative.py`` pins the two against each other.

:meth:`RARHMM.model` with data: the discrete chain is marginalised by the scan forward filter
and added with ``numpyro.factor("trajectory")`` (one term per sequence). Without data
(``obs=None``) it samples ``z``, ``x`` (and ``u``) step by step, so
``numpyro.infer.Predictive`` draws prior and posterior predictive sequences.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import numpyro
import numpyro.distributions as dist
from numpyro.contrib.control_flow import scan
from numpyro.distributions import MaskedDistribution
from numpyro.infer.util import log_density

from . import inference
from .components import AutoRegressive, InitialState, Neural, Stationary
from .components.base import (
    ControlsComponent,
    DynamicsComponent,
    InitialStateComponent,
    TransitionsComponent,
    TransitionStats,
    check_roles,
)
from .components.regression import PooledFit, pooled_fit
from .data import Batch, Box, Standardization, as_batch, is_int, standardization


class Design(NamedTuple):
    """Everything the likelihood needs that does not depend on parameters (computed once).

    ``obs (N,T,D)``, ``act (N,T,U)``, ``lengths (N,)``, ``init_mask``/``dyn_mask``/``ctrl_mask``
    ``(N,T)``, ``dyn_X (N,T,F)`` the dynamics' features of every step
    (:meth:`RARHMM.dyn_features` of its lags; zero for t < L), ``dyn_y (N,T,D)`` their targets
    (``obs``, the angle columns' increments: :meth:`RARHMM.targets`), ``trans_in (N,T-1,P+U)``
    (the *standardised* ``[x_t, u_t]`` that drive ``t -> t+1``, angles on the circle:
    :meth:`RARHMM.trans_input`), ``ctrl_X (N,T,G)`` the
    controls' features (:meth:`RARHMM.ctrl_features`; zero for t < M), ``input_stats`` the
    :class:`~hybrid_ppl.data.Standardization` used for ``trans_in`` (rollouts standardise their
    own inputs with it) and ``pooled`` (ONE linear fit of the dynamics pooled over the data,
    :class:`~hybrid_ppl.components.regression.PooledFit`: the statistics a relative dynamics
    prior is scaled by and shrunk to).
    All of it is data: a Design is a traced argument of compiled programs.
    """

    obs: jax.Array
    act: jax.Array
    lengths: jax.Array
    init_mask: jax.Array
    dyn_mask: jax.Array
    dyn_X: jax.Array
    dyn_y: jax.Array
    trans_in: jax.Array
    ctrl_mask: jax.Array
    ctrl_X: jax.Array
    input_stats: Standardization
    pooled: PooledFit


class Step(NamedTuple):
    """The distributions of one step t of the generative process (:meth:`RARHMM.step`).

    ``log_trans (..., K, K)``: row i is ``log p(z_t = . | z_{t-1} = i, x_{t-1}, u_{t-1})``; at
    t = 0 every row is ``log p(z_0)``. ``mean (..., K, D)``, ``cov (K, D, D)``: the location and
    scale of ``x_t | z_t = k`` -- the initial Gaussian ``N(mean[k], cov[k])`` for t < L, the
    dynamics' noise law after (``N(mean[k], cov[k])`` for Gaussian dynamics);
    :meth:`RARHMM.emission` gives the distribution.
    """

    log_trans: jax.Array
    mean: jax.Array
    cov: jax.Array


@dataclass(frozen=True)
class RARHMM:
    """Recurrent auto-regressive HMM (open loop, or closed loop when ``controls`` is given).

    Args:
        num_states: K >= 1.
        obs_dim: D >= 1.
        act_dim: U >= 0 (exogenous inputs; endogenous when ``controls`` is set).
        transitions: :class:`~hybrid_ppl.components.Stationary` (AR-HMM) or
            :class:`~hybrid_ppl.components.Recurrent` (default: neural, one hidden layer of 24).
        dynamics: :class:`~hybrid_ppl.components.AutoRegressive`.
        initial: :class:`~hybrid_ppl.components.InitialState`.
        controls: ``None`` (open loop) or :class:`~hybrid_ppl.components.LinearFeedback`.
        angles: the observed columns that are angles wrapped into ``[-pi, pi)`` (as
            :mod:`hybrid_ppl.envs` observes a joint angle). The model then sees each angle on
            the circle and regresses its increment taken the short way round: the dynamics'
            features read ``x_{t-1}``'s angle as its cosine and sine and each older lag's as
            the cosine and sine of its offset from ``x_{t-1}``'s (:meth:`embed`), the
            transitions read the cosine and sine too (:meth:`trans_input`), and a regime
            predicts ``x_{t-1} + dx`` (:meth:`targets`, :meth:`dyn_mean`); every forecast and
            sample is wrapped (:meth:`wrap`). So no regime has to learn the jump of 2 pi
            where the angle wraps, nor split a swing through ``±pi`` in two. Default ``()``:
            none, the paper's model.

    Any component that follows the contract of its role
    (:mod:`hybrid_ppl.components.base`) plugs in; nothing here knows the library's classes.
    """

    num_states: int
    obs_dim: int
    act_dim: int = 0
    transitions: TransitionsComponent = field(default_factory=Neural)
    dynamics: DynamicsComponent = field(default_factory=AutoRegressive)
    initial: InitialStateComponent = field(default_factory=InitialState)
    controls: ControlsComponent | None = None
    angles: tuple[int, ...] = ()

    def __post_init__(self):
        for name, low in (("num_states", 1), ("obs_dim", 1), ("act_dim", 0)):
            v = getattr(self, name)
            if not is_int(v, low):
                raise ValueError(f"{name}: expected an integer >= {low}, got {v!r}")
        a = self.angles
        if isinstance(a, np.ndarray) and a.ndim == 1:  # e.g. np.flatnonzero(box.periodic)
            a = tuple(a.tolist())
        if (not isinstance(a, (tuple, list)) or not all(is_int(i, 0) and i < self.obs_dim
                                                         for i in a) or len(set(a)) != len(a)):
            raise ValueError(f"angles: expected distinct column indices in [0, {self.obs_dim}),"
                             f" got {a!r}")
        object.__setattr__(self, "angles", tuple(sorted(int(i) for i in a)))
        check_roles(self)
        if self.controls is not None and self.act_dim == 0:
            raise ValueError("controls: a closed-loop model needs act_dim >= 1")

    # ---- data ----------------------------------------------------------------------------
    @property
    def min_length(self) -> int:
        return max(self.dynamics.lags, self.controls.lags if self.controls else 0) + 1

    def batch(self, obs, act=None, lengths=None) -> Batch:
        """Validate user data against this spec (see :func:`hybrid_ppl.data.as_batch`; the
        :attr:`angles` columns must lie in ``[-pi, pi]``)."""
        b = as_batch(obs, act, obs_dim=self.obs_dim, act_dim=self.act_dim,
                     min_length=self.min_length, lengths=lengths)
        if self.angles:
            x = np.asarray(b.obs)[np.asarray(b.valid)][:, list(self.angles)]
            if np.any(np.abs(x) > np.pi + 1e-9):
                raise ValueError(f"obs: the columns {list(self.angles)} declared as angles "
                                 f"(angles=) must be wrapped into [-pi, pi), got values in "
                                 f"[{x.min():.3g}, {x.max():.3g}]")
        return b

    @property
    def angle_box(self) -> Box:
        """The :attr:`angles` as a :class:`~hybrid_ppl.data.Box`: those columns periodic on
        ``[-pi, pi)``, the others unbounded."""
        ang = np.isin(np.arange(self.obs_dim), self.angles)
        return Box(jnp.where(ang, -jnp.pi, -jnp.inf), jnp.where(ang, jnp.pi, jnp.inf),
                   jnp.asarray(ang))

    def wrap(self, x):
        """``x (..., D)`` with the :attr:`angles` columns wrapped into ``[-pi, pi)`` (``x``
        itself when there are none)."""
        return self.angle_box.apply(x) if self.angles else x

    def keep_near(self, x, input_stats: Standardization, clip):
        """A forecast state ``x (..., D)`` in the training range widened by ``clip``
        (``input_stats.bound``; None: unbounded), the :attr:`angles` wrapped instead: an
        angle's range is the circle, whatever arc the training data covered."""
        near = input_stats.bound(x, clip)
        return jnp.where(self.angle_box.periodic, self.wrap(x), near) if self.angles else near

    def unwrap_onto(self, x, prev):
        """``x (..., D)`` with the :attr:`angles` columns unwrapped onto ``prev (..., D)``,
        ``prev + dx`` with the increment ``dx`` in ``[-pi, pi)`` (``x`` itself when there are
        none)."""
        if not self.angles:
            return x
        box = self.angle_box
        return jnp.where(box.periodic, prev + box.increment(prev, x), x)

    def to_target(self, x, prev):
        """What the dynamics regress for ``x_t = x (..., D)`` after ``x_{t-1} = prev``: ``x``,
        the :attr:`angles` columns replaced by their increment in ``[-pi, pi)``."""
        if not self.angles:
            return x
        box = self.angle_box
        return jnp.where(box.periodic, box.increment(prev, x), x)

    def window(self, hist):
        """``hist (..., W, D)``, states newest first, with the :attr:`angles` columns made
        continuous: the newest row as observed, each older one unwrapped onto its (unwrapped)
        newer neighbour (:meth:`unwrap_onto`); ``hist`` itself when there are no angles (what
        a closed loop's controller reads, :meth:`ctrl_features`)."""
        if not self.angles or hist.shape[-2] < 2:
            return hist
        rows = [hist[..., 0, :]]
        for i in range(1, hist.shape[-2]):
            rows.append(self.unwrap_onto(hist[..., i, :], rows[-1]))
        return jnp.stack(rows, -2)

    @property
    def feature_dim(self) -> int:
        """The width of one state in the dynamics' features (:meth:`embed`): ``obs_dim``
        plus one per angle."""
        return self.obs_dim + len(self.angles)

    def embed(self, hist, plain=None):
        """``hist (..., W, D)`` newest first -> ``(..., W, feature_dim)``: each :attr:`angles`
        column replaced, in place, by the cosine and sine of the newest row's angle and of each
        older row's offset from it (continuous on the circle, and a velocity's worth of
        information in the lags); the other columns those of ``plain`` (same shape; default
        ``hist``). ``hist`` itself when there are no angles."""
        plain = hist if plain is None else plain
        if not self.angles:
            return plain
        ref = jnp.where(jnp.arange(hist.shape[-2])[:, None] > 0, hist[..., :1, :], 0.0)
        cols = []
        for i in range(self.obs_dim):
            if i in self.angles:
                c = hist[..., i:i + 1] - ref[..., i:i + 1]
                cols += [jnp.cos(c), jnp.sin(c)]
            else:
                cols.append(plain[..., i:i + 1])
        return jnp.concatenate(cols, -1)

    def trans_input(self, x, u, input_stats: Standardization):
        """What the transitions read to drive ``t -> t+1``: the standardised ``[x_t, u_t]``
        (``x (..., D)``, ``u (..., U)``) with each :attr:`angles` column replaced by the cosine
        and sine of the angle, as :meth:`embed` -> ``(..., feature_dim + U)``."""
        z = input_stats(jnp.concatenate([x, u], -1))
        if not self.angles:
            return z
        D = self.obs_dim
        state = self.embed(x[..., None, :], plain=z[..., None, :D])[..., 0, :]
        return jnp.concatenate([state, z[..., D:]], -1)

    def dyn_features(self, hist, u_prev):
        """The dynamics' features of one step: ``hist (..., W, D)`` the history ``x_{t-1},
        ..., x_{t-W}`` newest first (``W >= L``; the first L rows are read, through
        :meth:`embed`) and ``u_prev (..., U)`` -> ``(..., F)``."""
        return self.dynamics.features(self.embed(hist[..., : self.dynamics.lags, :]), u_prev)

    def dyn_mean(self, params: dict, hist, u_prev):
        """``(..., K, D)`` each regime's mean of ``x_t`` from ``hist`` and ``u_prev`` (as
        :meth:`dyn_features`): the dynamics' mean, plus ``x_{t-1}``'s angles (whose
        increments the dynamics regress, :meth:`to_target`)."""
        mean = self.dynamics.mean(params, self.dyn_features(hist, u_prev))
        if not self.angles:
            return mean
        return mean + jnp.where(self.angle_box.periodic, hist[..., None, 0, :], 0.0)

    def ctrl_features(self, x, hist):
        """Closed loop: the controls' features of one step from the new state ``x (..., D)``
        and ``hist (..., W, D)`` (``x_{t-1}, ..., x_{t-W}``, ``W >= M``) -> ``(..., G)``. The
        window ``x_t, x_{t-1}, ..., x_{t-M}`` is made continuous by :meth:`window` (``x_t`` as
        observed, so the controller acts on the wrapped angle, and its lags see no jump)."""
        M = self.controls.lags
        if not self.angles or M == 0:
            return self.controls.features(x, hist[..., :M, :])
        w = self.window(jnp.concatenate([x[..., None, :], hist[..., :M, :]], -2))
        return self.controls.features(w[..., 0, :], w[..., 1:, :])

    def targets(self, obs):
        """What the dynamics regress at every step of ``obs (N, T, D)``: ``obs``, the
        :attr:`angles` columns at ``t >= 1`` replaced by their increments (:meth:`to_target`)."""
        if not self.angles:
            return obs
        return obs.at[:, 1:].set(self.to_target(obs[:, 1:], obs[:, :-1]))

    def design(self, batch: Batch, input_stats: Standardization | None = None) -> Design:
        """Features of validated data; ``input_stats`` defaults to this batch's own statistics."""
        obs, act, lengths = batch
        T = obs.shape[1]
        valid = jnp.arange(T)[None, :] < lengths[:, None]
        t = jnp.arange(T)[None, :]
        L = self.dynamics.lags
        stats = standardization(batch) if input_stats is None else input_stats
        stats = Standardization(*(jnp.asarray(x, obs.dtype) for x in stats))
        if self.controls is not None:
            M = self.controls.lags
            ctrl_X = jnp.where((t >= M)[..., None], self.ctrl_features(obs, lagged(obs, M, 1)),
                               0.0)
            ctrl_mask = valid & (t >= M)
        else:
            ctrl_X, ctrl_mask = jnp.zeros(obs.shape[:2] + (0,)), jnp.zeros_like(valid)
        dyn_X = jnp.where((t >= L)[..., None],
                          self.dyn_features(lagged(obs, L, 1), jnp.roll(act, 1, axis=1)), 0.0)
        dyn_mask = valid & (t >= L)
        dyn_y = self.targets(obs)
        return Design(
            obs=obs, act=act, lengths=lengths,
            init_mask=valid & (t < L), dyn_mask=dyn_mask, dyn_X=dyn_X, dyn_y=dyn_y,
            trans_in=self.trans_input(obs[:, :-1], act[:, :-1], stats),
            ctrl_mask=ctrl_mask, ctrl_X=ctrl_X, input_stats=stats,
            pooled=pooled_fit(dyn_X, dyn_y, dyn_mask),
        )

    # ---- the model -------------------------------------------------------------------------
    @property
    def _in_dim(self) -> int:
        return self.feature_dim + self.act_dim

    def sample_params(self, pooled: PooledFit | None = None) -> dict:
        """All parameter sites with their priors; returns ``{site: value}``. ``pooled``: the
        data statistics a relative dynamics prior needs (``Design.pooled``)."""
        K, D, U = self.num_states, self.obs_dim, self.act_dim
        params = {**self.initial.sample(K, D), **self.transitions.sample(K, self._in_dim),
                  **self.dynamics.sample(K, D, U, pooled, in_dim=self.feature_dim)}
        if self.controls is not None:
            params.update(self.controls.sample(K, D, U))
        return params

    def potentials(self, params: dict, d: Design):
        """``log_pi0 (K,)``, ``log_trans (K,K)`` or ``(N,T-1,K,K)``, ``log_lik (N,T,K)``."""
        L = self.dynamics.lags
        ll = jnp.where(d.dyn_mask[..., None], self.dynamics.log_lik(params, d.dyn_X, d.dyn_y),
                       0.0)
        ll_init = self.initial.log_lik(params, d.obs[:, :L])  # only the first L steps
        ll = ll.at[:, :L].add(jnp.where(d.init_mask[:, :L, None], ll_init, 0.0))
        if self.controls is not None:
            ll += jnp.where(
                d.ctrl_mask[..., None], self.controls.log_lik(params, d.ctrl_X, d.act), 0.0
            )
        return self.initial.log_pi0(params), self.transitions.log_trans(params, d.trans_in), ll

    def model(self, obs=None, act=None, lengths=None, input_stats=None, *,
              num_sequences=None, num_steps=None, pooled=None):
        """The NumPyro model.

        With data -- ``obs (N,T,D)``, ``act (N,T,U)`` padded, ``lengths (N,)``: the parameter
        sites and one ``numpyro.factor("trajectory")`` per sequence, the discrete chain
        marginalised by the forward filter (what EM, MAP and NUTS use). ``input_stats``: the
        transition inputs' :class:`~hybrid_ppl.data.Standardization` (default: the data's own,
        as ``fit`` uses).

        Without data (``obs=None``): the generative process. It samples, under
        ``plate("sequences", num_sequences)`` and a scan over ``num_steps``, the sites ``z``
        ``(T, N)``, ``x`` ``(T, N, D)`` and, closed loop, ``u`` ``(T, N, U)`` (time first: the
        scan's axis), each step drawn from :meth:`step` / :meth:`action`, and returns them as
        ``(z (N,T), x (N,T,D), u (N,T,U))``. ``act (N,T,U)``: the exogenous actions (required
        for an open-loop model with inputs; closed loop, its first M steps are the conditioned
        actions, default zeros). ``input_stats``: default none (identity); pass a fit's.
        ``pooled``: the data statistics of a relative dynamics prior (:attr:`Design.pooled`
        of the training data, or ``spec.unit_pooled(noise)`` for none; required by the
        default prior, and needed to build the prior even when ``Predictive`` substitutes the
        parameters -- any value then).
        ``numpyro.infer.Predictive(spec.model, posterior_samples)(key, num_sequences=N,
        num_steps=T, act=..., input_stats=fit.input_stats, pooled=...)`` draws posterior
        predictive sequences; without ``posterior_samples``, prior predictive ones.
        """
        if obs is None:
            if lengths is not None:
                raise ValueError("lengths: the generative model (obs=None) draws sequences of "
                                 "num_steps steps")
            return self._generate(act, input_stats, num_sequences, num_steps, pooled)
        if num_sequences is not None or num_steps is not None or pooled is not None:
            raise ValueError("num_sequences/num_steps/pooled: only the generative model "
                             "(obs=None) takes them; with data they come from the data")
        obs = jnp.asarray(obs)
        N, T = obs.shape[:2]
        act = jnp.zeros((N, T, 0)) if act is None else jnp.asarray(act)
        lengths = jnp.full((N,), T) if lengths is None else jnp.asarray(lengths)
        d = self.design(Batch(obs, act, lengths), input_stats)
        params = self.sample_params(d.pooled)
        log_pi0, log_trans, log_lik = self.potentials(params, d)
        with numpyro.plate("sequences", N):
            numpyro.factor("trajectory", _log_marginal(log_pi0, log_trans, log_lik, lengths))

    # ---- the generative process, one step ---------------------------------------------------
    def step(self, params: dict, window, u_prev, input_stats: Standardization, t=None) -> Step:
        """One step of the generative process: the distributions of ``z_t`` and ``x_t``.

        Args:
            params: the parameter sites.
            window: ``(..., W, D)`` the history ``x_{t-1}, ..., x_{t-W}`` as observed, newest
                first, with ``W >= L`` (the dynamics read the first L rows, through
                :meth:`embed`; a closed loop's :meth:`action` the first M, through
                :meth:`window`; rows before the sequence start are ignored).
            u_prev: ``(..., U)`` the previous action ``u_{t-1}``.
            input_stats: the transition inputs' standardisation.
            t: the step index (an int or a traced scalar): ``z_0 ~ pi`` at t = 0 and the
                initial Gaussian for t < L. ``None``: a step past the first L (a rollout),
                compiling no selection.

        Leading batch axes ``...`` are allowed (one window per sequence).
        """
        L = self.dynamics.lags
        log_T = self.transitions.log_trans(params,
                                           self.trans_input(window[..., 0, :], u_prev,
                                                            input_stats))
        mean = self.dyn_mean(params, window, u_prev)
        cov = self.dynamics.covariance(params)
        if t is not None:
            log_T = jnp.where(t == 0, self.initial.log_pi0(params), log_T)  # every row: pi
            mean = jnp.where(t < L, self.initial.mean(params), mean)
            cov = jnp.where(t < L, self.initial.covariance(params), cov)
        return Step(log_T, mean, cov)

    def emission(self, params: dict, mean, cov, t=None):
        """The distribution of ``x_t`` in its regime (a NumPyro distribution, event ``(D,)``):
        ``mean (..., D)`` and ``cov (..., D, D)`` are that regime's rows of a :class:`Step`.
        The dynamics' own noise law (``dynamics.distribution``); with the step index ``t``,
        the initial Gaussian where ``t < L``."""
        law = self.dynamics.distribution(params, mean, cov)
        if t is None:
            return law
        return _Select(t < self.dynamics.lags, dist.MultivariateNormal(mean, cov), law)

    def action(self, params: dict, x, window):
        """Closed loop: the distribution of ``u_t`` given ``z_t = k``, the new state ``x_t
        (..., D)`` and the window of :meth:`step` ``(..., W, D)`` (W >= M): ``(mean (..., K, U),
        cov (K, U, U))``. It applies for t >= M; the first M actions are conditioned on."""
        G = self.ctrl_features(x, window)
        return self.controls.mean(params, G), self.controls.covariance(params)

    def _generate(self, act, input_stats, num_sequences, num_steps, pooled):
        """The generative branch of :meth:`model`: ``(z (N,T), x (N,T,D), u (N,T,U))``."""
        K, D, U = self.num_states, self.obs_dim, self.act_dim
        for name, v in (("num_sequences", num_sequences), ("num_steps", num_steps)):
            if not is_int(v, 1):
                raise ValueError(f"{name}: the generative model (obs=None) needs an integer "
                                 f">= 1, got {v!r}")
        N, T = int(num_sequences), int(num_steps)
        closed = self.controls is not None
        if act is None:
            if U and not closed:
                raise ValueError("act: an open-loop model with inputs needs the actions to "
                                 "sample (N, T, U)")
            act = jnp.zeros((N, T, U))
        act = jnp.asarray(act, float)
        if act.shape != (N, T, U):
            raise ValueError(f"act: expected shape {(N, T, U)}, got {act.shape}")
        if pooled is None and getattr(getattr(self.dynamics, "prior", None), "relative", False):
            raise ValueError("pooled: the dynamics prior is relative to the data; pass its "
                             "statistics (Design.pooled, or spec.unit_pooled(noise))")
        stats = Standardization.identity(D + U) if input_stats is None else \
            Standardization(*(jnp.asarray(x, float) for x in input_stats))
        params = self.sample_params(pooled)
        L, M = self.dynamics.lags, self.controls.lags if closed else 0
        seqs = jnp.arange(N)

        def body(carry, inp):
            window, z_prev, u_prev = carry
            t, u_given = inp
            s = self.step(params, window, u_prev, stats, t)
            with numpyro.plate("sequences", N):
                log_p = jnp.broadcast_to(s.log_trans, (N, K, K))[seqs, z_prev]
                z = numpyro.sample("z", dist.Categorical(logits=log_p))
                law = self.emission(params, s.mean[seqs, z], s.cov[z], t)
                if self.angles:  # the angles of a draw wrapped, its density the increment's
                    law = _Wrapped(law, self, window[:, 0], t >= L)
                x = numpyro.sample("x", law)
                u = u_given
                if closed:
                    mean, cov = self.action(params, x, window)
                    u_dist = dist.MultivariateNormal(mean[seqs, z], cov[z])
                    u = numpyro.sample("u", u_dist if M == 0 else
                                       _GivenBefore(u_dist, t >= M, u_given))
            window = jnp.concatenate([x[:, None], window[:, :-1]], 1)
            return (window, z.astype(jnp.int32), u), (z, x, u)

        init = (jnp.zeros((N, max(L, M, 1), D)), jnp.zeros(N, jnp.int32), jnp.zeros((N, U)))
        _, out = scan(body, init, (jnp.arange(T), jnp.swapaxes(act, 0, 1)))
        return tuple(jnp.swapaxes(a, 0, 1) for a in out)

    def log_prior(self, params: dict, pooled: PooledFit | None = None):
        """log p(theta): the parameter sites of :meth:`model` alone."""
        return log_density(self.sample_params, (pooled,), {}, params)[0]

    def log_joint(self, params: dict, d: Design):
        """Per-sequence ``log p(x, u | theta)`` (N,) -- the chain factor of :meth:`model`."""
        return _log_marginal(*self.potentials(params, d), d.lengths)

    # ---- EM pieces -------------------------------------------------------------------------
    @property
    def m_steps(self) -> dict[str, str]:
        """How EM maximises each block, as each component says (its ``m_step_route``):
        ``"closed form"``, or ``"gradient (...)"`` for recurrent transitions and for a
        regression block whose prior is not conjugate
        (:attr:`~hybrid_ppl.components.GaussianRegression.conjugate`)."""
        parts = {"initial": self.initial, "transitions": self.transitions,
                 "dynamics": self.dynamics, "controls": self.controls}

        def route(part):  # a component written before the contract said it: by its flag
            default = "gradient" if getattr(part, "gradient_m_step", False) else "closed form"
            return getattr(part, "m_step_route", default)

        return {name: route(part) for name, part in parts.items() if part is not None}

    @property
    def pairwise(self) -> str:
        """The pairwise marginals the transitions' M-step needs (their ``pairwise``):
        ``"summed"`` over time (the E-step's ``sum_pairwise=True``) or ``"per_step"``."""
        kind = getattr(self.transitions, "pairwise", "summed")
        if kind not in ("summed", "per_step"):
            raise ValueError(f"transitions: pairwise must be 'summed' or 'per_step', got "
                             f"{kind!r}")
        return kind

    def unit_pooled(self, noise=1.0) -> PooledFit:
        """Data statistics of this spec's shapes without data (``PooledFit.unit``: zero pooled
        weights, identity gram, noise level ``noise``): for a prior predictive, or for code that
        traces the prior's shapes or supports only."""
        L, D, U = self.dynamics.lags, self.obs_dim, self.act_dim
        X = jax.eval_shape(self.dynamics.features,
                           jax.ShapeDtypeStruct((L, self.feature_dim), jnp.float64),
                           jax.ShapeDtypeStruct((U,), jnp.float64))
        return PooledFit.unit(D, X.shape[-1], noise)

    def init_params(self, key, pooled: PooledFit | None = None) -> dict:
        """Prior-mode parameters (used as a template; EM starts from k-means, see fit.em)."""
        K, D, U = self.num_states, self.obs_dim, self.act_dim
        params = {**self.initial.init(K, D), **self.transitions.init(key, K, self._in_dim),
                  **self.dynamics.init(K, D, U, pooled, in_dim=self.feature_dim)}
        if self.controls is not None:
            params.update(self.controls.init(K, D, U))
        return params

    def m_step(self, params: dict, opt_state, d: Design, smoothed, pairwise):
        """Maximise E_q[log p(x, u, z | theta)] + log p(theta) block by block.

        ``smoothed (N,T,K)`` and ``pairwise (N,T-1,K,K)`` (or its sum over t, ``(N,K,K)``) are
        zero at padded steps. Transitions that declare ``pairwise = "per_step"`` get the
        per-step array in their :class:`~hybrid_ppl.components.base.TransitionStats` (so it
        must be given per step for them).
        """
        new = dict(params)
        L = self.dynamics.lags
        w_init = (smoothed * d.init_mask[..., None])[:, :L]
        new.update(self.initial.m_step(smoothed[:, 0], w_init, d.obs[:, :L], params))
        new.update(self.dynamics.m_step(smoothed * d.dyn_mask[..., None], d.dyn_X, d.dyn_y,
                                        d.pooled, params))
        if self.controls is not None:
            new.update(self.controls.m_step(smoothed * d.ctrl_mask[..., None], d.ctrl_X, d.act,
                                            params))
        trans = {k: v for k, v in params.items() if k.startswith("trans")}
        K = self.num_states
        pair_valid = (jnp.arange(1, d.obs.shape[1])[None, :] < d.lengths[:, None])[..., None]
        per_step = None
        if self.pairwise == "per_step":
            if pairwise.ndim != 4:
                raise ValueError(f"pairwise: {type(self.transitions).__name__} declares "
                                 f"pairwise='per_step', so its M-step needs the (N, T-1, K, K) "
                                 f"marginals, got shape {pairwise.shape}")
            per_step = pairwise
        stats = TransitionStats(total=pairwise.reshape(-1, K, K).sum(0), into=smoothed[:, 1:],
                                out_of=smoothed[:, :-1] * pair_valid, pairwise=per_step)
        trans, opt_state = self.transitions.m_step(trans, opt_state, stats, d.trans_in)
        new.update(trans)
        return new, opt_state

    # ---- user API --------------------------------------------------------------------------
    def fit(self, obs, act=None, *, method: str = "em", init=None, lengths=None,
            seed: int = 0, progress: bool = True,
            num_iters: int | None = None, restarts: int | None = None,
            tol: float | None = None, chunk: int | None = None,
            num_steps: int | None = None,
            num_warmup: int | None = None, num_samples: int | None = None,
            num_chains: int | None = None, relabel: bool | None = None,
            max_tree_depth: int | tuple[int, int] | None = None,
            target_accept_prob: float | None = None, nuts_kwargs: dict | None = None):
        """Fit to sequences ``obs`` (and ``act``; see :func:`hybrid_ppl.data.as_batch`).

        ``method``:

        * ``"em"`` (default; :func:`~hybrid_ppl.fit.fit_em`): closed-form M-steps and gradient
          steps for the transitions, to a MAP estimate. Returns a :class:`FitResult`.
        * ``"map"`` (:func:`~hybrid_ppl.fit.fit_map`): L-BFGS on the NumPyro log density.
          Returns a :class:`FitResult`.
        * ``"nuts"`` (:func:`~hybrid_ppl.fit.fit_nuts`): the posterior of the same model;
          returns an ArviZ ``DataTree``. Pass ``init=`` an EM fit.

        Every method takes ``init`` (a FitResult or params dict to start from; the spec stays
        this one), ``lengths`` (true lengths of a padded batch), ``seed`` and ``progress``.
        The others belong to one method each; ``None`` means that method's default, and a
        value given to a method that does not take it is a ``ValueError``:

        * em: ``num_iters`` (100) maximum iterations, ``restarts`` (1) k-means starts run in
          parallel, ``tol`` (1e-7) relative change that stops it, ``chunk`` (10) iterations
          per compiled call;
        * map: ``num_steps`` (500) L-BFGS steps;
        * nuts: ``num_warmup`` (500), ``num_samples`` (500), ``num_chains`` (1; or one per
          ``init`` in a list), ``relabel`` (default: when ``init`` is given),
          ``max_tree_depth`` (10, or ``(warm-up, sampling)``), ``target_accept_prob`` (0.8),
          and ``nuts_kwargs``: any other ``numpyro.infer.NUTS`` argument.
        """
        from .fit import fit_em, fit_map, fit_nuts

        fitters = {"em": fit_em, "map": fit_map, "nuts": fit_nuts}
        if method not in fitters:
            raise ValueError(f"method: expected one of {sorted(fitters)}, got {method!r}")
        options = dict(num_iters=num_iters, restarts=restarts, tol=tol, chunk=chunk,
                       num_steps=num_steps, num_warmup=num_warmup, num_samples=num_samples,
                       num_chains=num_chains, relabel=relabel, max_tree_depth=max_tree_depth,
                       target_accept_prob=target_accept_prob, nuts_kwargs=nuts_kwargs)
        given = {k: v for k, v in options.items() if v is not None}
        for name in given:
            if name not in _FIT_OPTIONS[method]:
                owner = next(m for m, names in _FIT_OPTIONS.items() if name in names)
                raise ValueError(f"{name}: method={method!r} does not take it (a "
                                 f"method={owner!r} option); {method!r} takes "
                                 f"{', '.join(_FIT_OPTIONS[method])}")
        extra = given.pop("nuts_kwargs", {})
        if not isinstance(extra, dict):
            raise ValueError(f"nuts_kwargs: expected a dict of numpyro.infer.NUTS arguments, "
                             f"got {type(extra).__name__}")
        if twice := sorted(set(extra) & (set(options) | {"init", "lengths", "seed",
                                                          "progress", "method"})):
            raise ValueError(f"nuts_kwargs: {twice[0]} is an argument of fit itself; pass it "
                             "there")
        return fitters[method](self, obs, act, init=init, lengths=lengths, seed=seed,
                               progress=progress, **given, **extra)


# the options of RARHMM.fit that belong to one method
_FIT_OPTIONS = {
    "em": ("num_iters", "restarts", "tol", "chunk"),
    "map": ("num_steps",),
    "nuts": ("num_warmup", "num_samples", "num_chains", "relabel", "max_tree_depth",
             "target_accept_prob", "nuts_kwargs"),
}


def ARHMM(num_states: int, obs_dim: int, act_dim: int = 0, **kwargs) -> RARHMM:  # noqa: N802
    """Auto-regressive HMM: the rAR-HMM with stationary transitions."""
    kwargs.setdefault("transitions", Stationary())
    return RARHMM(num_states, obs_dim, act_dim, **kwargs)


class _Select(dist.Distribution):
    """``first`` where ``cond``, else ``second`` (two laws of one event shape): both are drawn
    from the same key, so where both are Gaussian the draw is that of one Gaussian. ``cond``'s
    axes are the leading batch axes (a scalar, or the time axis a scan stacks it along)."""

    arg_constraints = {}
    pytree_data_fields = ("cond", "first", "second")

    def __init__(self, cond, first, second):
        self.cond, self.first, self.second = cond, first, second
        batch = jax.lax.broadcast_shapes(first.batch_shape, second.batch_shape)
        super().__init__(batch, first.event_shape)

    @property
    def support(self):
        return self.first.support

    def _cond(self, ndim):
        """``cond`` with ``ndim`` trailing axes added (it indexes the leading batch axes)."""
        c = jnp.asarray(self.cond)
        return jnp.reshape(c, c.shape + (1,) * ndim)

    def sample(self, key, sample_shape=()):
        a, b = self.first.sample(key, sample_shape), self.second.sample(key, sample_shape)
        c = self._cond(len(self.batch_shape) - jnp.ndim(self.cond) + len(self.event_shape))
        return jnp.where(c, a, b)

    def log_prob(self, value):
        a, b = self.first.log_prob(value), self.second.log_prob(value)
        return jnp.where(self._cond(jnp.ndim(b) - jnp.ndim(self.cond)), a, b)


class _Wrapped(dist.Distribution):
    """``base`` with the :attr:`RARHMM.angles` columns of a draw wrapped into ``[-pi, pi)``;
    its density at ``v`` is the base's at ``v`` unwrapped onto ``prev`` (the previous state),
    where ``onto`` (the steps of the dynamics; the initial ones are drawn as they are)."""

    arg_constraints = {}
    pytree_data_fields = ("base", "prev", "onto")
    pytree_aux_fields = ("spec",)

    def __init__(self, base, spec, prev, onto):
        self.base, self.spec, self.prev, self.onto = base, spec, prev, onto
        super().__init__(base.batch_shape, base.event_shape)

    @property
    def support(self):
        return self.base.support

    def sample(self, key, sample_shape=()):
        return self.spec.wrap(self.base.sample(key, sample_shape))

    def log_prob(self, value):
        return self.base.log_prob(jnp.where(self.onto, self.spec.unwrap_onto(value, self.prev),
                                            value))


class _GivenBefore(MaskedDistribution):
    """``base`` where ``drawn``, elsewhere the ``given`` value, conditioned on (log density 0):
    a closed loop's first M actions, which the likelihood conditions on too."""

    pytree_data_fields = ("given",)

    def __init__(self, base, drawn, given):
        self.given = given
        super().__init__(base, drawn)

    def sample(self, key, sample_shape=()):
        draw = self.base_dist.sample(key, sample_shape)
        return jnp.where(jnp.expand_dims(self._mask, -1), draw, self.given)


def _log_marginal(log_pi0, log_trans, log_lik, lengths):
    """(N,) log p(sequence) by the scan forward filter (jittable, no value checks)."""
    return inference.filter_batch_kernel(log_pi0, log_trans, log_lik, lengths).log_marginal


def lagged(x, size: int, newest: int = 1):
    """``x (N, T, D)`` -> ``(N, T, size, D)``: at step t the states ``x_{t-newest}, ...,
    x_{t-newest-size+1}``, newest first (rolled round the start: the rows of the first steps
    hold wrapped-around values, which the callers mask)."""
    if size == 0:
        return jnp.zeros(x.shape[:2] + (0, x.shape[-1]), x.dtype)
    return jnp.stack([jnp.roll(x, i, axis=1) for i in range(newest, newest + size)], axis=2)


@functools.lru_cache(maxsize=64)
def compiled_design(spec: RARHMM):
    """``jit(spec.design)``, cached per spec: a new dataset of a seen shape compiles nothing."""
    return jax.jit(spec.design)
