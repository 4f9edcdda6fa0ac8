"""The system-identification study end to end on a tiny configuration: files, numbers, resume."""

import json

import numpy as np
import pytest

import hybrid_ppl as hp
from hybrid_ppl import cli
from hybrid_ppl.experiments import figures, sysid

TINY = sysid.Protocol(num_pool=4, num_per_split=2, num_splits=2, num_test=2, em_iters=3,
                      members=2, grids={"rarhmm": (2,), "arhmm": (2,), "ensemble": (2,)})
TASK = "pendulum-trig"
BOUNDS = {"clip": sysid.TASKS[TASK].clip, "bounds": sysid.TASKS[TASK].bounds()}


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    out = tmp_path_factory.mktemp("sysid")
    return out, sysid.run([TASK], ["arhmm", "rarhmm", "ensemble"], TINY, out, progress=False)


def test_files_and_numbers(study):
    out, results = study
    stored = json.loads((out / f"{TASK}.json").read_text())
    assert stored == json.loads(json.dumps(results[TASK]))
    assert set(stored["entries"]) == {"arhmm/2", "rarhmm/2", "ensemble/2"}
    hs = [str(h) for h in sysid.TASKS[TASK].horizons]
    for e in stored["entries"].values():
        assert list(e["test"]) == hs and list(e["test100"]) == hs
        for s in e["test"].values():
            v = np.asarray(s["values"])
            assert v.shape == (TINY.num_splits,) and np.all(np.isfinite(v)) and np.all(v > 0)
            assert s["mean"] == pytest.approx(v.mean()) and s["worst"] == v.max()
        assert e["fit_seconds"] > 0 and e["fit_compile_seconds"] >= 0
    # AR-HMM, K=2, D=3, U=1: 2 x (3 x 5 weights + 6 covariance entries) + 2 x 2 transitions
    assert stored["entries"]["arhmm/2"]["num_params"] == 46
    ens, one = stored["entries"]["ensemble/2"], stored["entries"]["rarhmm/2"]
    assert ens["members"] == 2 and ens["num_params"] == 2 * one["num_params"]
    csv = (out / f"{TASK}.csv").read_text().splitlines()
    assert csv[0].startswith("task,model,size")
    assert len(csv) == 1 + 3 * 2 * len(hs)  # entries x (test, test100) x horizons


def test_the_study_is_the_library_fit(study):
    """An entry's numbers are those of fitting one split with the library directly, its
    forecasts bounded by the task's ``clip`` and its system's limits."""
    _, results = study
    pool, test, idx = sysid.task_data(TASK, TINY)
    spec = sysid.family("arhmm", 2, TASK, 3, 1, TINY).spec
    fit = spec.fit(pool.obs[idx[1]], pool.act[idx[1]], num_iters=TINY.em_iters, progress=False,
                   seed=TINY.fit_seed)
    direct = fit.nmse(test.obs, test.act, horizons=[1, 25], **BOUNDS)
    e = results[TASK]["entries"]["arhmm/2"]["test"]
    assert e["1"]["values"][1] == pytest.approx(direct[1], rel=1e-6)
    assert e["25"]["values"][1] == pytest.approx(direct[25], rel=1e-6)


def test_the_quadratic_family_is_the_rarhmm_with_quadratic_regimes():
    quad = sysid.family("quadratic", 3, TASK, 3, 1, TINY).spec
    lin = sysid.family("rarhmm", 3, TASK, 3, 1, TINY).spec
    assert isinstance(quad.dynamics, hp.PolynomialAutoRegressive) and quad.dynamics.degree == 2
    assert quad.dynamics.prior == lin.dynamics.prior  # the task's shrinkage, the same link
    assert quad.dynamics.prior.shrinkage == sysid.TASKS[TASK].shrinkage
    assert quad.transitions == lin.transitions and quad.num_states == 3
    ens = sysid.family("quadratic-ensemble", 3, TASK, 3, 1, TINY)  # its seeds, ensembled
    assert ens.em == sysid.family("quadratic", 3, TASK, 3, 1, TINY)
    assert ens.members == TINY.members


def test_the_ensemble_is_the_library_ensemble(study):
    """The ensemble entry is hp.fit_ensemble on one split: seeds 0 and 1, their mean forecast;
    its first member is the rarhmm entry's fit."""
    _, results = study
    pool, test, idx = sysid.task_data(TASK, TINY)
    spec = sysid.family("ensemble", 2, TASK, 3, 1, TINY).em.spec
    ens = hp.fit_ensemble(spec, pool.obs[idx[0]], pool.act[idx[0]], members=TINY.members,
                          seed=TINY.fit_seed, num_iters=TINY.em_iters, progress=False)
    direct = ens.nmse(test.obs, test.act, horizons=[1, 25], **BOUNDS)
    first = ens.members[0].nmse(test.obs, test.act, horizons=[25], **BOUNDS)
    entries = results[TASK]["entries"]
    assert entries["ensemble/2"]["test"]["25"]["values"][0] == pytest.approx(direct[25], rel=1e-6)
    assert entries["ensemble/2"]["test"]["1"]["values"][0] == pytest.approx(direct[1], rel=1e-6)
    assert entries["rarhmm/2"]["test"]["25"]["values"][0] == pytest.approx(first[25], rel=1e-6)
    assert direct[25] != pytest.approx(first[25], rel=1e-6)  # the second member counts


def test_resume_after_interruption_gives_the_same_file(study):
    out, results = study
    path = out / f"{TASK}.json"
    full = json.loads(path.read_text())
    cut = json.loads(path.read_text())
    del cut["entries"]["rarhmm/2"], cut["entries"]["ensemble/2"]  # interrupted after one entry
    path.write_text(json.dumps(cut))
    again = sysid.run([TASK], ["arhmm", "rarhmm", "ensemble"], TINY, out, progress=False)[TASK]
    assert again["entries"]["arhmm/2"] == full["entries"]["arhmm/2"]  # kept, not refitted
    for key in ("rarhmm/2", "ensemble/2"):
        new, old = again["entries"][key], full["entries"][key]
        for k in ("test", "test100"):
            assert new[k] == old[k]
    assert list(again["entries"]) == list(full["entries"])


def test_a_new_family_joins_a_stored_study(study):
    """A study stored before a family (or size) existed takes it without --fresh; an entry
    stored with another ensemble size, another forecast bound, or without one of the
    protocol's tests, is recomputed, and a missing simulator reference is added; the other
    entries are kept."""
    out, _ = study
    path = out / f"{TASK}.json"
    full = json.loads(path.read_text())
    old = json.loads(path.read_text())
    del old["protocol"]["grids"]["ensemble"], old["simulator"], old["entries"]["arhmm/2"]["test100"]
    old["entries"]["ensemble/2"].update(members=5, fit_seconds=-1.0)
    old["entries"]["rarhmm/2"]["fit_seconds"] = -1.0
    old["entries"]["arhmm/2"].update(clip=0.0, fit_seconds=-1.0)
    path.write_text(json.dumps(old))
    again = sysid.run([TASK], ["rarhmm", "ensemble", "arhmm"], TINY, out, progress=False)[TASK]
    new = again["entries"]["ensemble/2"]
    assert new["members"] == 2 and new["fit_seconds"] > 0
    assert new["test"] == full["entries"]["ensemble/2"]["test"]
    assert again["entries"]["arhmm/2"]["test100"] == full["entries"]["arhmm/2"]["test100"]
    assert again["entries"]["arhmm/2"]["clip"] == 1.0 and again["entries"]["arhmm/2"][
        "fit_seconds"] > 0
    assert again["entries"]["rarhmm/2"]["fit_seconds"] == -1.0  # kept
    assert again["protocol"]["grids"] == full["protocol"]["grids"]
    assert again["simulator"] == full["simulator"]
    path.write_text(json.dumps(full))


def test_redo_recomputes_only_the_selected_entries(study):
    out, _ = study
    path = out / f"{TASK}.json"
    full = json.loads(path.read_text())
    marked = json.loads(path.read_text())
    for e in marked["entries"].values():
        e["fit_seconds"] = -1.0  # a mark that only a recomputation removes
    path.write_text(json.dumps(marked))
    again = sysid.run([TASK], ["arhmm"], TINY, out, progress=False, redo=True)[TASK]
    assert again["entries"]["arhmm/2"]["fit_seconds"] > 0
    assert again["entries"]["arhmm/2"]["test"] == full["entries"]["arhmm/2"]["test"]
    assert again["entries"]["rarhmm/2"]["fit_seconds"] == -1.0  # not selected: kept
    assert again["entries"]["arhmm/2"]["clip"] == sysid.TASKS[TASK].clip == 1.0
    path.write_text(json.dumps(full))


def test_figures_and_table(study):
    out, _ = study
    written = figures.write_all(out)
    assert {p.name for p in written} == {f"{TASK}.png", "sysid.png", "table.md"}
    assert all(p.stat().st_size > 1000 for p in written if p.suffix == ".png")
    md = (out / "table.md").read_text()
    assert "| rAR-HMM (2) |" in md and "| AR-HMM (2) | 46 (130) |" in md
    paper_rarhmm = figures.paper()["nmse"][TASK]["rAR-HMM"]["25"]
    row = next(line for line in md.splitlines() if line.startswith("| rAR-HMM ensemble (2) |"))
    assert row.endswith(f"| {paper_rarhmm:.2g} |")  # set against the paper's rAR-HMM
    assert "100-step test rollouts" in md
    assert "| noise-free simulator (from the true state) | — |" in md
    assert "‡" not in md
    # an entry scored with another forecast bound than its task's is marked, not passed off
    stale = json.loads((out / f"{TASK}.json").read_text())
    stale["entries"]["arhmm/2"]["clip"] = 0.0
    md = figures.table({TASK: stale})
    assert "| AR-HMM (2) ‡ |" in md and "| rAR-HMM (2) |" in md and "\n‡ scored with" in md
    assert sysid.TASKS[TASK].limits  # stored before the system's limits bounded the forecasts
    del stale["entries"]["rarhmm/2"]["limits"]
    assert "| rAR-HMM (2) ‡ |" in figures.table({TASK: stale})
    # a joint space's entry scored while its angle was clipped at ±pi, not wrapped, is stale
    assert sysid.TASKS["pendulum-joint"].limits_tag() == "wrapped"
    assert sysid.stale({"clip": 1.0, "limits": True}, "pendulum-joint")
    assert not sysid.stale({"clip": 1.0, "limits": "wrapped"}, "pendulum-joint")


def test_the_simulator_floor_is_the_process_noise(study):
    """The stored reference: from each true state, the noise-free step with the recorded
    actions. One step ahead its error is the process noise alone: a variance ``s2`` on the angle
    and on the velocity gives ``E|y - yhat|^2 ~ 2 s2`` per step in [cos, sin, velocity]."""
    _, results = study
    sim = results[TASK]["simulator"]
    assert set(sim) == set(sysid.evaluations(TASK, TINY)) == {"test", "test100"}
    _, test, _ = sysid.task_data(TASK, TINY)
    y = test.obs[:, 1:]
    spread = np.sum((y - y.mean(1, keepdims=True)) ** 2, (1, 2))
    expected = np.mean(2 * hp.envs.pendulum.Params().noise_var * y.shape[1] / spread)
    assert sim["test"]["1"] == pytest.approx(expected, rel=0.25)
    assert sim["test"]["25"] > 10 * sim["test"]["1"]  # the noise compounds along the horizon
    # the ball's test rollouts are also scored on the training rollouts' length
    assert sysid.evaluations("ball", sysid.FULL) == {"test": 250, "test150": 150}


def test_bad_input(study, tmp_path):
    out, _ = study
    with pytest.raises(ValueError, match="tasks"):
        sysid.run(["pendulum"], ["arhmm"], TINY, tmp_path, progress=False)
    with pytest.raises(ValueError, match="models"):
        sysid.run([TASK], ["hmm"], TINY, tmp_path, progress=False)
    other = sysid.Protocol(num_pool=4, num_per_split=2, num_splits=3, num_test=2, em_iters=3,
                           grids={"arhmm": (2,)})
    with pytest.raises(ValueError, match="another protocol"):
        sysid.run([TASK], ["arhmm"], other, out, progress=False)
    with pytest.raises(SystemExit):
        cli.main(["sysid", "--task", "pendulum"])


def test_cli_defaults(monkeypatch, tmp_path):
    args = cli._parser().parse_args(["sysid", "--quick"])
    assert args.task == list(sysid.TASKS) and args.models is None and args.quick
    runs = []  # the families each command line fits
    monkeypatch.setattr(sysid, "run", lambda tasks, models, *a, **k: runs.append(models))
    monkeypatch.setattr(figures, "write_all", lambda out: [])
    for argv in (["--quick"], [], ["--quick", "--models", "quadratic"]):
        assert cli.main(["sysid", "--out", str(tmp_path), "--no-cache", *argv]) == 0
    assert runs == [list(sysid.QUICK_MODELS), list(sysid.MODELS), ["quadratic"]]
    assert "quadratic" not in sysid.QUICK_MODELS and "gp-wrapped" not in sysid.QUICK_MODELS
    assert {"rarhmm", "arhmm", "gp"} < set(
        sysid.QUICK_MODELS)


def test_cli_paper_runs_both_studies(monkeypatch):
    calls, real = [], cli.main
    monkeypatch.setattr(cli, "main", lambda argv=None: calls.append(argv) or 0)
    assert real(["paper", "--quick", "--out", "elsewhere", "--no-cache"]) == 0
    flags = ["--out", "elsewhere", "--quick", "--no-cache"]
    assert calls == [["sysid", *flags], ["distill", *flags]]
    for argv in calls:  # each is a valid command line of its study with the same settings
        args = cli._parser().parse_args(argv)
        assert args.quick and args.out == "elsewhere" and args.no_cache
