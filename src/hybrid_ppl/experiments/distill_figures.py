"""Figures of the distillation study (headless matplotlib), from the stored fits of each
setting's most successful controller family.

- ``portraits-<system>.png`` (paper Figure 4): the unforced dynamics the closed-loop model learned
  (left), and the closed loop of the true system under each expert's hybrid policy, coloured by
  the regime the policy would act with at each state (a state's regime: the mode of the
  stationary distribution of the learned transition matrix at that state, i.e. where a belief
  parked there settles; AR controllers see the state as its own history).
- ``trajectories.png`` (paper Figure 5): rollouts of the hybrid policies from the hanging-down
  reset, pole angle and action over time with the active regime shaded.
- ``table.md``: success rates, parameter counts and latency of every stored entry.
"""

from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from .. import envs
from ..control import HybridController
from ..envs import base
from ..fit.result import FitResult

_CMAP = "tab10"


def _grid(system, n: int = 41):
    th = np.linspace(-np.pi, np.pi, n)
    thd = np.linspace(-8.0, 8.0, n) if system.NAME == "pendulum" else np.linspace(-10, 10, n)
    T, W = np.meshgrid(th, thd)
    states = np.zeros(T.shape + (system.STATE_DIM,))
    states[..., system.ANGLE_INDEX] = T
    states[..., system.VELOCITY_INDEX] = W
    return T, W, states


def _stationary_regime(fit: FitResult, x, u):
    spec = fit.spec
    P = jnp.exp(spec.transitions.log_trans(fit.params, spec.trans_input(x, u, fit.input_stats)))
    w = jax.lax.fori_loop(0, 50, lambda _, w: w @ P, jnp.ones(spec.num_states) / spec.num_states)
    return jnp.argmax(w)


def regime_field(fit: FitResult, system, states, umax, closed_loop: bool):
    """Per state ``(..., S)``: ``(regime (...), action (..., U))`` -- the hybrid policy's (closed
    loop) or zero actions with the regime under them (open loop)."""
    spec = fit.spec
    obs = system.observe(jnp.asarray(states), "trig")

    def one(x):
        zero = jnp.zeros(spec.act_dim)
        z = _stationary_regime(fit, x, zero)
        if not closed_loop:
            return z, zero
        G = spec.ctrl_features(x, jnp.broadcast_to(x, (spec.controls.lags, x.shape[0])))
        u = jnp.clip(spec.controls.mean(fit.params, G)[z], -umax, umax)
        return _stationary_regime(fit, x, u), u

    z, u = jax.vmap(one)(obs.reshape(-1, obs.shape[-1]))
    return np.asarray(z).reshape(states.shape[:-1]), np.asarray(u).reshape(
        states.shape[:-1] + (spec.act_dim,))


def _learned_flow(fit: FitResult, system, states, dt):
    """(d th/dt, d thdot/dt) of the learned unforced dynamics in the regime of each state."""
    spec = fit.spec
    obs = system.observe(jnp.asarray(states), "trig")
    z, _ = regime_field(fit, system, states, 0.0, closed_loop=False)
    X = spec.dyn_features(obs[..., None, :], jnp.zeros(obs.shape[:-1] + (spec.act_dim,)))
    nxt = np.asarray(jnp.take_along_axis(spec.dynamics.mean(fit.params, X),
                                         jnp.asarray(z)[..., None, None], axis=-2)[..., 0, :])
    i = system.ANGLE_INDEX  # cos th at trig-observation index i, sin th at i + 1
    th_next = np.arctan2(nxt[..., i + 1], nxt[..., i])
    th, v = states[..., system.ANGLE_INDEX], system.VELOCITY_INDEX
    return (np.asarray(base.wrap(th_next - th)) / dt, (nxt[..., -1] - states[..., v]) / dt), z


def _panel(ax, T, W, field, z, title):
    import matplotlib.pyplot as plt

    ax.pcolormesh(T, W, z, cmap=plt.get_cmap(_CMAP, 10), vmin=-0.5, vmax=9.5, shading="auto",
                  alpha=0.35)
    ax.streamplot(T[0], W[:, 0], field[0], field[1], color="k", density=1.1, linewidth=0.6,
                  arrowsize=0.7)
    ax.set_title(title, fontsize=9)
    ax.set_xlabel(r"$\theta$ (rad, 0 upright)")


def portraits(fits: dict, system_name: str, path) -> Path:
    """Figure 4 for one system from ``{expert: FitResult}`` of its closed-loop fits."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    system = envs.get_system(system_name)
    p = system.Params()
    T, W, states = _grid(system)
    v = system.VELOCITY_INDEX
    experts = list(fits)
    fig, axes = plt.subplots(1, 1 + len(experts), figsize=(3.6 * (1 + len(experts)), 3.4),
                             sharey=True, constrained_layout=True)
    first = fits[experts[0]]
    flow, z = _learned_flow(first, system, states, float(p.dt))
    _panel(axes[0], T, W, flow, z, f"learned unforced dynamics ({experts[0]} demos)")
    for ax, e in zip(axes[1:], experts, strict=True):
        z, u = regime_field(fits[e], system, states, float(p.umax), closed_loop=True)
        f = jax.vmap(lambda s, a: system.dynamics(p, s, a))(
            jnp.asarray(states.reshape(-1, system.STATE_DIM)), jnp.asarray(u.reshape(-1, 1)))
        f = np.asarray(f).reshape(states.shape)
        _panel(ax, T, W, (f[..., system.ANGLE_INDEX], f[..., v]), z,
               f"true system under the hybrid policy ({e})")
    axes[0].set_ylabel(r"$\dot\theta$ (rad/s)")
    fig.suptitle(f"{system_name}: phase portraits, colour = regime", fontsize=10)
    path = Path(path)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def trajectories(policies: dict, path, num: int = 3, seed: int = 7, steps: int = 750) -> Path:
    """Figure 5: ``{(system, expert): HybridController}`` rolled out from the hanging-down reset;
    pole angle and action per step, the active regime shaded."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = list(policies)
    fig, axes = plt.subplots(2, len(keys), figsize=(4.2 * len(keys), 4.6), squeeze=False,
                             sharex=True, constrained_layout=True)
    cmap = plt.get_cmap(_CMAP, 10)
    for j, (system_name, expert) in enumerate(keys):
        ctrl: HybridController = policies[(system_name, expert)]
        system = envs.get_system(system_name)
        data = envs.rollout(system_name, ctrl.policy, seed, num, steps, observation="trig",
                            init="local", policy_args=ctrl.policy_args,
                            policy_state=ctrl.init())
        _, z, _ = ctrl.trace(data.obs)
        t = np.arange(steps) * float(system.Params().dt)
        th = np.array(base.wrap(data.state[..., system.ANGLE_INDEX]))
        th[:, 1:][np.abs(np.diff(th, axis=1)) > np.pi] = np.nan  # no lines across the wrap
        for n in range(num):
            axes[0, j].plot(t, th[n], lw=0.9)
            axes[1, j].plot(t, data.act[n, :, 0], lw=0.7)
        extent = (t[0], t[-1], -np.pi, np.pi)
        axes[0, j].imshow(z[:1], aspect="auto", extent=extent, cmap=cmap, vmin=-0.5, vmax=9.5,
                          alpha=0.3, origin="lower")
        axes[0, j].axhspan(-np.deg2rad(15), np.deg2rad(15), color="k", alpha=0.08)
        axes[0, j].set_title(f"{system_name}, hybrid policy from {expert}", fontsize=9)
        axes[1, j].set_xlabel("time (s)")
    axes[0, 0].set_ylabel(r"$\theta$ (shade: regime of rollout 1)")
    axes[1, 0].set_ylabel("u")
    path = Path(path)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def best_fits(directory) -> dict:
    """``{system: {expert: FitResult}}``: per stored ``<system>-<expert>.json`` the saved fit of
    its most successful controller family (the first of :data:`~.distill.FAMILIES` on ties)."""
    from .distill import FAMILIES
    from .records import load

    directory = Path(directory)
    out = {}
    for path in sorted(directory.glob("*-*.json")):
        r = load(path)
        order = [f for f in FAMILIES if f in r["entries"]]
        if not order:
            continue
        fam = max(order, key=lambda f: (r["entries"][f]["success_rate"], -order.index(f)))
        fit = FitResult.load(directory / "fits" / f"{r['system']}-{r['expert']}-{fam}.npz")
        out.setdefault(r["system"], {})[r["expert"]] = fit
    return out


def write_all(directory) -> list[Path]:
    """Portraits and trajectories of each setting's most successful family (:func:`best_fits`)
    and the table; returns the paths."""
    directory = Path(directory)
    fits = best_fits(directory)
    out = [portraits(by_expert, s, directory / f"portraits-{s}.png")
           for s, by_expert in fits.items()]
    policies = {(s, e): HybridController(fit, umax=float(envs.get_system(s).Params().umax))
                for s, by_expert in fits.items() for e, fit in by_expert.items()}
    if policies:
        out.append(trajectories(policies, directory / "trajectories.png"))
    (directory / "table.md").write_text(table(directory))
    return out + [directory / "table.md"]


def table(directory) -> str:
    """Markdown table of every stored ``<directory>/<system>-<expert>.json``."""
    from .distill import LABELS
    from .records import load

    rows = ["| system | expert (params) | controllers | success, best-objective fit (95% CI) | "
            "success per fit seed | hybrid params (controllers) | step latency in scan / "
            "from Python (us) |", "|---|---|---|---|---|---|---|"]
    for path in sorted(Path(directory).glob("*-*.json")):
        r = load(path)
        for fam, e in r["entries"].items():
            lo, hi = e["wilson95"]
            seeds = ", ".join(f"{x:.0%}" for x in e["seed_success_rates"])
            lat = e["latency"]
            rows.append(
                f"| {r['system']} | {r['expert']} ({e['expert_num_params']}) | {LABELS[fam]} | "
                f"**{e['successes']}/{e['num_eval']}** ({lo:.2f}-{hi:.2f}) | {seeds} | "
                f"{e['hybrid_num_params']} ({e['controller_num_params']}) | "
                f"{lat['in_scan_us']:.1f} / {lat['python_call_us']:.0f} |")
    return "\n".join(rows) + "\n"
