"""A fitted model: parameters, objective history, inference on new data, forecasts, sampling,
save/load and export to ArviZ."""

from __future__ import annotations

import dataclasses
import importlib
import json
import warnings
from dataclasses import dataclass
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from .. import components, inference
from .. import forecast as _forecast
from ..components.base import REGIME_DIMS, site_dims
from ..config import require_x64
from ..data import Standardization, is_int
from ..model import RARHMM, compiled_design

_FORMAT = "hybrid_ppl.FitResult/2"


@dataclass(frozen=True)
class FitResult:
    """Point estimate of an rAR-HMM.

    Attributes:
        spec: the (standardised) model spec the parameters belong to.
        params: ``{site name: array}`` -- the NumPyro sites of ``spec.model``.
        history: objective ``log p(data | theta) + log p(theta)`` per EM iteration (or MAP step).
        method, converged, seconds, objectives (final objective of each restart).
        input_stats: the :class:`~hybrid_ppl.data.Standardization` of the transition inputs the
            parameters were fitted with (``None``: no standardisation).
    """

    spec: RARHMM
    params: dict
    history: np.ndarray
    method: str = "em"
    converged: bool = False
    seconds: float = float("nan")
    objectives: np.ndarray | None = None
    input_stats: Standardization | None = None

    def __post_init__(self):
        require_x64()
        if self.input_stats is None:
            stats = Standardization.identity(self.spec.obs_dim + self.spec.act_dim)
        else:
            stats = Standardization(*(jnp.asarray(x, float) for x in self.input_stats))
        object.__setattr__(self, "input_stats", stats)

    def __repr__(self) -> str:
        """A short summary (the arrays are in ``params``)."""
        spec = self.spec
        loop = "open loop" if spec.controls is None else "closed loop"
        history = np.asarray(self.history)
        steps = max(len(history) - 1, 0)  # the history ends with the final objective
        objective = float(history[-1]) if len(history) else float("nan")
        return (f"FitResult({type(spec).__name__} K={spec.num_states}, D={spec.obs_dim}, "
                f"U={spec.act_dim}, transitions={_transitions_kind(spec.transitions)}, "
                f"lags={spec.dynamics.lags}, {loop};\n"
                f"          method={self.method!r}, objective={objective:.6g}, "
                f"converged={self.converged}, iterations={steps}, "
                f"num_params={self.num_params}, seconds={self.seconds:.3g})")

    @property
    def objective(self) -> float:
        return float(self.history[-1])

    @property
    def m_steps(self) -> dict[str, str]:
        """How EM maximises each block of this spec: closed form or gradient steps
        (:attr:`RARHMM.m_steps`)."""
        return self.spec.m_steps

    @property
    def num_params(self) -> int:
        """Free parameters of the dynamics, transitions and controls (a covariance counts its
        ``D(D+1)/2`` free entries); the initial-state distribution is left out, as in the
        paper's parameter table."""
        n = 0
        for site, v in self.params.items():
            if site.startswith("init_"):
                continue
            shape = np.shape(v)
            if site.endswith("_cov"):
                n += int(np.prod(shape[:-2])) * shape[-1] * (shape[-1] + 1) // 2
            else:
                n += int(np.prod(shape))
        return n

    def _design(self, obs, act, lengths=None):
        return compiled_design(self.spec)(self.spec.batch(obs, act, lengths), self.input_stats)

    # ---- inference on (new) data -----------------------------------------------------------
    def log_likelihood(self, obs, act=None, lengths=None):
        """Per-sequence ``log p(x, u | theta)``: (N,)."""
        d = self._design(obs, act, lengths)
        return np.asarray(_log_joint(self.spec, self.params, d))

    def smoother(self, obs, act=None, lengths=None) -> inference.Posterior:
        """Posterior marginals of the regimes (``smoothed (N,T,K)``, ``pairwise``...)."""
        d = self._design(obs, act, lengths)
        return inference.smoother_batch(*_potentials(self.spec, self.params, d), d.lengths)

    def filter(self, obs, act=None, lengths=None) -> inference.FilterResult:
        d = self._design(obs, act, lengths)
        return inference.filter_batch(*_potentials(self.spec, self.params, d), d.lengths)

    def most_likely_states(self, obs, act=None, lengths=None):
        """Viterbi paths (N, T), -1 at padding."""
        d = self._design(obs, act, lengths)
        return np.asarray(inference.viterbi_batch(*_potentials(self.spec, self.params, d),
                                                  d.lengths))

    # ---- forecasting -----------------------------------------------------------------------
    def forecast(self, obs, act=None, horizon: int = 1, mode: str = "mode", lengths=None,
                 clip: float | None = 1.0, bounds=None):
        """(N, T, H, D) forecasts; ``[n, t, h-1]`` predicts ``x_{t+h}`` from the belief at t
        (see :mod:`hybrid_ppl.forecast`). ``mode``: "mode" (paper) or "mean". ``clip``: forecast
        states stay in the training range widened by this fraction of it (None: unbounded).
        ``bounds``: ``(low (D,), high (D,)[, periodic (D,)])``, a box known about the system
        that forecast states stay in as well, periodic columns wrapped (e.g.
        :func:`hybrid_ppl.envs.limits`; None: none)."""
        return self._forecast(self._design(obs, act, lengths), horizon, mode, clip, bounds)

    def _forecast(self, d, horizon, mode, clip, bounds=None):
        if mode not in ("mode", "mean"):
            raise ValueError(f"mode: expected 'mode' or 'mean', got {mode!r}")
        clip = _forecast.check_clip(clip)
        bounds = _forecast.check_bounds(bounds, self.spec.obs_dim)
        if not is_int(horizon, 1):
            raise ValueError(f"horizon: expected an integer >= 1, got {horizon!r}")
        first = self.spec.dynamics.lags - 1  # the first start a forecast can condition on
        longest = int(np.max(np.asarray(d.lengths)))
        if horizon > longest - 1 - first:
            raise ValueError(f"horizon: {horizon} steps ahead leaves no forecast target in "
                             f"sequences of at most {longest} steps (lags "
                             f"{self.spec.dynamics.lags})")
        return np.asarray(_forecast.forecast_design(self.spec, self.params, d, int(horizon), mode,
                                                    clip, bounds))

    def nmse(self, obs, act=None, horizons=(1,), mode: str = "mode", lengths=None,
             clip: float | None = 1.0, bounds=None):
        """Protocol NMSE averaged over sequences: ``{h: value}`` (``clip``, ``bounds`` as
        :meth:`forecast`)."""
        horizons = _forecast.check_horizons(horizons)
        d = self._design(obs, act, lengths)
        pred = self._forecast(d, max(horizons), mode, clip, bounds)
        return _forecast.mean_nmse(d.obs, pred, d.lengths, horizons, self.spec.dynamics.lags - 1)

    # ---- generation ------------------------------------------------------------------------
    def sample(self, seed: int, num_steps: int, num_sequences: int = 1, act=None):
        """Draw ``(states (N,T), obs (N,T,D), act (N,T,U))`` from the model. Open loop: ``act``
        (N,T,U) is required when U > 0. Closed loop: actions are drawn from the controllers
        (``act`` may give the first M conditioned actions)."""
        spec = self.spec
        for name, value, low in (("seed", seed, 0), ("num_steps", num_steps, 1),
                                 ("num_sequences", num_sequences, 1)):
            if not is_int(value, low):
                raise ValueError(f"{name}: expected an integer >= {low}, got {value!r}")
        N, T, U = int(num_sequences), int(num_steps), spec.act_dim
        if act is None:
            if U and spec.controls is None:
                raise ValueError("act: an open-loop model with inputs needs the actions to sample")
            act = np.zeros((N, T, U))
        act = np.asarray(act, dtype=np.float64)
        if act.shape != (N, T, U):
            raise ValueError(f"act: expected shape {(N, T, U)}, got {act.shape}")
        if not np.all(np.isfinite(act)):
            raise ValueError("act: expected finite actions, got NaN or infinite entries")
        keys = jax.random.split(jax.random.key(seed), N)
        return tuple(np.asarray(a) for a in _sample(spec, self.params, self.input_stats, keys,
                                                    jnp.asarray(act)))

    # ---- views, persistence, ArviZ ---------------------------------------------------------
    def dynamics_matrices(self) -> dict:
        """``A (K, L, D, P)`` (``P = D``; with angles, on the embedded state, ``RARHMM.embed``),
        ``B (K, D, U)``, ``c (K, D)`` and the noise covariance."""
        out = self.spec.dynamics.matrices(self.params, self.spec.obs_dim, self.spec.act_dim,
                                          in_dim=self.spec.feature_dim)
        return {k: np.asarray(v) for k, v in out.items()} | {
            "cov": np.asarray(self.spec.dynamics.covariance(self.params))
        }

    def controllers(self) -> dict:
        """The closed-loop model's local controllers ``u = K phi(x_t) + sum_m H_m x_{t-m} + k``:
        ``K (K, U, P)``, ``H (K, M, U, D)``, ``k (K, U)``, ``Sigma (K, U, U)``."""
        if self.spec.controls is None:
            raise ValueError("controllers: this model is open loop (spec.controls is None)")
        out = self.spec.controls.matrices(self.params, self.spec.obs_dim)
        return {k: np.asarray(v) for k, v in out.items()}

    def save(self, path) -> None:
        """npz with every parameter (bit-exact), the history and the spec as JSON.

        The library's classes are stored by name, any other (a subclass of a component or a
        prior) by its import path ``module:qualname``, which :meth:`load` imports: such a class
        must be importable by that name (not local to a function; one defined in a notebook or
        script loads only where it is defined again), and every dataclass field of the spec a
        JSON value (number, string, bool, None, tuple); a ``ValueError`` says which is not."""
        arrays = {f"param:{k}": np.asarray(v) for k, v in self.params.items()}
        arrays.update({f"input_stats:{k}": np.asarray(v)
                       for k, v in self.input_stats._asdict().items()})
        spec = _to_json(self.spec)  # raises (before writing) on what a file cannot hold
        if main := _main_classes(spec):
            warnings.warn(f"save: {', '.join(main)} defined in __main__ (a script or a "
                          "notebook): the file loads only where they are defined again before "
                          f"FitResult.load; to load it anywhere, {_LOADABLE}", UserWarning,
                          stacklevel=2)
        meta = {"spec": spec, "method": self.method, "converged": self.converged,
                "seconds": self.seconds, "format": _FORMAT}
        with open(path, "wb") as f:  # exactly this path (np.savez would append .npz)
            np.savez(f, history=self.history, meta=json.dumps(meta),
                     objectives=np.asarray([] if self.objectives is None else self.objectives),
                     **arrays)

    @classmethod
    def load(cls, path) -> FitResult:
        """Inverse of :meth:`save` (bit-exact, float64). Imports the modules that define the
        spec's classes outside this library (only dataclasses are built from a file)."""
        require_x64()
        with np.load(path, allow_pickle=False) as f:
            meta = json.loads(str(f["meta"]))
            if meta.get("format") != _FORMAT:
                raise ValueError(f"path: {path} holds format {meta.get('format')!r}, this "
                                 f"library reads {_FORMAT!r}")
            params = {k[len("param:"):]: jnp.asarray(f[k]) for k in f.files
                      if k.startswith("param:")}
            loc = jnp.asarray(f["input_stats:loc"])
            inf = jnp.full(loc.shape, jnp.inf)  # files from before the range was stored
            stats = Standardization(
                loc, jnp.asarray(f["input_stats:scale"]),
                *(jnp.asarray(f[f"input_stats:{k}"]) if f"input_stats:{k}" in f.files else s
                  for k, s in (("low", -inf), ("high", inf))))
            spec = _from_json(meta["spec"])
            _check_shapes(spec, params, path)
            return cls(spec=spec, params=params, history=f["history"],
                       method=meta["method"], converged=meta["converged"],
                       seconds=meta["seconds"], objectives=f["objectives"],
                       input_stats=stats)

    def to_arviz(self):
        """The point estimate as an ArviZ ``DataTree`` (chain=1, draw=1) with named dims."""
        draws = {k: np.asarray(v)[None, None] for k, v in self.params.items()}
        tree = to_datatree(self.spec, draws)
        tree.attrs.update(method=self.method, objective=self.objective)
        return tree


def _check_shapes(spec: RARHMM, params: dict, path) -> None:
    """A ValueError naming the file where a stored parameter's shape is not the spec's (a file
    written for another shape of the model, e.g. before its angles were seen on the circle)."""
    want = jax.eval_shape(spec.init_params, jax.random.key(0))
    for name, value in params.items():
        if name in want and tuple(value.shape) != tuple(want[name].shape):
            raise ValueError(f"path: {path} stores {name!r} with shape {tuple(value.shape)}, but "
                             f"its spec's parameter has shape {tuple(want[name].shape)} (written "
                             "by another version of the library?)")


def to_datatree(spec: RARHMM, draws: dict, groups: dict | None = None):
    """ArviZ ``DataTree`` from ``draws {site: (chain, draw, ...)}`` with named dims; ``groups``
    adds e.g. ``sample_stats`` or ``log_likelihood`` (``{"trajectory": (chain, draw,
    sequence)}``, named after the model's per-sequence factor site).
    Site names are made DataTree-safe; ``attrs["sites"]`` maps them back."""
    import arviz as az

    post = {_var_name(k): np.asarray(v) for k, v in draws.items()}
    sizes = {"state": spec.num_states}  # a named dim has one size across sites
    dims = {}
    for k, v in draws.items():
        shape = np.shape(v)[2:]
        named = _dims(k, shape)
        if any(sizes.setdefault(n, s) != s for n, s in zip(named, shape, strict=True)):
            named = _generic_dims(k, shape)  # e.g. a user's site that reuses a known name
        dims[_var_name(k)] = named
    dims["trajectory"] = ["sequence"]
    dims["relabel_permutation"] = ["state"]  # sample_stats of a relabelled fit_nuts run
    tree = az.from_dict({"posterior": post, **(groups or {})}, dims=dims,
                        coords={"state": np.arange(spec.num_states)})
    tree.attrs["sites"] = json.dumps({_var_name(k): k for k in draws})
    return tree


def _var_name(site: str) -> str:
    """NumPyro site name -> a DataTree variable name ('/' is reserved there)."""
    return site.replace("/", "__").replace(".", "_")


def _dims(site: str, shape) -> list[str]:
    """Named dims of a site's value (no chain/draw axes); sites this table does not know (e.g.
    a user's prior's extra sites), or whose number of dims differs from its entry, get generic
    ``{site}_dim_{i}`` names."""
    named = site_dims(site)  # declared by the component that owns the site
    if named is not None and len(named) == len(shape):
        return list(named)
    return _generic_dims(site, shape)


def _generic_dims(site: str, shape) -> list[str]:
    return [f"{_var_name(site)}_dim_{i}" for i in range(len(shape))]


def regime_axes(site: str, ndim: int) -> tuple[int, ...]:
    """The axes of a site's value (``ndim`` dims, no chain/draw axes) that index regimes: those
    :func:`to_datatree` names ``state`` or ``state_to``. A relabelling of the regimes permutes
    exactly these axes (``tests/test_relabel.py`` checks that this leaves the log density of
    every kind of spec unchanged)."""
    return tuple(i for i, name in enumerate(_dims(site, (None,) * ndim)) if name in REGIME_DIMS)


@partial(jax.jit, static_argnums=0)
def _potentials(spec, params, d):
    return spec.potentials(params, d)


@partial(jax.jit, static_argnums=0)
def _log_joint(spec, params, d):
    return spec.log_joint(params, d)


@partial(jax.jit, static_argnums=0)
def _sample(spec: RARHMM, params, input_stats, keys, act):
    """Ancestral sampling by :meth:`RARHMM.step` / :meth:`RARHMM.action`, vmapped over
    sequences (one key per sequence); act (N, T, U)."""
    D, L = spec.obs_dim, spec.dynamics.lags
    M = spec.controls.lags if spec.controls is not None else 0
    W = max(L, M, 1)

    def one(key, act):
        T = act.shape[0]

        def step(carry, inp):
            hist, z_prev, u_prev = carry  # hist (W, D) newest first: x_{t-1}, ...
            t, u_given, k = inp
            k_z, k_x, k_u = jax.random.split(k, 3)
            s = spec.step(params, hist, u_prev, input_stats, t)
            z = jax.random.categorical(k_z, s.log_trans[z_prev]).astype(jnp.int32)
            x = spec.wrap(spec.emission(params, s.mean[z], s.cov[z], t).sample(k_x))
            u = u_given
            if spec.controls is not None:
                mean, cov = spec.action(params, x, hist)
                u_draw = jax.random.multivariate_normal(k_u, mean[z], cov[z])
                u = jnp.where(t >= M, u_draw, u_given)
            hist = jnp.concatenate([x[None], hist[:-1]])
            return (hist, z, u), (z, x, u)

        steps = jax.random.split(key, T)
        carry = (jnp.zeros((W, D)), jnp.zeros((), jnp.int32), jnp.zeros(act.shape[-1]))
        _, out = jax.lax.scan(step, carry, (jnp.arange(T), act, steps))
        return out

    return jax.vmap(one)(keys, act)


# ---- spec (de)serialisation ------------------------------------------------------------------
# The library's classes are stored by name (the format's first form); any other class -- a user's
# subclass of a component or prior -- by its import path "module:qualname", imported on load.
_CLASSES = {c.__name__: c for c in (
    RARHMM, components.AutoRegressive, components.InitialState, components.GaussianRegression,
    components.LinearFeedback, components.Stationary, components.Recurrent,
)}
_JSON_SCALARS = (type(None), bool, int, float, str)
_LOADABLE = ("define it at the top level of an importable module (a .py file on the Python "
             "path, not a notebook or a function body) and import it from there")


def _class_ref(cls, where: str) -> str:
    if _CLASSES.get(cls.__name__) is cls:
        return cls.__name__
    ref = f"{cls.__module__}:{cls.__qualname__}"
    if "<locals>" in cls.__qualname__ or _resolve(cls.__module__, cls.__qualname__) is not cls:
        raise ValueError(f"{where}: the class {ref} cannot be imported by name, so a saved "
                         f"FitResult could not be loaded; {_LOADABLE}")
    return ref


def _main_classes(obj) -> list[str]:
    """The classes of a JSON spec that were defined in ``__main__``."""
    if isinstance(obj, dict):
        own = [obj["__class__"]] if str(obj.get("__class__", "")).startswith("__main__:") else []
        return own + [c for v in obj.values() for c in _main_classes(v)]
    if isinstance(obj, list):
        return [c for v in obj for c in _main_classes(v)]
    return []


def _resolve(module: str, qualname: str):
    """The object ``module:qualname`` names, or None where it cannot be imported."""
    try:
        obj = importlib.import_module(module)
    except ImportError:
        return None
    for part in qualname.split("."):
        obj = getattr(obj, part, None)
    return obj


def _to_json(obj, where: str = "spec"):
    """A spec (frozen dataclasses of JSON scalars and tuples) as JSON; ``where`` names the field
    for error messages."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {"__class__": _class_ref(type(obj), where),
                **{f.name: _to_json(getattr(obj, f.name), f"{where}.{f.name}")
                   for f in dataclasses.fields(obj) if f.init}}
    if isinstance(obj, tuple) and not hasattr(obj, "_fields"):
        return {"__tuple__": [_to_json(v, f"{where}[{i}]") for i, v in enumerate(obj)]}
    if isinstance(obj, np.generic) and isinstance(obj.item(), _JSON_SCALARS):
        return obj.item()
    if isinstance(obj, _JSON_SCALARS):
        return obj
    raise ValueError(f"{where}: a {type(obj).__module__}.{type(obj).__qualname__} cannot be "
                     "saved; FitResult.save stores the spec as JSON, so every field of a "
                     "component must be a number, string, bool, None, tuple or a dataclass of "
                     "those. Build the object from such fields inside the component's methods "
                     "(e.g. a distribution from its parameters in `sample`), or make it a class "
                     "attribute rather than a dataclass field")


def _from_json(obj, where: str = "spec"):
    if isinstance(obj, dict) and "__class__" in obj:
        cls = _load_class(obj["__class__"], where)
        return cls(**{k: _from_json(v, f"{where}.{k}") for k, v in obj.items()
                      if k != "__class__"})
    if isinstance(obj, dict) and "__tuple__" in obj:
        return tuple(_from_json(v, f"{where}[{i}]") for i, v in enumerate(obj["__tuple__"]))
    return obj


def _load_class(ref: str, where: str):
    if ":" not in ref:
        if ref not in _CLASSES:
            raise ValueError(f"{where}: unknown class {ref!r} (this library stores "
                             f"{sorted(_CLASSES)} by name and any other class as module:qualname)")
        return _CLASSES[ref]
    module, qualname = ref.split(":", 1)
    cls = _resolve(module, qualname)
    if cls is None:
        if module == "__main__":
            hint = (f"it was defined in a script or a notebook (__main__): define {qualname} "
                    f"there before loading; to make such files loadable anywhere, {_LOADABLE}")
        else:
            hint = f"check that {module} is importable here and still defines {qualname}"
        raise ValueError(f"{where}: the file's class {ref} cannot be imported ({hint})")
    # only dataclasses are built from a file's fields (the file names what gets imported)
    if not (isinstance(cls, type) and dataclasses.is_dataclass(cls)):
        raise ValueError(f"{where}: {ref} is not a dataclass, so it is not a spec component")
    return cls


def _transitions_kind(transitions) -> str:
    """``neural (24,)``, ``polynomial degree 2``, ``linear``, ``stationary``, ``sticky``; a user's
    subclass is named too."""
    if isinstance(transitions, components.Recurrent):
        kind = transitions.kind
        if kind == "neural":
            kind += f" {tuple(transitions.hidden)}"
        elif kind == "polynomial":
            kind += f" degree {transitions.degree}"
    elif isinstance(transitions, components.Stationary):
        kind = "sticky" if transitions.stickiness else "stationary"
    else:
        return type(transitions).__name__
    own = type(transitions) in (components.Recurrent, components.Stationary)
    return kind if own else f"{type(transitions).__name__} ({kind})"
