"""Feature maps shared by components."""

import itertools
import math

import jax.numpy as jnp


def monomials(v, degree: int):
    """All monomials of ``v (..., P)`` of total degree 1..degree -> (..., M), in a fixed order
    (degree 1 is ``v`` itself). One gather and one product: each monomial is a row of ``degree``
    indices into ``[v, 1]``, padded with the index of the 1."""
    P = v.shape[-1]
    rows = [list(c) + [P] * (degree - d)
            for d in range(1, degree + 1)
            for c in itertools.combinations_with_replacement(range(P), d)]
    ones = jnp.ones(v.shape[:-1] + (1,), v.dtype)
    return jnp.prod(jnp.concatenate([v, ones], -1)[..., jnp.array(rows)], -1)


def num_monomials(num_inputs: int, degree: int) -> int:
    """Length of :func:`monomials` for ``num_inputs`` inputs."""
    return sum(math.comb(num_inputs + d - 1, d) for d in range(1, degree + 1))
