"""Discrete transitions ``p(z_t = j | z_{t-1} = i, x_{t-1}, u_{t-1})`` (row i = from, j = to).

* :class:`Stationary` (the AR-HMM; ``stickiness > 0`` gives the sticky HMM) -- closed-form MAP.
* :class:`Recurrent` -- ``logits_ij = R_ij + g_j(v)`` with ``v`` the standardised ``[x, u]``
  and ``g`` linear, polynomial or a neural network (the paper's rAR-HMM: one hidden layer of 24
  units). The input-dependent term depends on the destination state only, as in the paper's code
  (its parameter counts match this form); its MAP is found by gradient steps (optax).

Every transitions object exposes ``sample`` (NumPyro sites), ``init``, ``log_trans`` and ``m_step``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpyro
import numpyro.distributions as dist
import optax
from numpyro.contrib.module import random_flax_module
from numpyro.infer.util import log_density

from .features import monomials, num_monomials


class TransitionStats(NamedTuple):
    """Sufficient statistics of the transition M-step, from the pairwise marginals xi:
    ``total (K, K)`` = sum_t xi_t, ``into (N, T-1, K)`` = sum_i xi_t[i, :] (= p(z_{t+1})),
    ``out_of (N, T-1, K)`` = sum_j xi_t[:, j] (= p(z_t) where a transition follows)."""

    total: jax.Array
    into: jax.Array
    out_of: jax.Array


# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Stationary:
    """``P ~ prod_i Dirichlet(concentration + stickiness e_i)``; site ``trans_probs (K, K)``."""

    concentration: float = 2.0
    stickiness: float = 0.0

    stationary = True

    def __post_init__(self):
        if not (self.concentration >= 1.0 and self.stickiness >= 0.0):
            raise ValueError(
                "concentration/stickiness: expected concentration >= 1 and stickiness >= 0, got "
                f"{self.concentration}, {self.stickiness}"
            )

    def _alpha(self, K):
        return self.concentration + self.stickiness * jnp.eye(K)

    def sample(self, num_states: int, in_dim: int) -> dict:
        P = numpyro.sample("trans_probs", dist.Dirichlet(self._alpha(num_states)).to_event(1))
        return {"trans_probs": P}

    def init(self, key, num_states: int, in_dim: int) -> dict:
        K = num_states
        P = 0.9 * jnp.eye(K) + 0.1 / K if K > 1 else jnp.ones((1, 1))
        return {"trans_probs": P / P.sum(-1, keepdims=True)}

    def log_trans(self, params: dict, inputs):
        """(K, K) log transition matrix (inputs are ignored)."""
        return jnp.log(params["trans_probs"])

    def init_opt(self, params):
        return ()

    def m_step(self, params, opt_state, stats, inputs):
        """Closed form from the expected transition counts ``stats.total (K, K)``."""
        counts = stats.total + self._alpha(stats.total.shape[-1]) - 1.0
        return {"trans_probs": counts / counts.sum(-1, keepdims=True)}, opt_state


def Sticky(stickiness: float = 10.0, concentration: float = 2.0) -> Stationary:  # noqa: N802
    """Sticky stationary transitions (Dirichlet with extra mass ``stickiness`` on self-loops)."""
    return Stationary(concentration=concentration, stickiness=stickiness)


# --------------------------------------------------------------------------------------------
class _MLP(nn.Module):
    hidden: tuple[int, ...]
    out: int
    activation: str

    @nn.compact
    def __call__(self, v):
        act = getattr(nn, self.activation)
        for i, h in enumerate(self.hidden):
            v = act(nn.Dense(h, name=f"hidden_{i}")(v))
        return nn.Dense(self.out, name="out")(v)


@dataclass(frozen=True)
class Recurrent:
    """Input-driven transitions ``logits_ij(v) = R_ij + g_j(v)``.

    Args:
        kind: "linear", "polynomial" or "neural".
        degree: polynomial degree (kind="polynomial").
        hidden: hidden layer widths (kind="neural"); activation: a flax.linen activation name.
        logit_scale, weight_scale: prior std of R and of the input weights (Normal priors).
        num_steps, learning_rate, batch_size: Adam steps per M-step on mini-batches of
            ``batch_size`` transitions (``None``: full batch). The optimiser state carries over
            EM iterations, and a step that would lower the full objective is rejected, so EM
            stays monotone. Measured (benchmarks/README.md): 20 mini-batch steps of 256 cost
            about what 2 full-batch steps do and forecast 1.5-2x better at h = 25.
        loc, scale: input standardisation (set from the training data by ``fit``).
    """

    kind: str = "neural"
    degree: int = 2
    hidden: tuple[int, ...] = (24,)
    activation: str = "relu"
    logit_scale: float = 10.0
    weight_scale: float = 1.0
    num_steps: int = 20
    learning_rate: float = 1e-2
    batch_size: int | None = 256
    loc: tuple[float, ...] | None = None
    scale: tuple[float, ...] | None = None

    stationary = False

    def __post_init__(self):
        if self.kind not in ("linear", "polynomial", "neural"):
            raise ValueError(f"kind: expected linear, polynomial or neural, got {self.kind!r}")
        if self.kind == "polynomial" and not self.degree >= 1:
            raise ValueError(f"degree: expected >= 1, got {self.degree}")
        if self.kind == "neural" and not all(h >= 1 for h in self.hidden):
            raise ValueError(f"hidden: expected positive widths, got {self.hidden}")
        if self.num_steps < 1:
            raise ValueError(f"num_steps: expected >= 1, got {self.num_steps}")
        if self.batch_size is not None and self.batch_size < 1:
            raise ValueError(f"batch_size: expected None or >= 1, got {self.batch_size}")

    # ---- features -------------------------------------------------------------------------
    def standardize(self, v):
        if self.loc is None:
            return v
        return (v - jnp.asarray(self.loc)) / jnp.asarray(self.scale)

    def _num_features(self, in_dim):
        return num_monomials(in_dim, self.degree) if self.kind == "polynomial" else in_dim

    def _module(self, num_states):
        return _MLP(hidden=tuple(self.hidden), out=num_states, activation=self.activation)

    def _layers(self):
        return [f"hidden_{i}" for i in range(len(self.hidden))] + ["out"]

    # ---- NumPyro sites ----------------------------------------------------------------------
    def sample(self, num_states: int, in_dim: int) -> dict:
        K = num_states
        R = numpyro.sample(
            "trans_logits", dist.Normal(0.0, self.logit_scale).expand([K, K]).to_event(2)
        )
        out = {"trans_logits": R}
        if self.kind == "neural":
            net = random_flax_module(
                "trans_net", self._module(K), dist.Normal(0.0, self.weight_scale),
                input_shape=(in_dim,),
            )
            tree = net.args[0]
            out.update({f"trans_net/{lay}.{p}": v for lay in tree for p, v in tree[lay].items()})
        else:
            P = self._num_features(in_dim)
            out["trans_weights"] = numpyro.sample(
                "trans_weights", dist.Normal(0.0, self.weight_scale).expand([K, P]).to_event(2)
            )
        return out

    def init(self, key, num_states: int, in_dim: int) -> dict:
        K = num_states
        out = {"trans_logits": jnp.log(0.9 * jnp.eye(K) + 0.1 / K)}
        if self.kind == "neural":
            tree = self._module(K).init(key, jnp.zeros((in_dim,)))["params"]
            out.update({f"trans_net/{lay}.{p}": jnp.asarray(v, float)  # flax inits float32
                        for lay in tree for p, v in tree[lay].items()})
        else:
            P = self._num_features(in_dim)
            out["trans_weights"] = 0.01 * jax.random.normal(key, (K, P))
        return out

    def _g(self, params, inputs):
        lead = inputs.shape[:-1]
        return self._g_flat(params, inputs.reshape(-1, inputs.shape[-1])).reshape(lead + (-1,))

    def _g_flat(self, params, inputs):
        v = self.standardize(inputs)
        if self.kind == "neural":
            tree = {
                lay: {p: params[f"trans_net/{lay}.{p}"] for p in ("kernel", "bias")}
                for lay in self._layers()
            }
            return self._module(params["trans_logits"].shape[0]).apply({"params": tree}, v)
        feats = monomials(v, self.degree) if self.kind == "polynomial" else v
        return feats @ params["trans_weights"].T

    def log_trans(self, params: dict, inputs):
        """``inputs (..., P)`` = [x_{t-1}, u_{t-1}] -> (..., K, K) log transition matrices."""
        logits = params["trans_logits"] + self._g(params, inputs)[..., None, :]
        return jax.nn.log_softmax(logits, axis=-1)

    # ---- gradient M-step --------------------------------------------------------------------
    def _optimizer(self):
        return optax.adam(self.learning_rate)

    def init_opt(self, params):
        return self._optimizer().init(params)

    def expected_log_trans(self, params: dict, stats: TransitionStats, inputs):
        """``sum_t sum_ij pairwise[t,i,j] log_trans[t,i,j]`` from :class:`TransitionStats`,
        without forming the (T, K, K) array of log transition matrices."""
        total, into, out_of = stats
        R = params["trans_logits"]
        g = self._g(params, inputs)  # (..., K)
        g_max = jnp.max(g, -1, keepdims=True)
        r_max = jnp.max(R, -1)
        lse = (g_max + r_max + jnp.log(jnp.exp(g - g_max) @ jnp.exp(R - r_max[:, None]).T))
        return jnp.sum(R * total) + jnp.sum(g * into) - jnp.sum(out_of * lse)

    def m_step(self, params, opt_state, stats: TransitionStats, inputs):
        """``num_steps`` Adam steps on sum_t sum_ij pairwise * log_trans + log prior (full batch,
        or mini-batches of ``batch_size`` transitions cycling through a fixed shuffle, the
        data term rescaled to the full size); the result is kept only if it does not lower the
        full objective."""
        K, P = stats.total.shape[-1], inputs.shape[-1]
        into, out_of = stats.into.reshape(-1, K), stats.out_of.reshape(-1, K)
        flat_in = inputs.reshape(-1, P)
        M = flat_in.shape[0]
        B = M if self.batch_size is None else min(self.batch_size, M)
        order = jax.random.permutation(jax.random.key(0), M)  # a constant of the program

        def objective(p, idx=None):
            prior = log_density(lambda: self.sample(K, P), (), {}, p)[0]
            if idx is None:
                return self.expected_log_trans(p, stats, inputs) + prior
            linear = jnp.sum(p["trans_logits"] * stats.total)  # exact and cheap: not subsampled
            batch = TransitionStats(stats.total, into[idx], out_of[idx])
            data = self.expected_log_trans(p, batch, flat_in[idx]) - linear
            return linear + (M / B) * data + prior

        opt = self._optimizer()
        grad = jax.grad(lambda p, idx: -objective(p, idx))

        def step(carry, s):
            p, st = carry
            idx = None if B == M else order[(s * B + jnp.arange(B)) % M]
            updates, st = opt.update(grad(p, idx), st, p)
            return (optax.apply_updates(p, updates), st), None

        before = objective(params)
        (new, new_state), _ = jax.lax.scan(
            step, (params, opt_state), jnp.arange(self.num_steps)
        )
        better = objective(new) >= before
        keep = lambda a, b: jnp.where(better, a, b)  # noqa: E731
        return jax.tree.map(keep, new, params), jax.tree.map(keep, new_state, opt_state)


def Linear(**kw) -> Recurrent:  # noqa: N802
    """Recurrent transitions linear in the standardised [x, u] (the rSLDS / rAR-HMM GLM)."""
    return Recurrent(kind="linear", **kw)


def Polynomial(degree: int = 2, **kw) -> Recurrent:  # noqa: N802
    """Recurrent transitions with polynomial features of the standardised [x, u]."""
    return Recurrent(kind="polynomial", degree=degree, **kw)


def Neural(hidden: tuple[int, ...] = (24,), **kw) -> Recurrent:  # noqa: N802
    """Recurrent transitions through an MLP (flax, registered with ``random_flax_module``)."""
    return Recurrent(kind="neural", hidden=tuple(hidden), **kw)
