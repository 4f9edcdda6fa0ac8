"""Discrete transitions ``p(z_t = j | z_{t-1} = i, x_{t-1}, u_{t-1})`` (row i = from, j = to).

* :class:`Stationary` (the AR-HMM; ``stickiness > 0`` gives the sticky HMM) -- closed-form MAP.
* :class:`Recurrent` -- ``logits_ij = R_ij + g_j(v)`` with ``v`` the standardised ``[x, u]``
  and ``g`` linear, polynomial or a neural network (the paper's rAR-HMM: one hidden layer of 24
  units). The input-dependent term depends on the destination state only, as in the paper's code
  (its parameter counts match this form); its MAP is found by gradient steps (optax).

Every transitions object follows :class:`~hybrid_ppl.components.base.TransitionsComponent`:
``sample`` (NumPyro sites), ``init``, ``log_trans``, ``init_opt``, ``m_step``, ``m_step_route``
and ``pairwise`` (which E-step statistics the M-step needs; both classes here: ``"summed"``).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, fields
from typing import NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpyro
import numpyro.distributions as dist
import optax
from numpyro.contrib.module import random_flax_module
from numpyro.infer.util import log_density

from ..data import is_int, is_real
from .base import TransitionStats, register_site_dims
from .features import monomials, num_monomials

register_site_dims({
    "trans_probs": ("state", "state_to"),
    "trans_logits": ("state", "state_to"),
    "trans_weights": ("state_to", "trans_feature"),
    # the neural link's output layer: one unit per destination regime
    "trans_net/out.kernel": ("trans_net__out_kernel_dim_0", "state_to"),
    "trans_net/out.bias": ("state_to",),
})


class RecurrentOptState(NamedTuple):
    """What the gradient M-step carries across EM iterations: Adam's state, a step-size
    multiplier (halved when the monotone guard rejects the steps, doubled back towards 1 when it
    accepts), the key that draws each iteration's mini-batches, and whether the last M-step's
    steps were accepted (EM does not call a rejected, hence unchanged, estimate converged)."""

    adam: object
    step_scale: jax.Array
    key: jax.Array
    accepted: jax.Array


# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Stationary:
    """``P ~ prod_i Dirichlet(concentration + stickiness e_i)``; site ``trans_probs (K, K)``."""

    concentration: float = 2.0
    stickiness: float = 0.0

    stationary = True
    pairwise = "summed"  # the M-step needs only the summed counts
    m_step_route = "closed form"

    def __post_init__(self):
        for name, low in (("concentration", 1.0), ("stickiness", 0.0)):
            value = getattr(self, name)
            if not (is_real(value) and value >= low):
                raise ValueError(f"{name}: expected a finite number >= {low:g}, got {value!r}")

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

    def init_opt(self, params, key):
        return ()

    def m_step(self, params, opt_state, stats, inputs):
        """Closed form from the expected transition counts ``stats.total (K, K)``; a row with no
        counts and no prior mass (concentration 1, a state nobody visits) becomes uniform."""
        K = stats.total.shape[-1]
        counts = stats.total + self._alpha(K) - 1.0
        rows = counts.sum(-1, keepdims=True)
        probs = jnp.where(rows > 0, counts / jnp.where(rows > 0, rows, 1.0), 1.0 / K)
        return {"trans_probs": probs}, opt_state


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


_KIND_OPTIONS = {"degree": "polynomial", "hidden": "neural", "activation": "neural"}


@functools.cache
def _is_activation(name: str) -> bool:
    """Whether ``flax.linen.<name>`` is an activation function: one of ``flax.linen.activation``
    (not a class such as ``Dense``) that maps an array to one of the same shape."""
    f = getattr(nn.activation, name, None)
    if not callable(f) or isinstance(f, type):
        return False
    try:
        out = jax.eval_shape(f, jax.ShapeDtypeStruct((2, 3), jnp.float32))
    except Exception:  # whatever it raises, it is not an activation
        return False
    return getattr(out, "shape", None) == (2, 3)


@dataclass(frozen=True)
class Recurrent:
    """Input-driven transitions ``logits_ij(v) = R_ij + g_j(v)``, ``v`` the standardised
    ``[x, u]`` (the statistics are data: :class:`~hybrid_ppl.data.Standardization`).

    Args:
        kind: "linear", "polynomial" or "neural".
        degree: polynomial degree (kind="polynomial").
        hidden: hidden layer widths (kind="neural"); activation: a flax.linen activation name
            (kind="neural"). An option of another kind must keep its default (it would be
            ignored).
        logit_scale, weight_scale: prior std of R and of the input weights (Normal priors;
            override :meth:`weight_prior` for another prior of the weights).
        num_steps, learning_rate, batch_size: Adam steps per M-step on mini-batches of
            ``batch_size`` transitions (``None``: full batch), drawn afresh every EM iteration
            from the non-padded transitions. The optimiser state carries over EM iterations;
            steps that would lower the full objective are rejected and the step size halves
            (it doubles back on acceptance), so EM stays monotone and stalls only where the
            gradient steps cannot improve.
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

    stationary = False
    gradient_m_step = True  # the M-step climbs whatever prior sample() defines
    pairwise = "summed"  # into/out_of/total suffice: the input term depends on j only
    m_step_route = "gradient (Adam)"

    def __post_init__(self):
        if self.kind not in ("linear", "polynomial", "neural"):
            raise ValueError(f"kind: expected linear, polynomial or neural, got {self.kind!r}")
        # one class for every kind: an option of another kind must keep its default (a value
        # there would be silently ignored)
        for f in fields(self):
            if f.name in _KIND_OPTIONS and self.kind != _KIND_OPTIONS[f.name]:
                value = getattr(self, f.name)
                if not (isinstance(value, type(f.default)) and value == f.default):
                    raise ValueError(f"{f.name}: only kind={_KIND_OPTIONS[f.name]!r} uses it, "
                                     f"got {value!r} with kind={self.kind!r}")
        if self.kind == "polynomial" and not is_int(self.degree, 1):
            raise ValueError(f"degree: expected an integer >= 1, got {self.degree!r}")
        if self.kind == "neural":
            if not (isinstance(self.hidden, tuple) and all(is_int(h, 1) for h in self.hidden)):
                raise ValueError(f"hidden: expected a tuple of positive integer widths such as "
                                 f"(24,), got {self.hidden!r}")
            if not (isinstance(self.activation, str) and _is_activation(self.activation)):
                raise ValueError(f"activation: expected the name of a flax.linen activation "
                                 f"function such as 'relu' or 'tanh', got {self.activation!r}")
        if not is_int(self.num_steps, 1):
            raise ValueError(f"num_steps: expected an integer >= 1, got {self.num_steps!r}")
        if self.batch_size is not None and not is_int(self.batch_size, 1):
            raise ValueError(f"batch_size: expected None or an integer >= 1, got "
                             f"{self.batch_size!r}")
        for name in ("logit_scale", "weight_scale", "learning_rate"):
            if not (is_real(getattr(self, name)) and getattr(self, name) > 0):
                raise ValueError(f"{name}: expected a positive finite number, got "
                                 f"{getattr(self, name)!r}")

    # ---- features -------------------------------------------------------------------------
    def _num_features(self, in_dim):
        return num_monomials(in_dim, self.degree) if self.kind == "polynomial" else in_dim

    def _module(self, num_states):
        return _MLP(hidden=tuple(self.hidden), out=num_states, activation=self.activation)

    def _layers(self):
        return [f"hidden_{i}" for i in range(len(self.hidden))] + ["out"]

    # ---- NumPyro sites ----------------------------------------------------------------------
    def weight_prior(self):
        """The prior of every weight of ``g`` (a NumPyro distribution with batch shape ()):
        ``Normal(0, weight_scale)``. A subclass may return any other (e.g. ``Laplace``,
        ``StudentT``); the network's goes through ``random_flax_module``, and the gradient
        M-step climbs it as it climbs the default."""
        return dist.Normal(0.0, self.weight_scale)

    def sample(self, num_states: int, in_dim: int) -> dict:
        K = num_states
        R = numpyro.sample(
            "trans_logits", dist.Normal(0.0, self.logit_scale).expand([K, K]).to_event(2)
        )
        out = {"trans_logits": R}
        if self.kind == "neural":
            net = random_flax_module("trans_net", self._module(K), self.weight_prior(),
                                     input_shape=(in_dim,))
            tree = net.args[0]
            out.update({f"trans_net/{lay}.{p}": v for lay in tree for p, v in tree[lay].items()})
        else:
            P = self._num_features(in_dim)
            out["trans_weights"] = numpyro.sample(
                "trans_weights", self.weight_prior().expand([K, P]).to_event(2)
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

    def _g_flat(self, params, v):
        if self.kind == "neural":
            tree = {
                lay: {p: params[f"trans_net/{lay}.{p}"] for p in ("kernel", "bias")}
                for lay in self._layers()
            }
            return self._module(params["trans_logits"].shape[0]).apply({"params": tree}, v)
        feats = monomials(v, self.degree) if self.kind == "polynomial" else v
        return feats @ params["trans_weights"].T

    def log_trans(self, params: dict, inputs):
        """``inputs (..., P)`` = standardised [x_{t-1}, u_{t-1}] -> (..., K, K) log transition
        matrices."""
        logits = params["trans_logits"] + self._g(params, inputs)[..., None, :]
        return jax.nn.log_softmax(logits, axis=-1)

    # ---- gradient M-step --------------------------------------------------------------------
    def _optimizer(self):
        return optax.adam(self.learning_rate)

    def init_opt(self, params, key):
        return RecurrentOptState(self._optimizer().init(params), jnp.ones(()), key,
                                 jnp.ones((), bool))

    def expected_log_trans(self, params: dict, stats: TransitionStats, inputs):
        """``sum_t sum_ij pairwise[t,i,j] log_trans[t,i,j]`` from :class:`TransitionStats`,
        without forming the (T, K, K) array of log transition matrices."""
        total, into, out_of = stats.total, stats.into, stats.out_of
        R = params["trans_logits"]
        g = self._g(params, inputs)  # (..., K)
        g_max = jnp.max(g, -1, keepdims=True)
        r_max = jnp.max(R, -1)
        lse = (g_max + r_max + jnp.log(jnp.exp(g - g_max) @ jnp.exp(R - r_max[:, None]).T))
        return jnp.sum(R * total) + jnp.sum(g * into) - jnp.sum(out_of * lse)

    def m_step(self, params, opt_state: RecurrentOptState, stats: TransitionStats, inputs):
        """``num_steps`` Adam steps on sum_t sum_ij pairwise * log_trans + log prior: full batch,
        or mini-batches of ``batch_size`` transitions drawn afresh from the non-padded ones
        (the data term rescaled to their number). The result is kept only if it does not
        lower the full objective; otherwise the step size halves for the next M-step."""
        K, P = stats.total.shape[-1], inputs.shape[-1]
        into, out_of = stats.into.reshape(-1, K), stats.out_of.reshape(-1, K)
        flat_in = inputs.reshape(-1, P)
        M = flat_in.shape[0]
        B = M if self.batch_size is None else min(self.batch_size, M)
        key, k_batches = jax.random.split(opt_state.key)
        real = jnp.sum(out_of, -1) > 0  # padded transitions carry no posterior mass
        num_real = jnp.maximum(jnp.sum(real), 1)
        batches = minibatches(k_batches, real, self.num_steps, B)

        def objective(p, idx=None):
            prior = log_density(lambda: self.sample(K, P), (), {}, p)[0]
            if idx is None:
                return self.expected_log_trans(p, stats, inputs) + prior
            linear = jnp.sum(p["trans_logits"] * stats.total)  # exact and cheap: not subsampled
            batch = TransitionStats(stats.total, into[idx], out_of[idx])
            data = self.expected_log_trans(p, batch, flat_in[idx]) - linear
            return linear + (num_real / B) * data + prior

        opt = self._optimizer()
        grad = jax.grad(lambda p, idx: -objective(p, idx))

        def step(carry, s):
            p, st = carry
            idx = None if B == M else batches[s]
            updates, st = opt.update(grad(p, idx), st, p)
            updates = jax.tree.map(lambda u: opt_state.step_scale * u, updates)
            return (optax.apply_updates(p, updates), st), None

        before = objective(params)
        (new, new_adam), _ = jax.lax.scan(
            step, (params, opt_state.adam), jnp.arange(self.num_steps)
        )
        better = objective(new) >= before
        keep = lambda a, b: jnp.where(better, a, b)  # noqa: E731
        scale = jnp.where(better, jnp.minimum(1.0, 2.0 * opt_state.step_scale),
                          0.5 * opt_state.step_scale)
        return jax.tree.map(keep, new, params), RecurrentOptState(
            jax.tree.map(keep, new_adam, opt_state.adam), scale, key, better)


def minibatches(key, real, num_batches: int, size: int):
    """``(num_batches, size)`` indices into the True entries of ``real (M,)`` (padding is never
    drawn): consecutive slices of a random stride permutation ``(a + k p) mod n`` of the ``n``
    real entries, with a random offset ``a`` and a random prime ``p > M`` (so coprime with
    ``n``): every real entry once per ``n`` draws, in a new order each call. (A shuffle by
    ``argsort`` cost ~1.8 ms per EM iteration on 2 CPU cores, most of the iteration.)"""
    M = real.shape[0]
    n = jnp.maximum(jnp.sum(real), 1)
    where = jnp.nonzero(real, size=M, fill_value=0)[0]  # the real entries first
    primes = jnp.asarray(_primes_above(M, 16))
    k_offset, k_prime = jax.random.split(key)
    a = jax.random.randint(k_offset, (), 0, n)
    p = jax.random.choice(k_prime, primes) % n
    k = jnp.arange(num_batches * size)
    return where[(a + k * p) % n].reshape(num_batches, size)


def _primes_above(m: int, count: int) -> list[int]:
    out, c = [], max(m + 1, 2)
    while len(out) < count:
        if all(c % q for q in range(2, int(c**0.5) + 1)):
            out.append(c)
        c += 1
    return out


def Linear(**kw) -> Recurrent:  # noqa: N802
    """Recurrent transitions linear in the standardised [x, u] (the rSLDS / rAR-HMM GLM)."""
    return Recurrent(kind="linear", **kw)


def Polynomial(degree: int = 2, **kw) -> Recurrent:  # noqa: N802
    """Recurrent transitions with polynomial features of the standardised [x, u]."""
    return Recurrent(kind="polynomial", degree=degree, **kw)


def Neural(hidden: tuple[int, ...] = (24,), **kw) -> Recurrent:  # noqa: N802
    """Recurrent transitions through an MLP (flax, registered with ``random_flax_module``).
    For rare, sharp switches (the pendulum's angle wrap) ``num_steps=100, weight_scale=10``
    forecasts better at ~4x the cost per EM iteration and a lower held-out likelihood
    (``benchmarks/README.md``); the system-identification study uses it."""
    if isinstance(hidden, list):
        hidden = tuple(hidden)
    return Recurrent(kind="neural", hidden=hidden, **kw)
