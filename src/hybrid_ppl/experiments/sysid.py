"""The system-identification study: every model x size on 24 splits of 5 tasks, all horizons.

The protocol (``docs/protocol.md``): per task a pool of 25 exploration rollouts and a test set of
5 rollouts of 250 steps from the environments; 24 splits of 10 pool rollouts; one model per split
and size; the mode-rollout NMSE at every horizon on the test set (and on its first 100 steps, the
authors' code's test length). Results go to ``<out>/<task>.json`` (+ ``.csv``), one entry per
(model, size), written as each finishes: a rerun continues where an interrupted one stopped and,
the timings aside, writes the same file.

    from hybrid_ppl.experiments import sysid
    sysid.run(["pendulum-trig"], ["rarhmm", "fnn"], sysid.QUICK, "results/quick/sysid")
"""

from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import jax
import numpy as np

from .. import envs
from ..components import AutoRegressive, Neural, PolynomialAutoRegressive
from ..config import require_x64
from ..model import ARHMM, RARHMM
from .records import check_names, compile_seconds, load, machine, versions, write_json

BASELINES = ("fnn", "rnn", "lstm", "gp")
# beyond the paper, whose models learn the jump of 2 pi where a joint angle wraps: the same
# families modelling the angle's increments taken the short way round (the HMMs with
# ``RARHMM(angles=...)``, the baselines fitted with the system's box), only on the tasks whose
# limits have a periodic column
WRAPPED = tuple(f"{m}-wrapped" for m in ("rarhmm", "ensemble", "quadratic", "arhmm") + BASELINES)
MODELS = ("rarhmm", "ensemble", "quadratic", "quadratic-ensemble", "arhmm") + BASELINES + WRAPPED
LABELS = {"rarhmm": "rAR-HMM", "ensemble": "rAR-HMM ensemble", "quadratic": "quadratic rAR-HMM",
          "quadratic-ensemble": "quadratic rAR-HMM ensemble", "arhmm": "AR-HMM", "fnn": "FNN",
          "rnn": "RNN", "lstm": "LSTM", "gp": "GP"}
LABELS |= {w: f"{LABELS[w.removesuffix('-wrapped')]}, wrapped increments" for w in WRAPPED}
HMMS = ("rarhmm", "ensemble", "quadratic", "quadratic-ensemble", "arhmm", "rarhmm-wrapped",
        "ensemble-wrapped", "quadratic-wrapped", "arhmm-wrapped")
LONG = (1, 5, 10, 15, 20, 25)


@dataclass(frozen=True)
class Task:
    """One system in one observation space: ``env``, ``observation``, rollout length of the
    training pool, forecast horizons, width of the rAR-HMM's neural link, whether the GP runs."""

    env: str
    observation: str
    num_steps: int
    horizons: tuple[int, ...] = LONG
    hidden: int = 24
    gp: bool = True
    act: bool = True
    # the (r)AR-HMM dynamics prior's shrinkage to the pooled linear fit (GaussianRegression),
    # chosen on independent data draws (benchmarks/README.md): 50 in the smooth trig spaces; 0
    # where a rare discontinuous regime (the ball's bounce, the joint space's angle wrap) would
    # be pulled onto the pooled dynamics. Stored with each entry.
    shrinkage: float = 0.0
    # every model's forecast states stay in the training range widened by this fraction of its
    # width (FitResult.forecast). 1 on every task: the range itself (0) bounds the trig spaces'
    # rollouts at the velocity saturation and helped on independent draws, but it cut the
    # study's splits whose data miss one of the limits (benchmarks/README.md). Stored with each
    # entry; an entry stored with another value is recomputed.
    clip: float | None = 1.0
    # every model's forecast states also stay inside the system's state limits
    # (hp.envs.limits: the velocity clips, cos and sin in [-1, 1], the joint angle wrapped into
    # [-pi, pi) as the observation is): a rollout then saturates where the system does and
    # wraps where the observation does. Chosen on the 20 independent draws of
    # benchmarks/bench_bounds.py (on if the mean h = 25 NMSE falls and h = 1 does not rise):
    # on in every space (benchmarks/README.md; in pendulum joint, while the box clipped the
    # angle at +-pi instead of wrapping it, the rule turned it off). Stored with each entry
    # (:meth:`limits_tag`); an entry stored with another value is recomputed.
    limits: bool = False

    def bounds(self):
        """The forecast ``bounds`` of every model: the system's limits, or None."""
        return envs.limits(self.env, self.observation) if self.limits else None

    def limits_tag(self):
        """What an entry stores of its bounds: False (none), True (the limits, a plain box) or
        "wrapped" (the limits with periodic angles; entries stored as True before the angles
        wrapped are recomputed)."""
        if not self.limits:
            return False
        return "wrapped" if np.any(self.bounds().periodic) else True


TASKS = {
    "ball": Task("ball", "joint", 150, (1, 20, 40, 60, 80, 100), hidden=16, gp=False, act=False),
    "pendulum-joint": Task("pendulum", "joint", 250, limits=True),
    "pendulum-trig": Task("pendulum", "trig", 250, shrinkage=50.0, limits=True),
    "cartpole-joint": Task("cartpole", "joint", 250, limits=True),
    "cartpole-trig": Task("cartpole", "trig", 250, shrinkage=50.0, limits=True),
}


@dataclass(frozen=True)
class Protocol:
    """Sizes, seeds and budgets of a study. ``grids[model]`` lists the sizes (K for the HMMs,
    hidden width for the networks, ``0`` for the GP's one configuration); ``ball_k`` replaces the
    HMM grid on the ball (the paper's K = 2); ``link_steps, link_scale``: the rAR-HMM's neural
    link, Adam steps per M-step and weight prior std (not the library's 20 and 1: chosen on
    independent data draws, ``benchmarks/README.md``); ``members``: fits per split of the
    ``ensemble`` family, the rAR-HMM from seeds ``fit_seed, ..., fit_seed + members - 1``
    forecasting with their mean (:class:`hybrid_ppl.Ensemble`; stored with each entry, and its
    first member is the ``rarhmm`` entry's fit), and likewise of ``quadratic-ensemble`` from the
    ``quadratic`` family. The forecast bound is the task's (:attr:`Task.clip`)."""

    num_pool: int = 25
    num_per_split: int = 10
    num_splits: int = 24
    num_test: int = 5
    test_steps: int = 250
    short_test_steps: int = 100
    em_iters: int = 100
    restarts: int = 1
    pool_seed: int = 0
    test_seed: int = 1
    split_seed: int = 0
    fit_seed: int = 0
    grids: dict = field(default_factory=lambda: {
        "rarhmm": (3, 5, 7, 9), "ensemble": (5, 9), "quadratic": (3, 5, 7, 9),
        "quadratic-ensemble": (5, 9),
        "arhmm": (3, 5, 7, 9), "fnn": (16, 32, 64, 128, 256, 512), "rnn": (16, 32, 64, 128, 256),
        "lstm": (16, 32, 64, 128), "gp": (0,)})
    ball_k: tuple[int, ...] = (2,)
    link_steps: int = 100
    link_scale: float = 10.0
    members: int = 4

    def sizes(self, model: str, task: str) -> tuple[int, ...]:
        if model in HMMS and task == "ball":
            return tuple(self.ball_k)
        return tuple(self.grids.get(model.removesuffix("-wrapped"), ()))


FULL = Protocol()
QUICK = Protocol(num_splits=3, em_iters=50, members=2, grids={
    "rarhmm": (5,), "ensemble": (5,), "quadratic": (5,), "quadratic-ensemble": (5,),
    "arhmm": (5,), "fnn": (32,), "rnn": (32,), "lstm": (32,), "gp": (0,)})
#: The families a quick run fits unless told otherwise: the paper's and the linear ensemble
#: (which reuses the rAR-HMM's compiled programs). The quadratic and the wrapped families
#: compile programs of their own (30 s per task on 2 cores for the quadratic ones, a third of a
#: quick run); ``models=`` adds them.
QUICK_MODELS = tuple(m for m in MODELS if not m.startswith("quadratic") and m not in WRAPPED)


# ---- data ----------------------------------------------------------------------------------
def task_data(task: str, protocol: Protocol):
    """``(pool, test, splits)``: the 25-rollout training pool and the test set (Datasets) and the
    ``(num_splits, num_per_split)`` pool indices of the splits."""
    t = TASKS[task]
    pool = envs.random_rollouts(t.env, seed=protocol.pool_seed, num_rollouts=protocol.num_pool,
                                num_steps=t.num_steps, observation=t.observation)
    test = envs.random_rollouts(t.env, seed=protocol.test_seed, num_rollouts=protocol.num_test,
                                num_steps=protocol.test_steps, observation=t.observation)
    idx = envs.splits(protocol.num_pool, protocol.num_per_split, protocol.num_splits,
                      seed=protocol.split_seed)
    return pool, test, idx


def evaluations(task: str, protocol: Protocol) -> dict:
    """``{key: steps}``: the test rollouts every fit is scored on, cut to ``steps``. ``test``:
    the protocol's; ``test100``: the authors' code's 100 steps (where the horizons fit in them);
    ``test<n>``: the training rollouts' length ``n`` where it is shorter than the test's (the
    ball: the test's later steps hold slower bounces than any training rollout reaches)."""
    t = TASKS[task]
    out = {"test": protocol.test_steps}
    if t.horizons[-1] < protocol.short_test_steps - 1:
        out[f"test{protocol.short_test_steps}"] = protocol.short_test_steps
    if t.horizons[-1] < t.num_steps - 1 and t.num_steps < protocol.test_steps:
        out[f"test{t.num_steps}"] = t.num_steps
    return out


def scored_tests(entry: dict) -> list[str]:
    """The keys of an entry's (or the simulator's) scores: ``test`` and its shortened
    versions (``test100``, ``test150``: :func:`evaluations`)."""
    return [k for k in entry if k == "test" or k[:4] == "test" and k[4:].isdigit()]


def stale(entry: dict, task: str) -> bool:
    """Scored with other forecast bounds than the task's (:attr:`Task.clip`,
    :attr:`Task.limits`), or before a bound existed, or an HMM fitted with another shrinkage
    than its family's (:func:`shrinkage`): the next run recomputes it."""
    t = TASKS[task]
    hmm = "shrinkage" in entry or "test_loglik_per_step" in entry
    return (entry.get("clip") != t.clip or entry.get("limits", False) != t.limits_tag()
            or hmm and entry.get("shrinkage") != shrinkage(entry.get("key", ""), task))


def simulator(task: str, protocol: Protocol, test=None) -> dict:
    """``{key: {h: NMSE}}`` (keys of :func:`evaluations`) of the noise-free simulator on the
    test set: from every test step's true state, the system's deterministic ``step`` with the
    recorded actions, scored as the models are. A floor no model forecasting from the
    observations can be expected to beat (its error is the process noise's)."""
    from .. import forecast
    t = TASKS[task]
    if test is None:
        test = task_data(task, protocol)[1]
    system = envs.get_system(t.env)
    params = system.Params()
    H = t.horizons[-1]

    def rollout(x, acts):  # (S,), (H, U) -> (H, D): observations after 1..H steps
        def body(x, a):
            x = system.step(params, x, a)
            return x, system.observe(x, t.observation)
        return jax.lax.scan(body, x, acts)[1]

    # one rollout of the whole test set: a shortened test's targets are a subset of its own
    N, T = test.act.shape[:2]
    window = np.minimum(np.arange(T)[:, None] + np.arange(H), T - 1)  # (T, H) action steps
    pred = np.asarray(jax.jit(jax.vmap(jax.vmap(rollout)))(test.state, test.act[:, window]))
    out = {}
    for key, n in evaluations(task, protocol).items():  # pred (N, T, H, D)
        scores = forecast.mean_nmse(test.obs[:, :n], pred[:, :n], np.full(N, n), t.horizons, 0)
        out[key] = {str(h): float(v) for h, v in scores.items()}
    return out


def _arrays(data, task: Task):
    obs = np.asarray(data.obs)
    act = np.asarray(data.act) if task.act else np.zeros(obs.shape[:2] + (0,))
    return obs, act


# ---- model families --------------------------------------------------------------------------
@dataclass(frozen=True)
class EM:
    """The (r)AR-HMM family as a baseline-style spec: ``fit_many`` runs EM on all splits as one
    compiled program (:func:`hybrid_ppl.fit_em_many`)."""

    spec: RARHMM
    num_iters: int
    restarts: int

    def fit_many(self, datasets, seed: int = 0):
        from ..fit import fit_em_many
        return fit_em_many(self.spec, list(datasets), num_iters=self.num_iters,
                           restarts=self.restarts, seed=seed, progress=False)


@dataclass(frozen=True)
class EnsembleEM:
    """``members`` seeds of an :class:`EM` family per split, kept together: ``fit_many`` gives
    one :class:`hybrid_ppl.Ensemble` per dataset (seeds ``seed, ..., seed + members - 1``, each
    run over all splits as one compiled program)."""

    em: EM
    members: int

    def fit_many(self, datasets, seed: int = 0):
        from ..fit import Ensemble
        runs = [self.em.fit_many(datasets, seed=seed + m) for m in range(self.members)]
        return [Ensemble(fits) for fits in zip(*runs, strict=True)]


def applies(model: str, task: str) -> bool:
    """Whether the study fits ``model`` on ``task``: the GP not on the ball (as the paper), the
    wrapped families only where an observed angle wraps."""
    t = TASKS[task]
    if model.removesuffix("-wrapped") == "gp" and not t.gp:
        return False
    return model not in WRAPPED or t.limits_tag() == "wrapped"


# The wrapped HMM families' shrinkage to the pooled fit: their features see the angle on the
# circle, where the pooled fit is a smooth global model, as in the trig spaces. Chosen on the
# 20 independent draws (benchmarks/README.md, "Regimes on the circle"): 50 lowered the mean
# h = 25 NMSE on every joint setting and left h = 1 level.
WRAPPED_SHRINKAGE = 50.0


def shrinkage(model: str, task: str) -> float:
    """The (r)AR-HMM dynamics prior's shrinkage of ``model`` on ``task``
    (:attr:`Task.shrinkage`, or :data:`WRAPPED_SHRINKAGE` for a wrapped HMM family)."""
    return WRAPPED_SHRINKAGE if model in WRAPPED and model in HMMS else TASKS[task].shrinkage


def family(model: str, size: int, task: str, obs_dim: int, act_dim: int,
           protocol: Protocol):
    """The spec of one (model, size): an object with ``fit_many(datasets, seed)`` (a wrapped
    HMM's has the task's periodic columns as ``angles``; a wrapped baseline's is its family's,
    and :func:`run_entry` fits it with the task's box)."""
    t = TASKS[task]
    angles = ()
    prior = replace(AutoRegressive().prior, shrinkage=shrinkage(model, task))
    if model in WRAPPED:
        model = model.removesuffix("-wrapped")
        angles = t.bounds().angles
    dyn = AutoRegressive(prior=prior)
    if model in ("rarhmm", "ensemble", "quadratic", "quadratic-ensemble"):
        if model.startswith("quadratic"):  # regimes quadratic in [x, u] (beyond the paper)
            dyn = PolynomialAutoRegressive(prior=prior, degree=2)
        link = Neural((t.hidden,), num_steps=protocol.link_steps,
                      weight_scale=protocol.link_scale)
        em = EM(RARHMM(size, obs_dim, act_dim, transitions=link, dynamics=dyn, angles=angles),
                protocol.em_iters, protocol.restarts)
        return EnsembleEM(em, protocol.members) if model.endswith("ensemble") else em
    if model == "arhmm":
        return EM(ARHMM(size, obs_dim, act_dim, dynamics=dyn, angles=angles), protocol.em_iters,
                  protocol.restarts)
    if model in ("fnn", "rnn", "lstm"):
        from ..baselines import neural
        return {"fnn": neural.FNN, "rnn": neural.RNN, "lstm": neural.LSTM}[model](
            width=size, clip_margin=t.clip)
    if model == "gp":
        from ..baselines import gp
        return gp.GP(clip_margin=t.clip)
    raise ValueError(f"models: unknown model {model!r}; expected some of {MODELS}")


def _summary(values, higher_is_better: bool = False) -> dict:
    v = np.asarray(values, float)
    return {"mean": float(np.mean(v)), "std": float(np.std(v)), "median": float(np.median(v)),
            "worst": float(np.min(v) if higher_is_better else np.max(v)), "values": v.tolist()}


def run_entry(task: str, model: str, size: int, protocol: Protocol, data=None) -> dict:
    """Fit one (model, size) on every split and score every fit: the stored entry."""
    t = TASKS[task]
    pool, test, idx = data if data is not None else task_data(task, protocol)
    obs, act = _arrays(pool, t)
    tobs, tact = _arrays(test, t)
    spec = family(model, size, task, obs.shape[-1], act.shape[-1], protocol)
    datasets = [(obs[i], act[i]) for i in idx]
    t0 = time.perf_counter()
    # a wrapped baseline is fitted with the task's box (a wrapped HMM's spec has the angles)
    wrapped = {"bounds": t.bounds()} if model in WRAPPED and model not in HMMS else {}
    with compile_seconds() as c_fit:
        fits = spec.fit_many(datasets, seed=protocol.fit_seed, **wrapped)
    fit_s = time.perf_counter() - t0
    evals = {k: (tobs[:, :n], tact[:, :n]) for k, n in evaluations(task, protocol).items()}
    scores, eval_s = {k: [] for k in evals}, []
    hmm = isinstance(spec, EM | EnsembleEM)
    clip = {"clip": t.clip} if hmm else {}  # the baselines' is in spec
    bounds = t.bounds()
    with compile_seconds() as c_eval:
        for f in fits:
            t1 = time.perf_counter()
            for k, (o, a) in evals.items():
                scores[k].append(f.nmse(o, a, horizons=t.horizons, bounds=bounds, **clip))
            eval_s.append(time.perf_counter() - t1)
    entry = {
        "model": LABELS[model], "key": model, "size": int(size),
        "num_params": int(fits[0].num_params), "clip": t.clip, "limits": t.limits_tag(),
        "fit_seconds": fit_s, "fit_compile_seconds": c_fit[0],
        "eval_seconds_first": eval_s[0], "eval_compile_seconds": c_eval[0],
        "eval_seconds_median": float(np.median(eval_s[1:] if len(eval_s) > 1 else eval_s)),
    }
    for k, rows in scores.items():
        entry[k] = {str(h): _summary([r[h] for r in rows]) for h in t.horizons}
    if hmm:
        steps = tobs.shape[0] * tobs.shape[1]
        ll = [float(np.sum(f.log_likelihood(tobs, tact))) / steps for f in fits]
        entry["test_loglik_per_step"] = _summary(ll, higher_is_better=True)
        entry["converged"] = [bool(f.converged) for f in fits]
        entry["shrinkage"] = shrinkage(model, task)
    if isinstance(spec, EnsembleEM):
        entry["members"] = spec.members
    return entry


# ---- storage ---------------------------------------------------------------------------------
def _protocol_dict(protocol: Protocol, task: str) -> dict:
    """What every entry's numbers depend on, plus the size grids (which only say which entries
    exist: a rerun with a new family or size adds entries to a stored study)."""
    d = dataclasses.asdict(protocol)
    d["grids"] = {m: list(protocol.sizes(m, task)) for m in MODELS}
    d.pop("ball_k")
    d.pop("members")  # the ensemble's, stored with each of its entries
    d["task"] = dataclasses.asdict(TASKS[task])
    d["task"].pop("shrinkage")  # a model setting, stored with each (r)AR-HMM entry
    d["task"].pop("clip")  # evaluation settings, stored with each entry
    d["task"].pop("limits")
    return json.loads(json.dumps(d))


def _write(path: Path, result: dict) -> None:
    write_json(path, result)
    rows = ["task,model,size,num_params,test,horizon,mean,std,median,worst,fit_seconds"]
    for e in result["entries"].values():
        for k in scored_tests(e):
            for h, s in e[k].items():
                rows.append(f"{result['task']},{e['model']},{e['size']},{e['num_params']},{k},"
                            f"{h},{s['mean']:.6g},{s['std']:.6g},{s['median']:.6g},"
                            f"{s['worst']:.6g},{e['fit_seconds']:.3f}")
    path.with_suffix(".csv").write_text("\n".join(rows) + "\n")


def run(tasks, models, protocol: Protocol = FULL, out="results/sysid", progress: bool = True,
        fresh: bool = False, redo: bool = False) -> dict:
    """Run (or resume) the study; returns ``{task: result dict}`` as written to ``out``.
    ``redo``: recompute the selected (task, model, size) entries even where they are stored
    (the others are kept)."""
    require_x64()
    tasks, models = check_names("tasks", tasks, TASKS), check_names("models", models, MODELS)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    units = [(t, m, s) for t in tasks for m in models if applies(m, t)
             for s in protocol.sizes(m, t)]
    results = {}
    for t in tasks:
        path = out / f"{t}.json"
        proto = _protocol_dict(protocol, t)
        if path.exists() and not fresh:
            old = load(path)
            if _without_grids(old["protocol"]) != _without_grids(proto):
                raise ValueError(f"out: {path} holds a study with another protocol; pass "
                                 "fresh=True (--fresh) to overwrite it or choose another out")
            grids = old["protocol"]["grids"]
            for m, sizes in proto["grids"].items():
                grids[m] = sorted(set(grids.get(m, [])) | set(sizes))
            results[t] = old
        else:
            results[t] = {"task": t, "protocol": proto, "machine": machine(),
                          "versions": versions(), "entries": {}}
    bar = None
    if progress:
        from tqdm.auto import tqdm
        bar = tqdm(total=len(units) * protocol.num_splits, unit="fit")
    data = {}
    for t, m, s in units:
        key = f"{m}/{s}"
        stored = results[t]["entries"].get(key)
        # stored, scored on every test of the protocol with the task's forecast bound, and (an
        # ensemble's) with its members
        done = (stored is not None and all(k in stored for k in evaluations(t, protocol))
                and not stale(stored, t)
                and stored.get("members", protocol.members) == protocol.members)
        if done and not redo:
            if bar is not None:
                bar.update(protocol.num_splits)
            continue
        if bar is not None:
            bar.set_description(f"{t} {LABELS[m]} {s}")
        if t not in data:
            # one task's data and compiled programs at a time: a process holding every task's
            # programs can exhaust the kernel's memory-map limit (LLVM "Cannot allocate memory")
            if data:
                jax.clear_caches()
            data = {t: task_data(t, protocol)}
        results[t]["entries"][key] = run_entry(t, m, s, protocol, data[t])
        _write(out / f"{t}.json", results[t])
        if bar is not None:
            bar.update(protocol.num_splits)
    if bar is not None:
        bar.close()
    for t in tasks:  # the reference every family is measured against
        if "simulator" not in results[t]:
            results[t]["simulator"] = simulator(t, protocol, data[t][1] if t in data else None)
            _write(out / f"{t}.json", results[t])
    return results


def _without_grids(protocol: dict) -> dict:
    return {k: v for k, v in protocol.items() if k != "grids"}


def best(result: dict, test: str = "test") -> dict:
    """Per model family the entry of its best size: lowest mean over horizons of the log mean
    NMSE (the paper reports each family at its best size)."""
    out = {}
    for e in result["entries"].values():
        if test not in e:
            continue
        score = np.mean([np.log(max(s["mean"], 1e-300)) for s in e[test].values()])
        if e["model"] not in out or score < out[e["model"]][0]:
            out[e["model"]] = (score, e)
    return {m: e for m, (_, e) in out.items()}
