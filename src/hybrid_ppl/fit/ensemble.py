"""An equal-weight ensemble of fits, e.g. EM from several k-means seeds.

EM finds one mode of a multimodal posterior, and which one depends on the initialisation: on
the pendulum, fits from four seeds of the same data forecast 2-4x apart at h = 25, with no
relation to their training objectives (benchmarks/README.md). Keeping all of them, and
forecasting with their mean, is the posterior-predictive mean under an equal mixture of the
modes found:

    p(x | data) ~ (1 / M) sum_m p(x | theta_m),    forecast = (1 / M) sum_m forecast_m

It has M times the parameters of one fit.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax.numpy as jnp
import numpy as np
from scipy.special import logsumexp

from .. import forecast as _forecast
from ..data import Box, is_int
from ..model import RARHMM
from .result import FitResult


@dataclass(frozen=True)
class Ensemble:
    """``members``: fits of models with the same observation, action and lag dimensions."""

    members: tuple[FitResult, ...]

    def __post_init__(self):
        members = tuple(self.members) if isinstance(self.members, list | tuple) else ()
        if not members or not all(isinstance(m, FitResult) for m in members):
            raise ValueError("members: expected a non-empty list of FitResults, got "
                             f"{self.members!r:.80}")
        key = {(m.spec.obs_dim, m.spec.act_dim, m.spec.dynamics.lags) for m in members}
        if len(key) > 1:
            raise ValueError("members: every fit must have the same (obs_dim, act_dim, lags), "
                             f"got {sorted(key)}")
        object.__setattr__(self, "members", members)

    def __len__(self) -> int:
        return len(self.members)

    @property
    def num_params(self) -> int:
        return sum(m.num_params for m in self.members)

    @property
    def converged(self) -> bool:
        """Whether every member's fit converged."""
        return all(m.converged for m in self.members)

    def log_likelihood(self, obs, act=None, lengths=None):
        """Per-sequence log-likelihood of the mixture, ``log (1/M) sum_m p(x, u | theta_m)``:
        (N,)."""
        ll = np.stack([m.log_likelihood(obs, act, lengths) for m in self.members])
        return logsumexp(ll, axis=0) - np.log(len(self.members))

    def forecast(self, obs, act=None, horizon: int = 1, mode: str = "mode", lengths=None,
                 clip: float | None = 1.0, bounds=None):
        """(N, T, H, D): the mean of the members' :meth:`FitResult.forecast`, circular in the
        periodic columns of ``bounds`` and in the spec's ``angles`` (:meth:`Box.mean`)."""
        pred = np.stack([m.forecast(obs, act, horizon, mode, lengths, clip, bounds)
                         for m in self.members])
        box = self._circle(_forecast.check_bounds(bounds, self.members[0].spec.obs_dim))
        return pred.mean(0) if box is None else np.asarray(box.mean(pred, axis=0))

    def _circle(self, box: Box | None) -> Box | None:
        """``box`` with the spec's angles (``[-pi, pi)``, unless the box has a period of its
        own there) among its periodic columns: the box whose periodic columns the mean
        forecast is circular in."""
        spec = self.members[0].spec
        if not spec.angles:
            return box
        ang = spec.angle_box
        if box is None:
            return ang
        own = np.zeros(spec.obs_dim, bool) if box.periodic is None else np.asarray(box.periodic)
        new = np.asarray(ang.periodic) & ~own
        return Box(jnp.where(new, ang.low, box.low), jnp.where(new, ang.high, box.high),
                   jnp.asarray(new | own))

    def nmse(self, obs, act=None, horizons=(1,), mode: str = "mode", lengths=None,
             clip: float | None = 1.0, bounds=None):
        """Protocol NMSE of the mean forecast, averaged over sequences: ``{h: value}``."""
        horizons = _forecast.check_horizons(horizons)
        spec = self.members[0].spec
        b = spec.batch(obs, act, lengths)  # the targets; each member builds its own design
        pred = self.forecast(obs, act, max(horizons), mode, lengths, clip, bounds)
        return _forecast.mean_nmse(b.obs, pred, b.lengths, horizons, spec.dynamics.lags - 1)


def fit_ensemble(spec: RARHMM, obs, act=None, *, members: int = 4, seed: int = 0,
                 **fit_kwargs) -> Ensemble:
    """Fit ``spec`` once per seed ``seed, ..., seed + members - 1`` (one start each; any other
    :meth:`RARHMM.fit` argument passes through) and keep every fit."""
    if not is_int(members, 1):
        raise ValueError(f"members: expected an integer >= 1, got {members!r}")
    if not is_int(seed, 0):
        raise ValueError(f"seed: expected an integer >= 0, got {seed!r}")
    if "restarts" in fit_kwargs:
        raise ValueError("restarts: an ensemble keeps every start; use members")
    return Ensemble(tuple(spec.fit(obs, act, seed=seed + m, **fit_kwargs)
                          for m in range(members)))
