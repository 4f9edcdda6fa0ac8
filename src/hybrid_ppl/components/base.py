"""The component contract: what :mod:`hybrid_ppl.model`, :mod:`hybrid_ppl.fit.em` and
:mod:`hybrid_ppl.fit.result` call on each of the four roles of a :class:`~hybrid_ppl.RARHMM`.

A spec is four components -- ``initial``, ``transitions``, ``dynamics`` and (closed loop)
``controls`` -- each a frozen dataclass that owns its NumPyro sites, its per-regime log
likelihood and its M-step. The classes below are :class:`typing.Protocol` s: a component does
not inherit from them, it only has to provide these members (``isinstance(c, DynamicsComponent)``
checks that the names exist). Shapes: K regimes, D = ``obs_dim``, U = ``act_dim``, N sequences
of T steps (padded), ``...`` any leading batch axes.

Conventions every component keeps:

* **Sites.** ``sample`` creates NumPyro sites (with their priors) and returns ``{site: value}``;
  ``init`` returns values for the same sites without NumPyro. A site's name starts with the
  role's prefix -- ``init``, ``trans``, ``dyn``, ``ctrl`` -- because EM hands a transitions
  component exactly the parameters whose name starts with ``trans``. The regime axes of a site
  (what a relabelling of the regimes permutes, and the ArviZ dims) are declared with
  :func:`register_site_dims` in the component's own module.
* **Masks.** The model zeroes what a step does not own: the per-regime log likelihoods are
  masked by the model, and the M-step weights it passes are zero where a step does not apply
  (padding, the first L steps for the dynamics, ...).
* **Jittable.** Everything is traced inside the compiled EM / MAP / NUTS programs; the
  component itself is a static (hashable) argument, so its fields are configuration only.
* **M-step.** ``m_step`` maximises the block's expected complete-data log likelihood plus its
  log prior -- exactly, or at least without lowering it (a generalised M-step) -- so EM stays
  monotone. ``m_step_route`` says how, in a few words (``RARHMM.m_steps``).

The E-step statistics a component needs are declared, not guessed: a transitions component's
``pairwise`` says whether its M-step needs the pairwise marginals summed over time
(``"summed"``, cheap: the E-step never forms an ``(N, T-1, K, K)`` array) or per step
(``"per_step"``: ``TransitionStats.pairwise``). The dynamics, controls and initial state get
the per-step regime responsibilities ``p(z_t | data)`` and the current parameters (which is
all a latent-variable M-step such as the Student-t noise's scale weights needs).
"""

from __future__ import annotations

from typing import Any, ClassVar, Literal, NamedTuple, Protocol, runtime_checkable

import jax

Params = dict  # {site name: array}


class TransitionStats(NamedTuple):
    """Sufficient statistics of the transition M-step, from the pairwise marginals
    ``xi_t[i, j] = p(z_t = i, z_{t+1} = j | data)`` (zero at padded steps):

    * ``total (K, K)`` = sum over sequences and t of xi_t;
    * ``into (N, T-1, K)`` = sum_i xi_t[i, :] (= p(z_{t+1}));
    * ``out_of (N, T-1, K)`` = sum_j xi_t[:, j] (= p(z_t) where a transition follows);
    * ``pairwise (N, T-1, K, K)``: xi_t itself, given only to a component that declares
      ``pairwise = "per_step"`` (``None`` otherwise, so the E-step stays cheap).
    """

    total: jax.Array
    into: jax.Array
    out_of: jax.Array
    pairwise: jax.Array | None = None


@runtime_checkable
class InitialStateComponent(Protocol):
    """``z_0 ~ Cat(pi)`` and the Gaussian ``x_t | z_t = k ~ N(mu_k, Omega_k)`` of the first L
    steps (those the L-lag dynamics cannot explain)."""

    def sample(self, num_states: int, obs_dim: int) -> Params:
        """NumPyro sites (``init_*``) with their priors -> ``{site: value}``."""

    def init(self, num_states: int, obs_dim: int) -> Params:
        """Starting values of the same sites (no NumPyro)."""

    def log_pi0(self, params: Params) -> jax.Array:
        """``(K,)`` log p(z_0)."""

    def mean(self, params: Params) -> jax.Array:
        """``(K, D)`` the mean of the first L states per regime."""

    def covariance(self, params: Params) -> jax.Array:
        """``(K, D, D)`` their covariance."""

    def log_lik(self, params: Params, obs) -> jax.Array:
        """``obs (..., D)`` -> ``(..., K)`` log N(x | mu_k, Omega_k)."""

    def m_step(self, first, weights, obs, params: Params | None = None) -> Params:
        """MAP of the block from ``first (N, K)`` = p(z_0 | data), ``weights (N, L, K)`` the
        responsibilities of the first L steps (zero at padded ones) over ``obs (N, L, D)``;
        ``params`` the current estimate."""

    @property
    def m_step_route(self) -> str:
        """``"closed form"`` or ``"gradient (...)"``."""


@runtime_checkable
class TransitionsComponent(Protocol):
    """``p(z_t = j | z_{t-1} = i, v_{t-1})``, ``v`` the standardised ``[x, u]`` (row i = from).

    ``pairwise`` declares which E-step statistics ``m_step`` needs (see
    :class:`TransitionStats`): ``"summed"`` (the default of the library's components) or
    ``"per_step"``. The EM loop runs the matching smoother and puts the per-step pairwise
    marginals in ``stats.pairwise`` only when asked for.
    """

    pairwise: ClassVar[Literal["summed", "per_step"]]

    def sample(self, num_states: int, in_dim: int) -> Params:
        """NumPyro sites (``trans*``) with their priors -> ``{site: value}``; ``in_dim =
        D + U`` is the width of ``v``."""

    def init(self, key, num_states: int, in_dim: int) -> Params:
        """Starting values of the same sites (no NumPyro); ``key`` for random ones."""

    def log_trans(self, params: Params, inputs) -> jax.Array:
        """``inputs (..., D+U)`` the standardised ``[x_{t-1}, u_{t-1}]`` -> ``(..., K, K)`` log
        transition matrices (rows normalised), or ``(K, K)`` when it ignores the inputs."""

    def init_opt(self, params: Params, key) -> Any:
        """The M-step's state carried across EM iterations (a pytree; ``()`` if none). If it
        has a boolean ``accepted`` field, EM does not call an iteration converged when that is
        False (a rejected, hence unchanged, gradient M-step is a stall)."""

    def m_step(self, params: Params, opt_state, stats: TransitionStats, inputs
               ) -> tuple[Params, Any]:
        """``params``: the ``trans*`` sites only; ``stats``: :class:`TransitionStats`;
        ``inputs (N, T-1, D+U)``. Returns the new ``trans*`` sites and the new state."""

    @property
    def m_step_route(self) -> str:
        """``"closed form"`` or ``"gradient (...)"``."""


@runtime_checkable
class DynamicsComponent(Protocol):
    """``x_t | z_t = k, x_{t-1..t-L}, u_{t-1}`` for ``t >= L``: a location ``mean(X_t)[k]`` and a
    scale ``covariance()[k]`` of a noise law the component owns (:meth:`distribution`;
    Gaussian for :class:`~hybrid_ppl.components.AutoRegressive`)."""

    lags: int

    def features(self, history, u) -> jax.Array:
        """Regression features of one step from ``history (..., L, P)`` (x_{t-1}, ..., x_{t-L},
        newest first) and ``u (..., U)`` = u_{t-1} -> ``(..., F)``. The model builds every
        step's window itself (``RARHMM.dyn_features``: the design of every step, the
        generative step, the rollouts), with a declared angle seen on the circle
        (``RARHMM.embed``: ``P = D`` plus one per angle), so a component needs no knowledge of
        angles."""

    def mean(self, params: Params, X) -> jax.Array:
        """``X (..., F)`` -> ``(..., K, D)`` the location of x_t per regime."""

    def covariance(self, params: Params) -> jax.Array:
        """``(K, D, D)`` the scale matrix per regime (the covariance for Gaussian noise)."""

    def distribution(self, params: Params, mean, cov):
        """The law of x_t in one regime as a NumPyro distribution with event shape ``(D,)``,
        given its location ``mean (..., D)`` and scale ``cov (..., D, D)`` (rows of
        :meth:`mean` and :meth:`covariance`): what the generative model and
        ``FitResult.sample`` draw from. Its log density must equal :meth:`log_lik`."""

    def log_lik(self, params: Params, X, obs) -> jax.Array:
        """``X (..., F)``, ``obs (..., D)`` -> ``(..., K)`` log p(x_t | z_t = k, X_t)."""

    def sample(self, num_states: int, obs_dim: int, act_dim: int, pooled=None,
               in_dim: int | None = None) -> Params:
        """NumPyro sites (``dyn_*``) -> ``{site: value}``; ``pooled`` the data's pooled linear
        fit (:attr:`~hybrid_ppl.model.Design.pooled`) for a prior relative to the data;
        ``in_dim`` the width P of a :meth:`features` history row (None: ``obs_dim``)."""

    def init(self, num_states: int, obs_dim: int, act_dim: int, pooled=None,
             in_dim: int | None = None) -> Params:
        """Starting values of the same sites (no NumPyro; ``pooled=None``: for shapes)."""

    def m_step(self, weights, X, obs, pooled=None, params: Params | None = None
               ) -> Params:
        """MAP of the block from responsibilities ``weights (N, T, K)`` (zero where a step is
        not a dynamics step) over ``X (N, T, F)``, ``obs (N, T, D)``; ``params`` the current
        estimate, at which the E-step was computed."""

    def matrices(self, params: Params, obs_dim: int, act_dim: int,
                 in_dim: int | None = None) -> dict:
        """Named blocks for people (``FitResult.dynamics_matrices``), e.g. ``A``, ``B``, ``c``."""

    @property
    def m_step_route(self) -> str:
        """``"closed form"`` or ``"gradient (...)"``."""


@runtime_checkable
class ControlsComponent(Protocol):
    """Closed loop: ``u_t | z_t = k, x_t, x_{t-1..t-M}`` for ``t >= M`` (the first M actions are
    conditioned on), a Gaussian with location ``mean(G_t)[k]`` and ``covariance()[k]``."""

    lags: int

    def features(self, x, history) -> jax.Array:
        """``x (..., D)`` and ``history (..., M, D)`` (x_{t-1}, ..., x_{t-M}) -> ``(..., G)``,
        for one step; the model builds every step's window (``RARHMM.ctrl_features``)."""

    def mean(self, params: Params, G) -> jax.Array:
        """``(..., G)`` -> ``(..., K, U)``."""

    def covariance(self, params: Params) -> jax.Array:
        """``(K, U, U)``."""

    def log_lik(self, params: Params, G, act) -> jax.Array:
        """``G (..., G)``, ``act (..., U)`` -> ``(..., K)``."""

    def sample(self, num_states: int, obs_dim: int, act_dim: int) -> Params:
        """NumPyro sites (``ctrl_*``) -> ``{site: value}``."""

    def init(self, num_states: int, obs_dim: int, act_dim: int) -> Params:
        """Starting values of the same sites (no NumPyro)."""

    def m_step(self, weights, G, act, params: Params | None = None) -> Params:
        """MAP from responsibilities ``weights (N, T, K)`` (zero where a step has no modelled
        action) over ``G (N, T, G)``, ``act (N, T, U)``."""

    def matrices(self, params: Params, obs_dim: int) -> dict:
        """Named blocks (``FitResult.controllers``)."""

    @property
    def m_step_route(self) -> str:
        """``"closed form"`` or ``"gradient (...)"``."""


_ROLES = {"initial": (InitialStateComponent, "InitialState"),
          "transitions": (TransitionsComponent, "Stationary, Recurrent"),
          "dynamics": (DynamicsComponent, "AutoRegressive"),
          "controls": (ControlsComponent, "None, LinearFeedback")}


def check_roles(spec) -> None:
    """Each component of ``spec`` (a :class:`~hybrid_ppl.RARHMM`) has the members of its role
    (``controls`` may be None), or a ``ValueError`` naming the role: a component in the wrong
    role fails here, not deep inside a fit."""
    for role, (protocol, example) in _ROLES.items():
        c = getattr(spec, role)
        if not (isinstance(c, protocol) or (c is None and role == "controls")):
            raise ValueError(f"{role}: expected {example} or another component with the "
                             f"members of components.base.{protocol.__name__}, got "
                             f"{type(c).__name__}")


# ---- site dims ------------------------------------------------------------------------------
# What the ArviZ export names each axis of a site, and so which axes index regimes ("state" =
# the regime of the site, or the source of a transition; "state_to" = the destination): a
# relabelling of the regimes permutes exactly those axes. Each component module declares the
# sites it creates; a site nobody declared gets generic dims (and is not permuted).
REGIME_DIMS = ("state", "state_to")
_SITE_DIMS: dict[str, tuple[str, ...]] = {}


def register_site_dims(dims: dict[str, tuple[str, ...] | list[str]]) -> None:
    """Declare the dims of sites (``{site: dims}``, no chain/draw axes); a site declared twice
    must be declared the same way."""
    for site, names in dims.items():
        names = tuple(names)
        if _SITE_DIMS.setdefault(site, names) != names:
            raise ValueError(f"site {site!r}: declared with dims {_SITE_DIMS[site]} already, "
                             f"not {names}; give the new component's site a name of its own")


def site_dims(site: str) -> tuple[str, ...] | None:
    """The declared dims of ``site`` (``None`` if no component declared it)."""
    return _SITE_DIMS.get(site)
