"""DAgger for cart-pole with the (MPC) iLQR expert, on several draws of the demonstrations.

Per demonstration seed: the study's 50 demonstrations (:data:`hybrid_ppl.experts.DEMOS` with
that seed; seed 0 is the committed ``results/distill/demos/ilqr-cartpole.npz``, other seeds
are made by the expert, ``ilqr.SETTINGS["cartpole"]``, and cached under ``--demos-dir``), then
the loop of :func:`hybrid_ppl.experiments.distill.run_entry` with ``--rounds`` DAgger rounds,
written out step by step so that every round's diagnostics can be recorded:

- round 0: ``distill._fit_seeds`` on the demonstrations with ``distill.FULL`` (5 regimes, trig
  observation, 100 EM iterations, fit seeds 0, 1, 2, 50 evaluation rollouts at evaluation seed
  1), i.e. the study itself;
- round r -> r + 1: the best-objective fit of round r drives ``distill.relabelled`` (10
  rollouts of 750 steps, seed ``1000 + r``, the evaluation's reset and process noise), whose
  visited states are labelled with ``ilqr.label("cartpole", states)`` (the expert's law driven
  by those states: re-planned every step from the visited state); the relabelled rollouts are
  added to the data and every fit seed is refitted on the aggregate and evaluated.

Per round it records the per-seed successes (of 50), the objectives, the learner rollouts' own
successes, the rollout and labelling wall times, and the mean |label - learner action|, split
into the swing-up (steps before the learner's state first enters the expert's upright-LQR
region, value < ``lqr_enter``) and after balance (from that step on). ``--label-check``
instead compares the labels with converged plans from the same states (:func:`label_check`).

    .venv/bin/python benchmarks/dagger_cartpole.py --demo-seeds 1 2 --out /tmp/dagger/poly.json
    .venv/bin/python benchmarks/dagger_cartpole.py --demo-seeds 0 --family ar1 \
        --out /tmp/dagger/ar1.json
    .venv/bin/python benchmarks/dagger_cartpole.py --demo-seeds 1 --label-check \
        --out /tmp/dagger/check.json

Needs the ``[experts]`` extra (crocoddyl). Not imported by the tests.
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

import numpy as np

import hybrid_ppl as hp
from hybrid_ppl import envs
from hybrid_ppl.control import HybridController
from hybrid_ppl.envs import base
from hybrid_ppl.experiments import distill
from hybrid_ppl.experiments.records import machine, versions, write_json
from hybrid_ppl.experts import DEMOS

hp.enable_x64()

SYSTEM, EXPERT = "cartpole", "ilqr"
STUDY_DEMOS = Path("results/distill/demos/ilqr-cartpole.npz")


def demos_for(seed: int, directory: Path) -> envs.Dataset:
    """The 50 demonstrations of demonstration seed ``seed`` (0: the study's committed file)."""
    if seed == DEMOS.seed:
        return envs.Dataset.load(STUDY_DEMOS)
    path = directory / f"demos-seed{seed}" / f"{EXPERT}-{SYSTEM}.npz"
    if not path.exists():
        from hybrid_ppl.experts import ilqr
        t0 = time.perf_counter()
        data, _ = ilqr.demonstrations(SYSTEM, dataclasses.replace(DEMOS, seed=seed),
                                      progress=False)
        path.parent.mkdir(parents=True, exist_ok=True)
        data.save(path)
        print(f"demos seed {seed}: expert {np.mean(data.meta['success']):.2f} success, "
              f"{time.perf_counter() - t0:.0f} s", flush=True)
    return envs.Dataset.load(path)


def gap_split(states, learner_act, labels) -> dict:
    """Mean |label - learner action| before / after the learner first enters the expert's
    upright-LQR region (per rollout), and over all steps."""
    from hybrid_ppl.experts import ilqr
    ex = ilqr.Expert(ilqr.SYSTEMS[SYSTEM], ilqr.SETTINGS[SYSTEM])
    gap = np.abs(labels - learner_act).sum(-1)  # (N, T); U = 1
    swing, bal, t_enter = [], [], []
    for n in range(states.shape[0]):
        inside = np.array([ex.value(x) < ex.lqr_enter for x in states[n]])
        t = int(np.argmax(inside)) if inside.any() else states.shape[1]
        t_enter.append(t if inside.any() else None)
        swing.append(gap[n, :t])
        bal.append(gap[n, t:])
    swing, bal = np.concatenate(swing), np.concatenate(bal)
    return {"gap_all": float(gap.mean()),
            "gap_swing_up": float(swing.mean()) if swing.size else None,
            "gap_after_balance": float(bal.mean()) if bal.size else None,
            "steps_swing_up": int(swing.size), "steps_after_balance": int(bal.size),
            "t_enter_lqr": t_enter}


def fit_round(s, obs, act, protocol, umax) -> dict:
    runs, fits, best = distill._fit_seeds(s, obs, act, SYSTEM, protocol, umax)
    return {"runs": runs, "fits": fits, "best": best}


def summary(r: int, fr: dict, num_seqs: int) -> dict:
    runs = fr["runs"]
    return {"round": r, "sequences": num_seqs,
            "seed_successes": [x["successes"] for x in runs],
            "objectives": [x["objective"] for x in runs],
            "converged": [x["converged"] for x in runs],
            "fit_seconds": [x["fit_seconds"] for x in runs],
            "headline_seed": runs[fr["best"]]["seed"],
            "headline_successes": runs[fr["best"]]["successes"]}


def run_draw(seed: int, family: str, protocol, directory: Path, record: dict, out: Path):
    from hybrid_ppl.experts import ilqr
    demos = demos_for(seed, directory)
    obs, act = distill.observed(demos, SYSTEM, protocol.observation, protocol.num_demos)
    s = distill.spec(SYSTEM, family, protocol)
    umax = float(envs.get_system(SYSTEM).Params().umax)
    rounds = record.setdefault(f"demo_seed_{seed}", [])
    fr = fit_round(s, obs, act, protocol, umax)
    rounds.append(summary(0, fr, obs.shape[0]))
    write_json(out, record)
    print(f"demo seed {seed} round 0: {rounds[-1]['seed_successes']}", flush=True)
    for r in range(protocol.dagger_rounds):
        ctrl = HybridController(fr["fits"][fr["best"]], choice=protocol.choice, umax=umax)
        seen = {}

        def label(states, seen=seen):
            seen["states"] = np.asarray(states)
            seen["labels"] = ilqr.label(SYSTEM, states)
            return seen["labels"]

        new_obs, new_act, info = distill.relabelled(ctrl, SYSTEM, protocol, label, r,
                                                    obs.shape[1])
        # the learner's own actions: the same rollouts again (deterministic)
        again = envs.rollout(SYSTEM, ctrl.policy, protocol.dagger_seed + r,
                             protocol.dagger_rollouts, obs.shape[1],
                             observation=protocol.observation, init="local",
                             policy_args=ctrl.policy_args, policy_state=ctrl.init())
        np.testing.assert_array_equal(np.asarray(again.state), seen["states"])
        ok = np.asarray(base.upright(envs.get_system(SYSTEM), again.state))
        rounds[-1]["learner"] = {**info, "learner_flags": ok.tolist(),
                                 **gap_split(seen["states"], np.asarray(again.act),
                                             seen["labels"])}
        obs, act = np.concatenate([obs, new_obs]), np.concatenate([act, new_act])
        fr = fit_round(s, obs, act, protocol, umax)
        rounds.append(summary(r + 1, fr, obs.shape[0]))
        write_json(out, record)
        lr = rounds[-2]["learner"]
        print(f"demo seed {seed} round {r + 1}: {rounds[-1]['seed_successes']} (learner "
              f"{lr['learner_successes']}/{protocol.dagger_rollouts}, label "
              f"{lr['label_seconds']:.0f} s, gap swing-up {lr['gap_swing_up']:.3f} / after "
              f"balance {lr['gap_after_balance']})", flush=True)


def label_check(seed: int, family: str, protocol, directory: Path,
                learner_rollouts=(0, 5), expert_rollouts=(0,), every: int = 15,
                until: int = 225, cold_iters: int = 100, warm_iters: int = 50) -> dict:
    """Are the expert's labels along the learner's swing-ups its converged plans' actions?

    Refits round 0 of demonstration seed ``seed`` (best-objective fit), repeats the first
    DAgger round's learner rollouts (seed ``dagger_seed``) and, on ``learner_rollouts`` of
    them and on the demonstrations ``expert_rollouts`` (the expert's own states), drives the
    expert's law along the states: the mean |label - applied action| before the law's first
    switch to the upright LQR, and at every ``every``-th step before that switch and before
    ``until`` it compares the label (the one-iteration MPC action) with the first
    action of (a) its plan converged further (``warm_iters`` FDDP iterations from it) and (b) a
    cold plan from that state alone (zero-action guess, ``cold_iters`` iterations), with their
    planner costs. A separate planner is used, so the labels are untouched."""
    from hybrid_ppl.experts import ilqr
    demos = demos_for(seed, directory)
    obs, act = distill.observed(demos, SYSTEM, protocol.observation, protocol.num_demos)
    s = distill.spec(SYSTEM, family, protocol)
    umax = float(envs.get_system(SYSTEM).Params().umax)
    one = dataclasses.replace(protocol, num_eval=1)  # the check needs the fit, not its score
    fr = fit_round(s, obs, act, one, umax)
    ctrl = HybridController(fr["fits"][fr["best"]], choice=protocol.choice, umax=umax)
    learner = envs.rollout(SYSTEM, ctrl.policy, protocol.dagger_seed, protocol.dagger_rollouts,
                           obs.shape[1], observation=protocol.observation, init="local",
                           policy_args=ctrl.policy_args, policy_state=ctrl.init())
    sy, st = ilqr.SYSTEMS[SYSTEM], ilqr.SETTINGS[SYSTEM]
    ex = ilqr.Expert(sy, st)
    check = ilqr.Planner(sy, st.horizon, st.terminal_weight, ilqr._node(SYSTEM, st.action_weight))
    out = {}
    for name, data, which in (("learner", learner, learner_rollouts),
                              ("expert", demos, expert_rollouts)):
        states, applied = np.asarray(data.state), np.asarray(data.act)
        rows, gaps = [], []
        for n in which:
            law = ex.law(states[n, 0])
            gap = []
            for t, x in enumerate(states[n]):
                u_lab = float(law(t, x)[0][0])
                if law.lqr:
                    break
                gap.append(abs(u_lab - applied[n, t, 0]))
                if t % every or t >= until:
                    continue
                xs, us, _ = law.plan_
                xs, us = xs[t - law.t_plan:], us[t - law.t_plan:]  # replan=1: the whole plan
                check.problem.x0 = x
                row = {"rollout": n, "t": t, "label": u_lab,
                       "label_cost": float(check.problem.calc(list(xs), list(us)))}
                for key, (ws, wu, it, feas) in {
                        "warm": (xs, us, warm_iters, True),
                        "cold": (None, None, cold_iters, False)}.items():
                    xs2, us2, _, iters, _ = check.plan(x, ws, wu, it, feas)
                    row[key] = float(np.clip(us2[0, 0], -umax, umax))
                    row[f"{key}_cost"] = float(check.problem.calc(list(xs2), list(us2)))
                    row[f"{key}_iters"] = iters
                rows.append(row)
            gaps.append({"rollout": n, "swing_up_steps": len(gap),
                         "gap_swing_up": float(np.mean(gap)) if gap else None,
                         "success": bool(base.upright(envs.get_system(SYSTEM), states[n]))})
            print(f"{name} {gaps[-1]}", flush=True)
        out[name] = {"states": rows, "rollouts": gaps}
        lab = np.array([r["label"] for r in rows])
        for key in ("warm", "cold"):
            gap = np.abs(np.array([r[key] for r in rows]) - lab)
            print(f"{name}: |label - {key}| mean {gap.mean():.3f}, max {gap.max():.3f} "
                  f"({len(rows)} states)", flush=True)
    return out


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--demo-seeds", type=int, nargs="+", default=[1, 2])
    p.add_argument("--family", default="polynomial", choices=tuple(distill.FAMILIES))
    p.add_argument("--rounds", type=int, default=2)
    p.add_argument("--rollouts", type=int, default=10, help="learner rollouts per round")
    p.add_argument("--demos-dir", type=Path, default=Path("/tmp/dagger"))
    p.add_argument("--out", type=Path, default=Path("/tmp/dagger/dagger.json"))
    p.add_argument("--label-check", action="store_true",
                   help="instead of DAgger: compare the labels along round 0's learner "
                        "rollouts with converged plans (label_check)")
    p.add_argument("--check-every", type=int, default=15)
    p.add_argument("--check-until", type=int, default=225)
    a = p.parse_args(argv)
    protocol = dataclasses.replace(distill.FULL, families=(a.family,), dagger_rounds=a.rounds,
                                   dagger_rollouts=a.rollouts)
    a.out.parent.mkdir(parents=True, exist_ok=True)
    record = {"system": SYSTEM, "expert": EXPERT, "family": a.family,
              "protocol": distill.stored_protocol(protocol), "machine": machine(),
              "versions": versions()}
    for seed in a.demo_seeds:
        t0 = time.perf_counter()
        if a.label_check:
            record[f"label_check_seed_{seed}"] = label_check(
                seed, a.family, protocol, a.demos_dir, every=a.check_every,
                until=a.check_until)
            write_json(a.out, record)
            continue
        run_draw(seed, a.family, protocol, a.demos_dir, record, a.out)
        record[f"demo_seed_{seed}_seconds"] = time.perf_counter() - t0
        write_json(a.out, record)


if __name__ == "__main__":
    main()
