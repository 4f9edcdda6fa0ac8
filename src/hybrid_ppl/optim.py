"""One optax L-BFGS iteration as a ``lax.scan`` body (the MAP fitter, the non-conjugate
regression M-step and the GP baseline)."""

from __future__ import annotations

import optax


def lbfgs_step(loss):
    """``(optimizer, step)`` for minimising ``loss(x)`` (x a pytree) with optax L-BFGS and its
    zoom line search: ``step((x, state), _) -> ((x', state'), -loss(x))``; start the scan from
    ``(x0, optimizer.init(x0))``."""
    opt = optax.lbfgs()
    value_and_grad = optax.value_and_grad_from_state(loss)

    def step(carry, _):
        x, state = carry
        value, grad = value_and_grad(x, state=state)
        updates, state = opt.update(grad, state, x, value=value, grad=grad, value_fn=loss)
        return (optax.apply_updates(x, updates), state), -value

    return opt, step
