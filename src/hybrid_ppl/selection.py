"""Model selection: compare fitted models (e.g. over the number of regimes K) on the same data.

:func:`compare_models` scores each fit by

* ``train_loglik``: ``sum_n log p(x_n, u_n | theta_MAP)`` on the training sequences;
* ``test_loglik_per_step``: the held-out ``sum_n log p(x_n, u_n | theta_MAP)`` divided by the
  number of held-out time steps (higher is better);
* ``bic = k log n - 2 train_loglik`` (lower is better) at the point estimate, with
  ``n`` = the number of observed **time steps** (sum of the training sequence lengths) and
  ``k`` = ``num_free``, the dimension of the model's unconstrained parameter space (every site
  of ``spec.model``, the initial state included; a simplex of K entries counts K-1, a D x D
  covariance D(D+1)/2). The softmax link's redundancy (a shift of a row of logits) is not
  subtracted. The point estimate is the MAP (EM), not the maximum likelihood, so this is BIC
  evaluated at the MAP;
* with a posterior (the ``DataTree`` of :func:`~hybrid_ppl.fit.fit_nuts` on the *training*
  data): PSIS-LOO (``az.loo``) and WAIC over **sequences** (the ``log_likelihood/trajectory``
  group: leave one sequence out), both as expected log predictive density (elpd, higher is
  better), with their standard errors, effective numbers of parameters and LOO's worst Pareto k
  (above ~0.7 the LOO estimate is unreliable; with few long sequences it often is). ArviZ 1.x
  has no WAIC, so it is computed here (Watanabe; Vehtari, Gelman & Gabry 2017).

``num_params`` is :attr:`FitResult.num_params` (the paper's count, without the initial state).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass

import numpy as np
from scipy.special import logsumexp

from .fit.result import FitResult

CRITERIA = {  # name -> (attribute, higher is better)
    "test_loglik_per_step": ("test_loglik_per_step", True),
    "bic": ("bic", False),
    "loo": ("loo", True),
    "waic": ("waic", True),
}


@dataclass(frozen=True)
class ModelScore:
    """One row of a :class:`Comparison` (see the module docstring for each criterion)."""

    name: str
    num_states: int
    num_params: int
    num_free: int
    train_steps: int
    train_loglik: float
    test_loglik_per_step: float | None
    bic: float
    loo: float | None = None
    loo_se: float | None = None
    p_loo: float | None = None
    pareto_k_max: float | None = None
    waic: float | None = None
    waic_se: float | None = None
    p_waic: float | None = None


@dataclass(frozen=True)
class Comparison:
    """Rows of :func:`compare_models`, in the order of the ``fits`` given."""

    rows: tuple[ModelScore, ...]

    def __getitem__(self, name: str) -> ModelScore:
        for r in self.rows:
            if r.name == name:
                return r
        raise KeyError(name)

    def to_dicts(self) -> list[dict]:
        return [asdict(r) for r in self.rows]

    def best(self, criterion: str) -> str:
        """The name of the best model by ``criterion`` (a key of :data:`CRITERIA`)."""
        attr, higher = _criterion(criterion)
        scored = [(getattr(r, attr), r.name) for r in self.rows if getattr(r, attr) is not None]
        if not scored:
            raise ValueError(f"criterion: no model has a {criterion!r} score (LOO and WAIC "
                             f"need a posterior, the held-out score test data)")
        return (max if higher else min)(scored)[1]

    def to_markdown(self, digits: int = 2) -> str:
        """A markdown table, the best value of each criterion in bold."""
        cols = ["name", "num_states", "num_params", "num_free", "train_loglik",
                "test_loglik_per_step", "bic", "loo", "loo_se", "p_loo", "pareto_k_max",
                "waic", "waic_se"]
        cols = [c for c in cols if any(getattr(r, c) is not None for r in self.rows)]
        best = {CRITERIA[c][0]: self.best(c) for c in CRITERIA
                if any(getattr(r, CRITERIA[c][0]) is not None for r in self.rows)}

        def cell(r, c):
            v = getattr(r, c)
            s = "—" if v is None else (f"{v:.{digits}f}" if isinstance(v, float) else str(v))
            return f"**{s}**" if best.get(c) == r.name else s

        lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
        lines += ["| " + " | ".join(cell(r, c) for c in cols) + " |" for r in self.rows]
        return "\n".join(lines) + "\n"

    def plot(self, path=None):
        """See :func:`plot_comparison`."""
        return plot_comparison(self, path)


def compare_models(fits: Mapping, obs, act=None, *, test_obs=None, test_act=None,
                   lengths=None, test_lengths=None) -> Comparison:
    """Score fitted models on the same training (and held-out) data.

    Args:
        fits: ``{name: FitResult}`` or ``{name: (FitResult, DataTree)}``, the DataTree a
            :func:`~hybrid_ppl.fit.fit_nuts` posterior of that model on the training data
            (adds LOO and WAIC over its sequences).
        obs, act, lengths: the training sequences the models were fitted to (as
            :meth:`RARHMM.batch` takes them; ``obs`` may be a Dataset, whose ``act`` is used).
        test_obs, test_act, test_lengths: held-out sequences (optional).

    Returns a :class:`Comparison` (``to_markdown()``, ``best(criterion)``, ``plot()``).
    """
    if not isinstance(fits, Mapping) or not fits:
        raise ValueError("fits: expected a non-empty dict {name: FitResult or (FitResult, "
                         "DataTree)}")
    obs, act = _unpack("obs", obs, act)
    if test_obs is not None:
        test_obs, test_act = _unpack("test_obs", test_obs, test_act)
    rows = []
    for name, value in fits.items():
        fit, tree = value if isinstance(value, tuple) and len(value) == 2 else (value, None)
        if not isinstance(fit, FitResult):
            raise ValueError(f"fits: {name!r} is a {type(value).__name__}, expected a FitResult "
                             f"or a (FitResult, DataTree) pair")
        train = fit.spec.batch(obs, fit_act(fit, act), lengths)
        n = int(np.sum(np.asarray(train.lengths)))
        ll = float(np.sum(fit.log_likelihood(obs, fit_act(fit, act), lengths)))
        k = num_free_params(fit.spec)
        row = dict(name=str(name), num_states=fit.spec.num_states, num_params=fit.num_params,
                   num_free=k, train_steps=n, train_loglik=ll, bic=k * math.log(n) - 2.0 * ll,
                   test_loglik_per_step=None)
        if test_obs is not None:
            b = fit.spec.batch(test_obs, fit_act(fit, test_act), test_lengths)
            row["test_loglik_per_step"] = float(
                np.sum(fit.log_likelihood(test_obs, fit_act(fit, test_act), test_lengths))
                / np.sum(np.asarray(b.lengths)))
        if tree is not None:
            row.update(posterior_scores(tree, num_sequences=train.obs.shape[0], name=name))
        rows.append(ModelScore(**row))
    return Comparison(tuple(rows))


def posterior_scores(tree, num_sequences: int | None = None, name="tree") -> dict:
    """PSIS-LOO and WAIC over sequences from ``tree["log_likelihood"]["trajectory"]``
    ``(chain, draw, sequence)``: ``{loo, loo_se, p_loo, pareto_k_max, waic, waic_se, p_waic}``
    (elpd scale)."""
    import arviz as az

    try:
        ll = np.asarray(tree["log_likelihood"]["trajectory"].values, dtype=float)
    except (KeyError, TypeError) as e:
        raise ValueError(f"fits: the DataTree of {name!r} has no log_likelihood/trajectory "
                         f"(expected a fit_nuts result)") from e
    if ll.ndim != 3 or (num_sequences is not None and ll.shape[2] != num_sequences):
        raise ValueError(f"fits: the DataTree of {name!r} has log likelihoods of shape "
                         f"{ll.shape}, expected (chain, draw, {num_sequences}) for the training "
                         f"sequences")
    if not np.all(np.isfinite(ll)):
        raise ValueError(f"fits: the DataTree of {name!r} has non-finite log likelihoods")
    if ll.shape[0] * ll.shape[1] < 25:  # PSIS fits its tail to min(S / 5, 3 sqrt(S)) >= 5 draws
        raise ValueError(f"fits: the DataTree of {name!r} has {ll.shape[0] * ll.shape[1]} "
                         "posterior draws; PSIS-LOO needs at least 25")
    loo = az.loo(tree, var_name="trajectory")
    return {"loo": float(loo.elpd), "loo_se": float(loo.se), "p_loo": float(loo.p),
            "pareto_k_max": float(np.max(np.asarray(loo.pareto_k))), **waic(ll)}


def waic(log_lik) -> dict:
    """WAIC from pointwise log likelihoods ``(chain, draw, n)``: ``{waic: elpd_waic, waic_se,
    p_waic}`` with ``elpd_waic = sum_i [log mean_s p(y_i | theta_s) - var_s log p(y_i |
    theta_s)]``."""
    ll = np.asarray(log_lik, dtype=float)
    ll = ll.reshape(-1, ll.shape[-1])  # (S, n)
    S, n = ll.shape
    if S < 2:
        raise ValueError(f"log_lik: WAIC needs at least 2 draws, got {S}")
    lppd = logsumexp(ll, axis=0) - math.log(S)
    p = np.var(ll, axis=0, ddof=1)
    elpd = lppd - p
    return {"waic": float(elpd.sum()), "waic_se": float(math.sqrt(n * np.var(elpd))),
            "p_waic": float(p.sum())}


def num_free_params(spec) -> int:
    """Dimension of the unconstrained parameter space of ``spec.model`` (BIC's k): every site,
    a simplex of K counting K-1 and a D x D covariance D(D+1)/2 (NumPyro's ``biject_to``)."""
    import jax
    import numpyro
    from numpyro.distributions.transforms import biject_to

    sites = []

    def trace():  # shapes only: traced abstractly, nothing is sampled or compiled
        with numpyro.handlers.trace() as tr, numpyro.handlers.seed(rng_seed=0):
            spec.sample_params(spec.unit_pooled())
        sites.extend((s["fn"].support, s["value"].shape) for s in tr.values()
                     if s["type"] == "sample")
        return 0.0

    jax.eval_shape(trace)
    return sum(int(np.prod(biject_to(support).inverse_shape(shape)))
               for support, shape in sites)


def plot_comparison(comparison: Comparison, path=None):
    """Criteria against K (or against the model names when K repeats): held-out log-likelihood
    per step, BIC and, when present, LOO and WAIC with their standard errors. Headless
    (``matplotlib.figure.Figure``, no pyplot); written to ``path`` when given. Returns the
    figure."""
    from matplotlib.figure import Figure

    if not isinstance(comparison, Comparison):
        raise ValueError(f"comparison: expected a Comparison, got {type(comparison).__name__}")
    rows = comparison.rows
    ks = [r.num_states for r in rows]
    by_k = len(set(ks)) == len(ks)
    order = np.argsort(ks) if by_k else np.arange(len(rows))
    rows = [rows[i] for i in order]
    x = [r.num_states for r in rows] if by_k else list(range(len(rows)))
    panels = [("held-out log-lik / step", "test_loglik_per_step", None),
              ("BIC (lower is better)", "bic", None),
              ("elpd (higher is better)", "loo", "loo_se")]
    panels = [p for p in panels if any(getattr(r, p[1]) is not None for r in rows)]
    fig = Figure(figsize=(3.4 * len(panels), 3.0))
    axes = fig.subplots(1, len(panels), squeeze=False)[0]
    for ax, (title, attr, err) in zip(axes, panels, strict=True):
        series = [(attr, err, "PSIS-LOO")] + ([("waic", "waic_se", "WAIC")] if attr == "loo"
                                              else [])
        for a, e, label in series:
            pts = [(xi, getattr(r, a), getattr(r, e) if e else None)
                   for xi, r in zip(x, rows, strict=True) if getattr(r, a) is not None]
            if not pts:
                continue
            xs, ys, es = zip(*pts, strict=True)
            ax.errorbar(xs, ys, yerr=None if es[0] is None else es, marker="o", capsize=3,
                        label=label if attr == "loo" else None)
        ax.set_title(title, fontsize=9)
        ax.set_xticks(x, [str(v) for v in x] if by_k else [r.name for r in rows])
        ax.set_xlabel("regimes K" if by_k else "model")
        ax.grid(True, alpha=0.3)
        if attr == "loo":
            ax.legend(fontsize=7)
    fig.tight_layout()
    if path is not None:
        fig.savefig(path, dpi=120)
    return fig


# ---- helpers -----------------------------------------------------------------------------------
def fit_act(fit: FitResult, act):
    """A model without inputs takes no actions (so a Dataset's empty act is dropped)."""
    if fit.spec.act_dim == 0 and act is not None and np.size(act) == 0:
        return None
    return act


def _unpack(name: str, obs, act):
    if hasattr(obs, "obs") and hasattr(obs, "act"):
        if act is not None:
            raise ValueError(f"{name}: a Dataset brings its own actions; pass act=None")
        return obs, None  # each model's batch takes it (a ball's zero actions dropped)
    if obs is None:
        raise ValueError(f"{name}: expected sequences, got None")
    return obs, act


def _criterion(criterion: str):
    if criterion not in CRITERIA:
        raise ValueError(f"criterion: expected one of {sorted(CRITERIA)}, got {criterion!r}")
    return CRITERIA[criterion]


__all__ = ["CRITERIA", "Comparison", "ModelScore", "compare_models", "num_free_params",
           "plot_comparison", "posterior_scores", "waic"]
