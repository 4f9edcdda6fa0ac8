"""Receding-horizon trajectory optimisation (box-constrained FDDP, crocoddyl) on the true dynamics.

The action model (:class:`JaxActionModel`) is a ``crocoddyl.ActionModelAbstract`` whose node
``calc`` calls ONE jitted JAX function of ``(x, u)`` returning the next state
``system.step(x, u)``, the stage cost ``system.cost(x, u)`` and their ``jax.jacfwd`` /
``jax.hessian`` derivatives; ``calcDiff`` reuses them (cached per node data). The solver is
``crocoddyl.SolverBoxFDDP`` with the torque box ``|u| <= umax`` as control bounds (so the model
integrates ``step`` with the clip lifted: inside the box it is the same map, and the derivative
of a clip at its bound would be halved).

The expert (:func:`demonstrations`), per rollout of the protocol
(:data:`~hybrid_ppl.experts.DEMOS`), a receding-horizon controller on the measured state:

1. plan ``horizon`` steps from the reset state, warm-started from the closed-loop rollout of the
   nominal swing-up plan (:func:`nominal_plan`, solved once from a zero guess; its mirror image
   for resets on the other side of the hanging-down state);
2. apply ``u_t = clip(u*_t + G_t (x_t - x*_t))`` with the solver's feedback gains ``G_t = -K_t``;
3. every ``replan`` steps re-plan from the measured state, warm-started from the closed-loop
   rollout of the current plan's feedback law (continued by the upright LQR);
4. inside the upright LQR's region (value ``e^T P e`` below ``lqr_enter_factor`` times the largest
   level on which ``-K e`` stays inside the torque box; ``e`` = state with wrapped angle) apply
   ``u = -K e`` instead; leave it (and re-plan) above ``lqr_exit_factor`` times that level.

The gains ``G_t`` applied at every step (the LQR's ``-K`` there) are recorded ``(N, T, U, S)``.

The planner's stage cost is the system's own (``system.cost``) unless ``Settings.action_weight``
replaces its weight on ``u^2``. Cart-pole (:data:`SETTINGS`) uses both knobs: it re-plans every
step (``replan=1``, one warm-started FDDP iteration, horizon 150: model-predictive control) on
ten times the task's action weight (0.1). Its swing-ups are then less saturated and alike from
start to start (one energy pump, the LQR reached after 84-99 steps), so its action is close to
one function of the state, which a stationary hybrid policy can imitate; the expert it replaced
(horizon 300, re-planned every 10 steps, the task's cost) swung up with one to three pumps and
distilled into hybrid policies that failed about half the time
(``results/distill/ilqr-cartpole-variants.md``).

Requires the optional extra ``[experts]`` (crocoddyl).
"""

from __future__ import annotations

import dataclasses
import functools
import time
from pathlib import Path

import crocoddyl
import jax
import jax.numpy as jnp
import numpy as np

from hybrid_ppl.envs import base, cartpole, pendulum
from hybrid_ppl.envs.collect import Dataset, _key_data, _versions
from hybrid_ppl.experts import DEMOS, DemoProtocol

SYSTEMS = {"pendulum": pendulum, "cartpole": cartpole}


@dataclasses.dataclass(frozen=True)
class Settings:
    """Solver and controller settings of one system."""

    horizon: int  # planning horizon H (steps)
    replan: int  # re-plan every R steps
    maxiter_first: int  # FDDP iterations of the per-rollout first plan (warm-started)
    maxiter_replan: int  # FDDP iterations per re-plan (warm-started)
    maxiter_nominal: int  # FDDP iterations of the nominal plan (from a zero guess)
    terminal_weight: float  # terminal cost = terminal_weight * cost(x, 0)
    lqr_enter_factor: float  # switch to the upright LQR when x^T P x < factor * c, c: the
    # largest LQR value level whose ellipse keeps u = -K x inside the torque box
    lqr_exit_factor: float  # leave the LQR (re-plan) when x^T P x > factor * c
    action_weight: float | None = None  # the planner's weight on u^2 in its stage cost
    # (None: the system's own cost); the upright LQR keeps the system's cost


SETTINGS = {
    "pendulum": Settings(horizon=300, replan=10, maxiter_first=10, maxiter_replan=20,
                         maxiter_nominal=200, terminal_weight=100.0, lqr_enter_factor=50.0,
                         lqr_exit_factor=300.0),
    # cart-pole: model-predictive (re-plan every step, one warm-started iteration) on a
    # planner cost with 10x the task's action weight. The earlier expert (horizon=300,
    # replan=10, maxiter_replan=3, the task's cost) also succeeded on every start, but its
    # saturated one-to-three-pump swing-ups distilled into hybrid policies that succeeded on at
    # most 29 of 50 starts (results/distill/ilqr-cartpole-variants.md)
    "cartpole": Settings(horizon=150, replan=1, maxiter_first=5, maxiter_replan=1,
                         maxiter_nominal=300, terminal_weight=1000.0, lqr_enter_factor=50.0,
                         lqr_exit_factor=300.0, action_weight=0.1),
}


def _system(system):
    if isinstance(system, str) and system in SYSTEMS:
        return SYSTEMS[system]
    raise ValueError(f"system must be one of {list(SYSTEMS)}, got {system!r}")


def _model_params(system):
    """The system's default ``Params`` with the action clip lifted (the solver's box holds it)."""
    return dataclasses.replace(system.Params(), umax=np.inf)


def node_function(system, action_weight: float | None = None):
    """Jitted ``(x (S,), u (U,)) -> flat (S + 1 + S*S + S*U + S + U + S*S + S*U + U*U,)`` of
    ``[xnext, cost, Fx, Fu, Lx, Lu, Lxx, Lxu, Luu]`` (row-major blocks); see :func:`unpack`.
    The stage cost is ``system.cost(x, u)``; with ``action_weight`` it is ``system.cost(x, 0) +
    action_weight * |u|^2`` instead (both systems' costs are a state term plus a weight times
    ``u^2``, so this replaces that weight)."""
    params = _model_params(system)

    def f(x, u):
        return system.step(params, x, u)

    def c(x, u):
        if action_weight is None:
            return system.cost(x, u)
        return system.cost(x, jnp.zeros_like(u)) + float(action_weight) * jnp.sum(u**2)

    def node(x, u):
        fx, fu = jax.jacfwd(f, argnums=(0, 1))(x, u)
        (cxx, cxu), (_, cuu) = jax.hessian(c, argnums=(0, 1))(x, u)
        cx, cu = jax.grad(c, argnums=(0, 1))(x, u)
        parts = [f(x, u), c(x, u)[None], fx, fu, cx, cu, cxx, cxu, cuu]
        return jnp.concatenate([p.ravel() for p in parts])

    return jax.jit(node)


def _layout(s: int, u: int) -> dict[str, tuple[slice, tuple[int, ...]]]:
    shapes = {"xnext": (s,), "cost": (), "Fx": (s, s), "Fu": (s, u), "Lx": (s,), "Lu": (u,),
              "Lxx": (s, s), "Lxu": (s, u), "Luu": (u, u)}
    out, i = {}, 0
    for name, shape in shapes.items():
        n = int(np.prod(shape))
        out[name] = (slice(i, i + n), shape)
        i += n
    return out


@functools.cache
def _node(name: str, action_weight: float | None = None):
    return node_function(SYSTEMS[name], action_weight)


def unpack(flat: np.ndarray, s: int, u: int) -> dict[str, np.ndarray]:
    """Split the output of :func:`node_function` into named blocks (2-D for matrices)."""
    return {k: flat[sl].reshape(shape) for k, (sl, shape) in _layout(s, u).items()}


def _set(view, value):
    """Write into an eigenpy view (1-D for one-input matrices such as ``Fu``)."""
    view[...] = np.reshape(value, view.shape)


class JaxActionData(crocoddyl.ActionDataAbstract):
    """Node data plus the ``(x, u)`` key and node output of the last evaluation."""

    def __init__(self, model):
        crocoddyl.ActionDataAbstract.__init__(self, model)
        self.at = None  # (x bytes, u bytes) of the last evaluation
        self.flat = None  # its node_function output
        self.diff_at = None  # key whose derivatives are written into the data


class JaxActionModel(crocoddyl.ActionModelAbstract):
    """Crocoddyl node on a system's JAX step and cost, ``nu = U``, bounds ``±umax``.

    Running: ``xnext = step(x, u)``, cost ``weight * cost(x, u)``. Terminal (``terminal=True``):
    cost ``weight * cost(x, 0)``. ``node`` is a shared :func:`node_function`: ``calc`` evaluates it
    once and writes ``xnext`` and ``cost``; ``calcDiff`` at the same ``(x, u)`` (crocoddyl's
    pattern: derivatives at the accepted trial) writes the derivatives from that same output.
    """

    def __init__(self, system, node, *, weight: float = 1.0, terminal: bool = False):
        crocoddyl.ActionModelAbstract.__init__(
            self, crocoddyl.StateVector(system.STATE_DIM), system.ACT_DIM, 1
        )
        umax = float(system.Params().umax)
        self.u_lb = -umax * np.ones(system.ACT_DIM)
        self.u_ub = umax * np.ones(system.ACT_DIM)
        self.S, self.U = system.STATE_DIM, system.ACT_DIM
        self.node, self.weight, self.terminal = node, float(weight), terminal
        self.u0 = np.zeros(self.U)
        blocks = _layout(self.S, self.U)
        self.cost_slice = blocks["cost"][0]
        self.xnext_slice = blocks["xnext"][0]
        names = ("Lx", "Lxx") if terminal else ("Fx", "Fu", "Lx", "Lu", "Lxx", "Lxu", "Luu")
        self.diff_blocks = [(n, blocks[n][0], 1.0 if n[0] == "F" else self.weight)
                            for n in names]

    def createData(self):
        return JaxActionData(self)

    def _eval(self, data, x, u):
        u = self.u0 if (u is None or self.terminal) else u
        key = (x.tobytes(), u.tobytes())
        if data.at != key:
            data.flat = np.asarray(self.node(x, u))
            data.at = key
        return key

    def calc(self, data, x, u=None):
        self._eval(data, x, u)
        flat = data.flat
        data.cost = self.weight * float(flat[self.cost_slice][0])
        _set(data.xnext, x if self.terminal else flat[self.xnext_slice])

    def calcDiff(self, data, x, u=None):
        key = self._eval(data, x, u)
        if data.diff_at == key:
            return
        flat = data.flat
        for name, sl, w in self.diff_blocks:
            _set(getattr(data, name), w * flat[sl])
        data.diff_at = key


class Planner:
    """A reusable FDDP planner of ``horizon`` steps for one system.

    ``plan(x0, xs, us, maxiter) -> (xs (H+1, S), us (H, U), gains (H, U, S), iters, seconds)``
    with the feedback law ``u = us[i] + gains[i] (x - xs[i])`` (``gains = -K`` of crocoddyl).
    """

    def __init__(self, system, horizon: int, terminal_weight: float, node=None):
        self.system = system
        self.horizon = horizon
        self.node = _node(system.NAME) if node is None else node
        running = JaxActionModel(system, self.node)
        terminal = JaxActionModel(system, self.node, weight=terminal_weight, terminal=True)
        x0 = np.zeros(system.STATE_DIM)
        self.problem = crocoddyl.ShootingProblem(x0, [running] * horizon, terminal)
        self.solver = crocoddyl.SolverBoxFDDP(self.problem)
        self.solver.setCallbacks([])

        params = system.Params()

        def closed_loop(x0, x_ref, u_ref, gains):
            def body(x, ref):
                xr, ur, g = ref
                u = base.clip_action(params, ur + g @ (x - xr))
                return system.step(params, x, u), (x, u)

            x_last, (xs, us) = jax.lax.scan(body, x0, (x_ref, u_ref, gains))
            return jnp.concatenate([xs, x_last[None]]), us

        self._closed_loop = jax.jit(closed_loop)

    def closed_loop(self, x0, x_ref, u_ref, gains):
        """Deterministic rollout ``(xs (H+1, S), us (H, U))`` from ``x0`` of the feedback law
        ``u_i = clip(u_ref[i] + gains[i] (x_i - x_ref[i]))`` (a feasible warm start)."""
        xs, us = self._closed_loop(np.asarray(x0, dtype=np.float64), x_ref, u_ref, gains)
        return np.asarray(xs), np.asarray(us)

    def plan(self, x0, xs=None, us=None, maxiter: int = 100, feasible: bool = False):
        s, u, h = self.system.STATE_DIM, self.system.ACT_DIM, self.horizon
        x0 = np.asarray(x0, dtype=np.float64)
        self.problem.x0 = x0
        if xs is None:
            xs = np.repeat(x0[None], h + 1, axis=0)
        if us is None:
            us = np.zeros((h, u))
        xs = np.array(xs, dtype=np.float64)
        xs[0] = x0
        tic = time.perf_counter()
        self.solver.solve(list(xs), list(np.asarray(us, dtype=np.float64)), int(maxiter),
                          bool(feasible))
        seconds = time.perf_counter() - tic
        gains = -np.stack([np.reshape(k, (u, s)) for k in self.solver.K])
        return (np.array(self.solver.xs), np.array(self.solver.us), gains,
                int(self.solver.iter), seconds)


def upright_lqr(system, iters: int = 10_000, tol: float = 1e-12):
    """Infinite-horizon discrete LQR at the upright equilibrium (``x = 0, u = 0``) of the step,
    with the cost's Hessian as weights: ``(K (U, S), P (S, S))``, ``u = -K x``, value ``x^T P x``.
    """
    node = _node(system.NAME)
    s, u = system.STATE_DIM, system.ACT_DIM
    out = unpack(np.asarray(node(np.zeros(s), np.zeros(u))), s, u)
    a, b = out["Fx"], out["Fu"]
    q, r = 0.5 * out["Lxx"], 0.5 * out["Luu"]
    p = q.copy()
    for _ in range(iters):
        k = np.linalg.solve(r + b.T @ p @ b, b.T @ p @ a)
        p_new = q + a.T @ p @ (a - b @ k)
        if np.max(np.abs(p_new - p)) < tol * max(1.0, np.max(np.abs(p))):
            p = p_new
            break
        p = p_new
    k = np.linalg.solve(r + b.T @ p @ b, b.T @ p @ a)
    return k, p


def _mirror(system, xs, us):
    """The mirror-image trajectory (``x -> -x`` with ``th -> 2 pi - th``, ``u -> -u``); both
    systems are odd-symmetric and their costs even."""
    xs = -np.asarray(xs)
    xs[..., system.ANGLE_INDEX] += 2.0 * np.pi
    return xs, -np.asarray(us)


def _hanging(system, side: float) -> np.ndarray:
    """The centre of the hanging-down reset, tilted by ``side * pi/36`` (``side = ±1``)."""
    x = np.zeros(system.STATE_DIM)
    x[system.ANGLE_INDEX] = np.pi - side * np.pi / 36.0
    return x


def _upright_error(system, x: np.ndarray) -> np.ndarray:
    """``x`` with its pole angle wrapped to ``[-pi, pi)`` (the error to the nearest upright)."""
    e = np.array(x, dtype=np.float64)
    i = system.ANGLE_INDEX
    e[i] = (e[i] + np.pi) % (2.0 * np.pi) - np.pi
    return e


def _env_step(system, params, action_noise: float):
    """Jitted protocol step ``(steps_key, t, x, u_expert) -> (u_applied, x_next)``: the noise
    keys of ``base.step_keys``, ``u = clip(clip(u_expert) + N(0, (action_noise umax)^2))``, then
    ``base.noisy_step``."""
    scale = action_noise * params.umax

    def env_step(steps_key, t, x, u_expert):
        k_policy, k_noise = base.step_keys(steps_key, t)
        noise = scale * jax.random.normal(k_policy, (system.ACT_DIM,), x.dtype)
        u = base.clip_action(params, base.clip_action(params, u_expert) + noise)
        return u, base.noisy_step(system, params, k_noise, x, u)

    return jax.jit(env_step)


@functools.lru_cache(maxsize=8)
def nominal_plan(system: str, settings: Settings):
    """The nominal swing-up plan (cached): ``settings.horizon`` steps from the hanging-down state
    tilted by ``+pi/36`` (``_hanging(+1)``), from a zero guess, ``settings.maxiter_nominal``
    FDDP iterations. Returns read-only ``(xs (H+1, S), us (H, U), gains (H, U, S))`` and
    ``{"iterations", "seconds"}``."""
    sy = _system(system)
    planner = Planner(sy, settings.horizon, settings.terminal_weight,
                      _node(sy.NAME, settings.action_weight))
    xs, us, gains, iters, seconds = planner.plan(_hanging(sy, 1.0),
                                                 maxiter=settings.maxiter_nominal)
    for a in (xs, us, gains):
        a.setflags(write=False)
    return (xs, us, gains), {"iterations": iters, "seconds": seconds}


class Expert:
    """The receding-horizon expert of one system (nominal plans, planner, upright LQR)."""

    def __init__(self, system, settings: Settings):
        self.system, self.settings = system, settings
        self.params = system.Params()
        self.planner = Planner(system, settings.horizon, settings.terminal_weight,
                               _node(system.NAME, settings.action_weight))
        (xs, us, gains), self.nominal_stats = nominal_plan(system.NAME, settings)
        # mirror: u -> -u, x -> -x, so the gains are unchanged
        self.nominal = {1.0: (xs, us, gains), -1.0: (*_mirror(system, xs, us), gains)}
        self.k_lqr, self.p_lqr = upright_lqr(system)
        # the largest LQR value level set on which u = -K e stays inside the torque box
        kpk = float(np.max(np.diag(self.k_lqr @ np.linalg.solve(self.p_lqr, self.k_lqr.T))))
        self.lqr_level = float(self.params.umax) ** 2 / kpk
        self.lqr_enter = settings.lqr_enter_factor * self.lqr_level
        self.lqr_exit = settings.lqr_exit_factor * self.lqr_level

    def first_plan(self, x0):
        """Plan from a reset state, warm-started from the closed-loop rollout of the nominal
        plan's feedback law (the nominal of the same side of the hanging-down state)."""
        side = 1.0 if _upright_error(self.system, x0)[self.system.ANGLE_INDEX] > 0 else -1.0
        xs_n, us_n, g_n = self.nominal[side]
        xs_w, us_w = self.planner.closed_loop(x0, xs_n[:-1], us_n, g_n)
        return self.planner.plan(x0, xs_w, us_w, self.settings.maxiter_first, True)

    def shifted(self, x, xs, us, gains, shift: int):
        """Warm start of a re-plan from ``x`` ``shift`` steps into the plan ``(xs, us, gains)``:
        the closed-loop rollout of its remaining feedback law, continued by the upright LQR."""
        s, u = self.system.STATE_DIM, self.system.ACT_DIM
        x_up = xs[-1] - _upright_error(self.system, xs[-1])
        x_ref = np.concatenate([xs[shift:-1], np.repeat(x_up[None], shift, axis=0)])
        u_ref = np.concatenate([us[shift:], np.zeros((shift, u))])
        g = np.concatenate([gains[shift:], np.broadcast_to(-self.k_lqr, (shift, u, s))])
        return self.planner.closed_loop(x, x_ref, u_ref, g)

    def value(self, x) -> float:
        e = _upright_error(self.system, x)
        return float(e @ self.p_lqr @ e)

    def law(self, x0):
        """The expert's receding-horizon law as a stateful callable, started from ``x0`` (its
        first plan): ``law(t, x) -> (u_expert (U,), gain (U, S), u_ref (U,), x_ref (S,))``,
        called once per step ``t = 0, 1, ...`` with the measured state ``x_t`` (re-plans, LQR
        switches as in the module docstring); ``law.stats`` holds the solver stats. Driving it
        with another controller's states gives the expert's action along that trajectory (the
        labels of DAgger, :func:`label`)."""
        return _Law(self, x0)

    def rollout(self, x0, steps_key, num_steps: int, env_step):
        """One closed-loop rollout: ``states (T, S)``, ``acts (T, U)`` applied, ``gains
        (T, U, S)``, ``u_ref (T, U)``, ``x_ref (T, S)`` and a stats dict."""
        sy = self.system
        s, u = sy.STATE_DIM, sy.ACT_DIM
        states, acts = np.zeros((num_steps, s)), np.zeros((num_steps, u))
        gains, u_ref, x_ref = np.zeros((num_steps, u, s)), np.zeros((num_steps, u)), \
            np.zeros((num_steps, s))
        law = self.law(x0)
        x = np.asarray(x0, dtype=np.float64)
        for t in range(num_steps):
            u_exp, gains[t], u_ref[t], x_ref[t] = law(t, x)
            a, x_next = env_step(steps_key, np.int32(t), x, u_exp)
            states[t], acts[t] = x, np.asarray(a)
            x = np.asarray(x_next)
        return states, acts, gains, u_ref, x_ref, law.stats

    def label(self, states) -> np.ndarray:
        """The expert's actions ``(T, U)`` (before any action noise) along a recorded state
        trajectory ``states (T, S)`` that another controller produced: its law (:meth:`law`)
        driven by those states, so it plans from the first state, re-plans every ``replan``
        steps from the visited states (warm-started from its previous plan) and switches to the
        upright LQR where its value is low, exactly as when it acts itself."""
        states = np.asarray(states, dtype=np.float64)
        if states.ndim != 2 or states.shape[1] != self.system.STATE_DIM:
            raise ValueError(f"states: expected (T, {self.system.STATE_DIM}), got "
                             f"{states.shape}")
        law = self.law(states[0])
        return np.stack([law(t, x)[0] for t, x in enumerate(states)])


class _Law:
    """State of :meth:`Expert.law`: the current plan, its start step and the LQR flag."""

    def __init__(self, expert: Expert, x0):
        self.expert = expert
        xs, us, g, it, sec = expert.first_plan(np.asarray(x0, dtype=np.float64))
        self.plan_ = (xs, us, g)
        self.stats = {"solve_seconds": [sec], "solve_iterations": [it], "t_lqr": None,
                      "lqr_exits": 0}
        self.t_plan, self.lqr = 0, False

    def _replan(self, x, t, xs_w, us_w, maxiter):
        xs, us, g, it, sec = self.expert.planner.plan(x, xs_w, us_w, maxiter, True)
        self.plan_ = (xs, us, g)
        self.stats["solve_seconds"].append(sec)
        self.stats["solve_iterations"].append(it)
        self.t_plan = t

    def __call__(self, t: int, x):
        ex = self.expert
        sy, st = ex.system, ex.settings
        s, u = sy.STATE_DIM, sy.ACT_DIM
        x = np.asarray(x, dtype=np.float64)
        v = ex.value(x)
        if self.lqr and v > ex.lqr_exit:
            self.lqr = False
            self.stats["lqr_exits"] += 1
            h = st.horizon
            x_up = x - _upright_error(sy, x)
            xs_w, us_w = ex.planner.closed_loop(  # warm start: the (saturated) LQR
                x, np.repeat(x_up[None], h, 0), np.zeros((h, u)),
                np.broadcast_to(-ex.k_lqr, (h, u, s)))
            self._replan(x, t, xs_w, us_w, st.maxiter_first)
        elif not self.lqr and v < ex.lqr_enter:
            self.lqr = True
            if self.stats["t_lqr"] is None:
                self.stats["t_lqr"] = t
        elif not self.lqr and t - self.t_plan >= st.replan:
            xs_w, us_w = ex.shifted(x, *self.plan_, t - self.t_plan)
            self._replan(x, t, xs_w, us_w, st.maxiter_replan)
        if self.lqr:
            gain, x_ref, u_ref = -ex.k_lqr, x - _upright_error(sy, x), np.zeros(u)
        else:
            xs, us, g = self.plan_
            i = t - self.t_plan
            gain, x_ref, u_ref = g[i], xs[i], us[i]
        umax = float(ex.params.umax)
        u_exp = np.clip(u_ref + gain @ (x - x_ref), -umax, umax)
        return u_exp, gain, u_ref, x_ref


def _check_protocol(protocol) -> DemoProtocol:
    if not isinstance(protocol, DemoProtocol):
        raise ValueError(f"protocol must be a DemoProtocol, got {type(protocol).__name__}")
    for name in ("num_rollouts", "num_steps"):
        v = getattr(protocol, name)
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise ValueError(f"protocol.{name} must be a positive int, got {v!r}")
    if not (np.isfinite(protocol.action_noise) and protocol.action_noise >= 0):
        raise ValueError(f"protocol.action_noise must be >= 0, got {protocol.action_noise!r}")
    return protocol


def _run(system: str, protocol: DemoProtocol, settings: Settings | None, progress: bool):
    base.ensure_x64()
    sy = _system(system)
    protocol = _check_protocol(protocol)
    base.check_init(sy, protocol.init)
    settings = SETTINGS[sy.NAME] if settings is None else settings
    if not isinstance(settings, Settings):
        raise ValueError(f"settings must be a Settings, got {type(settings).__name__}")
    tic = time.perf_counter()
    expert = Expert(sy, settings)
    params = expert.params
    env_step = _env_step(sy, params, float(protocol.action_noise))
    key0 = base.base_key(protocol.seed)
    n, t_len = protocol.num_rollouts, protocol.num_steps
    out = {k: [] for k in ("state", "act", "gains", "u_ref", "x_ref")}
    stats = []
    bar = range(n)
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(bar, desc=f"ilqr {sy.NAME}")
    for i in bar:
        k_reset, k_steps = base.split_episode_key(base.episode_key(key0, i))
        x0 = np.asarray(sy.reset(k_reset, params, protocol.init))
        *arrays, st = expert.rollout(x0, k_steps, t_len, env_step)
        for k, a in zip(out, arrays, strict=True):
            out[k].append(a)
        st["success"] = bool(t_len >= 100 and base.upright(sy, arrays[0]))
        stats.append(st)
        if progress:
            bar.set_postfix(success=sum(s["success"] for s in stats))
    arrays = {k: np.stack(v) for k, v in out.items()}
    wall = time.perf_counter() - tic
    solve_s = [x for s in stats for x in s["solve_seconds"]]
    solve_it = [x for s in stats for x in s["solve_iterations"]]
    meta = {
        "env": sy.NAME,
        "env_id": sy.ENV_ID,
        "observation": "joint",
        "init": protocol.init,
        "seed": protocol.seed if isinstance(protocol.seed, int) else None,
        "key_data": None if isinstance(protocol.seed, int) else _key_data(key0),
        "num_rollouts": n,
        "num_steps": t_len,
        "dt": float(params.dt),
        "params": {k: float(v) for k, v in dataclasses.asdict(params).items()},
        "policy": "ilqr",
        "feed": "state",
        "protocol": {
            "process_noise": "x[t+1] ~ N(step(x[t], u[t]), noise_var I), noise_var a variance",
            "exploration": None,
            "action_noise": f"u = clip(clip(u_expert) + N(0, ({protocol.action_noise} umax)^2))",
            "action_clip": f"|u| <= umax = {float(params.umax)}",
            "convention": "obs[:, t+1] follows act[:, t] in state[:, t]; last act unused",
            "demos": dataclasses.asdict(protocol),
        },
        "expert": "ilqr",
        "num_params": num_params(system, protocol.num_steps),
        "controller": "u_expert = u*_t + G_t (x_t - x*_t): FDDP plan + feedback gains, re-planned "
                      "every `replan` steps (warm-started), upright LQR inside its unsaturated "
                      "value level set",
        "solver": {"name": "crocoddyl.SolverBoxFDDP", "crocoddyl": crocoddyl.__version__,
                   **dataclasses.asdict(settings),
                   "lqr_level": expert.lqr_level, "nominal": expert.nominal_stats},
        "success": [s["success"] for s in stats],
        "success_rate": float(np.mean([s["success"] for s in stats])),
        "t_lqr": [s["t_lqr"] for s in stats],
        "lqr_exits": [s["lqr_exits"] for s in stats],
        "num_solves": len(solve_s),
        "mean_solve_seconds": float(np.mean(solve_s)),
        "mean_solve_iterations": float(np.mean(solve_it)),
        "wall_seconds": wall,
        "versions": _versions(),
    }
    obs = np.asarray(sy.observe(jnp.asarray(arrays["state"]), "joint"))
    data = Dataset(obs, arrays["act"], arrays["state"], meta)
    return data, arrays


def demonstrations(system: str, protocol: DemoProtocol = DEMOS, *, progress: bool = True,
                   settings: Settings | None = None) -> tuple[Dataset, np.ndarray]:
    """Expert demonstrations under ``protocol`` (see the module docstring).

    Args:
        system: ``"pendulum"`` or ``"cartpole"``; protocol: a :class:`DemoProtocol`.
        progress: show a tqdm bar; settings: override :data:`SETTINGS` ``[system]``.

    Returns:
        ``(Dataset, gains)``: obs ``(N, T, D)`` the joint observation, act ``(N, T, U)`` the
        applied (noisy, clipped) action, state ``(N, T, S)``; ``meta`` as in
        :mod:`hybrid_ppl.envs.collect` plus ``expert="ilqr"``, ``solver`` settings, per-rollout
        ``success``, ``mean_solve_seconds`` per (re-)plan and ``wall_seconds``. ``gains
        (N, T, U, S)``: the feedback gain applied at each step (``u = u*_t + G_t (x_t - x*_t)``
        before the noise).
    """
    data, arrays = _run(system, protocol, settings, progress)
    return data, arrays["gains"]


def label(system: str, states, settings: Settings | None = None) -> np.ndarray:
    """The expert's actions ``(N, T, U)`` (before the protocol's action noise) along recorded
    state trajectories ``states (N, T, S)`` of another controller (:meth:`Expert.label` per
    rollout): what DAgger relabels them with. Costs about what the expert's own rollouts do."""
    base.ensure_x64()
    sy = _system(system)
    settings = SETTINGS[sy.NAME] if settings is None else settings
    states = np.asarray(states, dtype=np.float64)
    if states.ndim != 3:
        raise ValueError(f"states: expected (N, T, {sy.STATE_DIM}), got {states.shape}")
    expert = Expert(sy, settings)
    return np.stack([expert.label(x) for x in states])


def num_params(system: str, num_steps: int = DEMOS.num_steps) -> int:
    """Size of the time-varying affine feedback law the expert applies over one rollout of
    ``num_steps``: per step a reference state ``x*_t (S)``, action ``u*_t (U)`` and gain ``G_t
    (U, S)``, i.e. ``num_steps * (S + U + U S)`` (what :func:`save_demonstrations` stores)."""
    sy = _system(system)
    if isinstance(num_steps, bool) or not isinstance(num_steps, int) or num_steps < 1:
        raise ValueError(f"num_steps must be a positive int, got {num_steps!r}")
    s, u = sy.STATE_DIM, sy.ACT_DIM
    return num_steps * (s + u + u * s)


def save_demonstrations(system: str, out_dir, protocol: DemoProtocol = DEMOS, *,
                        progress: bool = True, settings: Settings | None = None
                        ) -> tuple[Path, Path]:
    """Run :func:`demonstrations` and write ``<out_dir>/ilqr-<system>.npz`` (``Dataset.save``)
    and ``<out_dir>/ilqr-<system>-gains.npz`` (``gains (N, T, U, S)``, ``u_ref (N, T, U)``,
    ``x_ref (N, T, S)``: the law ``u = u_ref + gains (x - x_ref)`` before the noise, and ``meta``
    as JSON). Returns both paths."""
    import json

    sy = _system(system)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    data, arrays = _run(sy.NAME, protocol, settings, progress)
    path = data.save(out_dir / f"ilqr-{sy.NAME}.npz")
    gains_path = out_dir / f"ilqr-{sy.NAME}-gains.npz"
    with gains_path.open("wb") as f:
        np.savez_compressed(f, gains=arrays["gains"], u_ref=arrays["u_ref"],
                            x_ref=arrays["x_ref"],
                            meta=np.array(json.dumps(data.meta, sort_keys=True)))
    return path, gains_path
