"""Policy distillation: an expert's demonstrations compressed into a hybrid controller.

Per (system, expert): the expert's noisy demonstrations from the hanging-down reset
(:data:`hybrid_ppl.experts.DEMOS`; stored under ``<out>/demos/`` and regenerated from the expert
when missing, which needs the ``[experts]`` extra), the closed-loop rAR-HMM fitted by EM on
``(x, u)`` jointly in the trig observation for each controller family, and
:class:`~hybrid_ppl.HybridController` evaluated on fresh rollouts from the same reset with the
process noise: success (:func:`hybrid_ppl.envs.base.upright`) with a Wilson interval, parameter
counts of expert and hybrid policy, controller step latency. Results go to
``<out>/<system>-<expert>.json``, one entry per controller family, written as each finishes (a
rerun resumes).

    from hybrid_ppl.experiments import distill
    distill.run(["pendulum"], ["sac"], distill.QUICK, "results/distill-quick")
"""

from __future__ import annotations

import dataclasses
import importlib
import json
import time
from dataclasses import dataclass
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from .. import envs
from ..components import LinearFeedback, Neural
from ..config import require_x64
from ..control import HybridController
from ..envs import base
from ..experts import DEMOS, EXPERTS, SYSTEMS
from ..model import RARHMM
from .records import check_names, compile_seconds, load, machine, versions, write_json

#: The paper's three controller families (its text's main result uses "ar1"), and both
#: extensions combined. Degree 3 is what the authors' code used for the SAC imitation.
FAMILIES = {
    "linear": LinearFeedback(degree=1, lags=0),
    "polynomial": LinearFeedback(degree=3, lags=0),
    "ar1": LinearFeedback(degree=1, lags=1),
    "ar1-polynomial": LinearFeedback(degree=3, lags=1),
}
LABELS = {"linear": "linear feedback", "polynomial": "polynomial (degree 3)",
          "ar1": "1-step auto-regressive", "ar1-polynomial": "1-step AR, polynomial (degree 3)"}


@dataclass(frozen=True)
class Protocol:
    """Budgets of a distillation study. ``num_demos`` of the stored demonstrations are used;
    every family is fitted once per seed of ``fit_seeds`` (k-means initialisations), and every
    fit is evaluated on ``num_eval`` rollouts of ``eval_steps`` from the hanging-down reset,
    seeded ``eval_seed`` (the demonstrations use :data:`~hybrid_ppl.experts.DEMOS`' seed 0)."""

    num_states: int = 5
    hidden: int = 16  # the link's width; 24 (the identification study's) succeeded equally
    link_steps: int = 20  # the link's Adam steps per M-step and weight prior std: the values
    link_scale: float = 1.0  # the committed results were fitted with (not Neural's defaults)
    observation: str = "trig"
    num_demos: int = 50
    em_iters: int = 100
    restarts: int = 1
    fit_seeds: tuple[int, ...] = (0, 1, 2)
    num_eval: int = 50
    eval_steps: int = 750
    eval_seed: int = 1
    choice: str = "mode"
    families: tuple[str, ...] = tuple(FAMILIES)
    # DAgger (off by default): per round, ``dagger_rollouts`` rollouts of the current
    # best-objective hybrid controller (seeds dagger_seed + round, the same reset and noise),
    # labelled with the expert's actions at the visited states (``<expert>.label``), are added
    # to the demonstrations and every seed is refitted on the aggregate. Measured on cart-pole
    # with the iLQR expert it lowered success both with the old expert (1-step AR family) and
    # with the current re-plan-every-step one (polynomial family, redrawn demonstrations):
    # results/distill/dagger.md
    dagger_rounds: int = 0
    dagger_rollouts: int = 10
    dagger_seed: int = 1000


FULL = Protocol()
QUICK = Protocol(num_demos=20, em_iters=40, fit_seeds=(0,), num_eval=20,
                 families=("polynomial",))


def wilson(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion (95 % for z = 1.96)."""
    if n < 1 or not 0 <= successes <= n:
        raise ValueError(f"successes/n: expected 0 <= successes <= n, n >= 1; got "
                         f"{successes}/{n}")
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return float(max(0.0, centre - half)), float(min(1.0, centre + half))


# ---- demonstrations --------------------------------------------------------------------------
def _expert(expert: str):
    return importlib.import_module(f"hybrid_ppl.experts.{expert}")


_DAGGER = ("dagger_rounds", "dagger_rollouts", "dagger_seed")


def stored_protocol(protocol: Protocol) -> dict:
    """The protocol as stored (JSON types); without DAgger (``dagger_rounds == 0``) its DAgger
    fields are left out, so results stored before the option existed still resume."""
    proto = json.loads(json.dumps(dataclasses.asdict(protocol)))  # tuples as lists
    if protocol.dagger_rounds == 0:
        for k in _DAGGER:
            del proto[k]
    return proto


def demonstrations(system: str, expert: str, directory) -> envs.Dataset:
    """The stored demonstrations ``<directory>/<expert>-<system>.npz``; made by the expert (the
    ``[experts]`` extra) and stored when missing."""
    if system not in SYSTEMS:
        raise ValueError(f"system: expected one of {SYSTEMS}, got {system!r}")
    if expert not in EXPERTS:
        raise ValueError(f"expert: expected one of {EXPERTS}, got {expert!r}")
    path = Path(directory) / f"{expert}-{system}.npz"
    if not path.exists():
        try:
            module = _expert(expert)
            made = module.demonstrations(system, DEMOS)
        except ImportError as err:
            raise RuntimeError(f"{path} is missing and making it needs the expert's library "
                               f"({err.name}): pip install -e '.[experts]'") from err
        data = made[0] if isinstance(made, tuple) else made
        path.parent.mkdir(parents=True, exist_ok=True)
        data.save(path)
    return envs.Dataset.load(path)


def expert_params(system: str, expert: str, demos: envs.Dataset):
    """The expert's parameter count: from its demonstrations' metadata, else from its module."""
    n = demos.meta.get("num_params")
    if n is None:
        try:
            n = _expert(expert).num_params(system)
        except (ImportError, AttributeError, ValueError, OSError):  # no expert here
            return None
    return int(n)


def observed(demos: envs.Dataset, system: str, observation: str, num: int):
    """``(obs (N, T, D), act (N, T, U))`` of the first ``num`` demonstrations in ``observation``
    (recomputed from the recorded states)."""
    if num > demos.num_rollouts:
        raise ValueError(f"num_demos: {num} requested, {demos.num_rollouts} stored")
    sys_ = envs.get_system(system)
    obs = np.asarray(sys_.observe(jnp.asarray(demos.state[:num]), observation))
    return obs, demos.act[:num]


# ---- one entry -------------------------------------------------------------------------------
def spec(system: str, family: str, protocol: Protocol) -> RARHMM:
    """The closed-loop rAR-HMM of one controller family."""
    if family not in FAMILIES:
        raise ValueError(f"family: expected one of {tuple(FAMILIES)}, got {family!r}")
    sys_ = envs.get_system(system)
    D = sys_.OBS_DIMS[protocol.observation]
    link = Neural((protocol.hidden,), num_steps=protocol.link_steps,
                  weight_scale=protocol.link_scale)
    return RARHMM(protocol.num_states, D, sys_.ACT_DIM, transitions=link,
                  controls=FAMILIES[family])


def evaluate(ctrl: HybridController, system: str, protocol: Protocol):
    """Closed-loop rollouts of the controller on the true system: the Dataset and the success
    flags ``(N,)``."""
    data = envs.rollout(system, ctrl.policy, protocol.eval_seed, protocol.num_eval,
                        protocol.eval_steps, observation=protocol.observation, init="local",
                        policy_args=ctrl.policy_args, policy_state=ctrl.init())
    return data, np.asarray(base.upright(envs.get_system(system), data.state))


def latency(ctrl: HybridController, x, repeats: int = 5, steps: int = 500) -> dict:
    """Controller step latency in microseconds: one jitted step called from Python (best of
    ``repeats`` loops of ``steps``), and the cost per step inside a compiled rollout."""
    carry = ctrl.init()
    u, carry = ctrl.step(carry, x)
    jax.block_until_ready(u)
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(steps):
            u, carry = ctrl.step(carry, x)
        jax.block_until_ready(u)
        best = min(best, (time.perf_counter() - t0) / steps)
    xs = jnp.broadcast_to(jnp.asarray(x), (1, steps, x.shape[-1]))
    ctrl.trace(xs)  # compile
    t0 = time.perf_counter()
    for _ in range(repeats):
        ctrl.trace(xs)
    in_scan = (time.perf_counter() - t0) / (repeats * steps)
    return {"python_call_us": best * 1e6, "in_scan_us": in_scan * 1e6}


def _fit_seeds(s: RARHMM, obs, act, system: str, protocol: Protocol, umax: float):
    """Fit ``s`` with every seed of ``protocol.fit_seeds`` and evaluate each fit: ``(runs,
    fits, best)`` with ``best`` the index of the best training objective."""
    runs, fits = [], []
    for seed in protocol.fit_seeds:
        t0 = time.perf_counter()
        fit = s.fit(obs, act, num_iters=protocol.em_iters, restarts=protocol.restarts,
                    seed=seed, progress=False)
        fit_s = time.perf_counter() - t0
        t1 = time.perf_counter()
        _, ok = evaluate(HybridController(fit, choice=protocol.choice, umax=umax), system,
                         protocol)
        fits.append(fit)
        runs.append({"seed": seed, "successes": int(ok.sum()), "success_flags": ok.tolist(),
                     "objective": float(fit.objective), "converged": bool(fit.converged),
                     "em_iterations": int(len(fit.history)), "fit_seconds": fit_s,
                     "eval_seconds": time.perf_counter() - t1})
    return runs, fits, int(np.argmax([r["objective"] for r in runs]))


def relabelled(ctrl: HybridController, system: str, protocol: Protocol, label, round_: int,
               num_steps: int):
    """One DAgger round's data: ``protocol.dagger_rollouts`` closed-loop rollouts of ``ctrl``
    of ``num_steps`` (the demonstrations' length, so they stack with them; seed
    ``protocol.dagger_seed + round_``, the evaluation's reset and noise) with the expert's
    actions at the visited states, ``label(states (N, T, S)) -> (N, T, U)``, as their actions.
    Returns ``(obs (N, T, D), labels (N, T, U), info)``."""
    t0 = time.perf_counter()
    data = envs.rollout(system, ctrl.policy, protocol.dagger_seed + round_,
                        protocol.dagger_rollouts, num_steps,
                        observation=protocol.observation, init="local",
                        policy_args=ctrl.policy_args, policy_state=ctrl.init())
    t1 = time.perf_counter()
    labels = np.asarray(label(np.asarray(data.state)), dtype=np.float64)
    if labels.shape != data.act.shape or not np.all(np.isfinite(labels)):
        raise ValueError(f"label: expected finite actions {data.act.shape}, got "
                         f"{labels.shape}")
    ok = np.asarray(base.upright(envs.get_system(system), data.state))
    info = {"learner_successes": int(ok.sum()), "rollout_seconds": t1 - t0,
            "label_seconds": time.perf_counter() - t1,
            "label_gap_mean": float(np.mean(np.abs(labels - data.act)))}
    return np.asarray(data.obs), labels, info


def run_entry(system: str, expert: str, family: str, protocol: Protocol, demos,
              fits_dir=None, label=None) -> dict:
    """Fit one controller family on the demonstrations with every seed of
    ``protocol.fit_seeds`` and evaluate each fit: the stored entry. Its headline is the fit with
    the best training objective (what restarts would pick); the spread over seeds is kept too.
    That fit is saved as ``<fits_dir>/<system>-<expert>-<family>.npz`` when ``fits_dir`` is
    given.

    With ``protocol.dagger_rounds > 0`` the headline fit of each round drives
    :func:`relabelled` (``label``: the expert's labeller, default ``<expert>.label(system,
    states)``), the data are aggregated and every seed refitted; the entry is the last round's,
    with every round's per-seed successes under ``"dagger"``."""
    obs, act = observed(demos, system, protocol.observation, protocol.num_demos)
    s = spec(system, family, protocol)
    umax = float(envs.get_system(system).Params().umax)
    if protocol.dagger_rounds and label is None:
        module = _expert(expert)

        def label(states):
            return module.label(system, states)
    rounds = []
    with compile_seconds() as c:
        runs, fits, best = _fit_seeds(s, obs, act, system, protocol, umax)
        for r in range(protocol.dagger_rounds):
            ctrl = HybridController(fits[best], choice=protocol.choice, umax=umax)
            new_obs, new_act, info = relabelled(ctrl, system, protocol, label, r,
                                                   obs.shape[1])
            obs, act = np.concatenate([obs, new_obs]), np.concatenate([act, new_act])
            rounds.append({"round": r, "seed_successes": [x["successes"] for x in runs],
                           **info})
            runs, fits, best = _fit_seeds(s, obs, act, system, protocol, umax)
    fit, head = fits[best], runs[best]
    if fits_dir is not None:
        Path(fits_dir).mkdir(parents=True, exist_ok=True)
        fit.save(Path(fits_dir) / f"{system}-{expert}-{family}.npz")
    k, n = head["successes"], protocol.num_eval
    rates = np.array([r["successes"] for r in runs]) / n
    demo_ok = demos.meta.get("success")
    ctrl = HybridController(fit, choice=protocol.choice, umax=umax)
    return {
        "family": family, "label": LABELS[family], "num_states": protocol.num_states,
        "seed": head["seed"], "successes": k, "num_eval": n, "success_rate": k / n,
        "wilson95": list(wilson(k, n)), "success_flags": head["success_flags"],
        "seed_success_rates": rates.tolist(), "success_median_over_seeds": float(
            np.median(rates)), "success_worst_over_seeds": float(rates.min()),
        "hybrid_num_params": int(fit.num_params),
        "controller_num_params": int(sum(np.size(v) for v in fit.controllers().values())),
        "expert_num_params": expert_params(system, expert, demos),
        "expert_demo_success": None if demo_ok is None else float(np.mean(demo_ok)),
        "compile_seconds": c[0], "runs": runs, "latency": latency(ctrl, obs[0, 0]),
        **({"dagger": rounds + [{"round": len(rounds), "seed_successes": [
            x["successes"] for x in runs]}]} if rounds else {}),
    }


# ---- the study -------------------------------------------------------------------------------
def run(systems, experts, protocol: Protocol = FULL, out="results/distill",
        progress: bool = True, fresh: bool = False, demos_dir=None) -> dict:
    """Run (or resume) the study; returns ``{"<system>-<expert>": result}`` as written to
    ``out``. Demonstrations come from ``demos_dir`` (default ``<out>/demos``)."""
    require_x64()
    systems = check_names("systems", systems, SYSTEMS)
    experts = check_names("experts", experts, EXPERTS)
    check_names("protocol.families", protocol.families, FAMILIES)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    demos_dir = out / "demos" if demos_dir is None else Path(demos_dir)
    for k in _DAGGER:
        v = getattr(protocol, k)
        if isinstance(v, bool) or not isinstance(v, int) or v < (1 if k == "dagger_rollouts"
                                                                  else 0):
            raise ValueError(f"protocol.{k}: expected an int >= "
                             f"{1 if k == 'dagger_rollouts' else 0}, got {v!r}")
    proto = stored_protocol(protocol)
    units = [(s, e, f) for s in systems for e in experts for f in protocol.families]
    bar = None
    if progress:
        from tqdm.auto import tqdm
        bar = tqdm(total=len(units), unit="policy")
    results = {}
    for s, e, f in units:
        name = f"{s}-{e}"
        path = out / f"{name}.json"
        if name not in results:
            jax.clear_caches()
            if path.exists() and not fresh:
                results[name] = load(path)
                if results[name]["protocol"] != proto:
                    raise ValueError(f"out: {path} holds a study with another protocol; pass "
                                     "fresh=True (--fresh) or choose another out")
            else:
                results[name] = {"system": s, "expert": e, "protocol": proto,
                                 "demos": dataclasses.asdict(DEMOS), "machine": machine(),
                                 "versions": versions(), "entries": {}}
        if f not in results[name]["entries"]:
            if bar is not None:
                bar.set_description(f"{s} {e} {f}")
            demos = demonstrations(s, e, demos_dir)
            results[name]["entries"][f] = run_entry(s, e, f, protocol, demos, out / "fits")
            write_json(path, results[name])
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    return results
