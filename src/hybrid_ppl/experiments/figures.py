"""Figures and tables of the system-identification study, from its result files.

    figures.write_all("results/sysid")   # <task>.png, sysid.png (all tasks), table.md

Every model family is drawn at its best size (:func:`hybrid_ppl.experiments.sysid.best`), as the
paper did; the paper's rAR-HMM curve is overlaid dashed.
"""

from __future__ import annotations

import json
from importlib import resources
from pathlib import Path

import numpy as np

from . import sysid

ORDER = tuple(sysid.LABELS[m] for m in sysid.MODELS)
COLORS = dict(zip((sysid.LABELS[m] for m in sysid.MODELS if m not in sysid.WRAPPED),
                  ("C3", "C6", "C7", "C8", "C0", "C2", "C1", "C4", "C5"), strict=True))
# a family modelling wrapped increments: its family's colour, dash-dotted
_BASE = {sysid.LABELS[w]: sysid.LABELS[w.removesuffix("-wrapped")] for w in sysid.WRAPPED}
COLORS |= {w: COLORS[m] for w, m in _BASE.items()}
STYLES = {w: "s-." for w in _BASE}
# the paper's row each extension is compared against
PAPER = {sysid.LABELS[m]: "rAR-HMM" for m in ("ensemble", "quadratic", "quadratic-ensemble")}
PAPER |= {w: PAPER.get(m, m) for w, m in _BASE.items()}
FLOOR = 1e-17  # NMSE drawn at this value when it is 0 (log scale)


def paper() -> dict:
    """The paper's numbers: ``{"nmse": {task: {model: {h: value}}}, "parameters": ...}``."""
    return json.loads(resources.files(__package__).joinpath("paper_sysid.json").read_text())


def plot_task(result: dict, ax, test: str = "test", sized: bool = True) -> None:
    """NMSE vs horizon of every family (best size) of one task's result onto ``ax``; the
    labels name the size unless ``sized=False`` (a legend shared by several tasks)."""
    task = result["task"]
    ref = paper()["nmse"].get(task, {}).get("rAR-HMM")
    for model, e in sorted(sysid.best(result, test).items(), key=lambda kv: ORDER.index(kv[0])):
        hs = [int(h) for h in e[test]]
        mean = np.maximum([e[test][str(h)]["mean"] for h in hs], FLOOR)
        ax.plot(hs, mean, STYLES.get(model, "o-"), color=COLORS[model], ms=4,
                label=_label(e, task) if sized else model)
    if ref:
        hs = sorted(int(h) for h in ref)
        ax.plot(hs, np.maximum([ref[str(h)] for h in hs], FLOOR), "--", color=COLORS["rAR-HMM"],
                label="rAR-HMM, paper")
    sim = result.get("simulator", {}).get(test)
    if sim:
        hs = [int(h) for h in sim]
        ax.plot(hs, np.maximum([sim[str(h)] for h in hs], FLOOR), ":", color="k",
                label="noise-free simulator")
    ax.set_yscale("log")
    ax.set_xlabel("horizon h (steps)")
    ax.set_ylabel("NMSE")
    ax.set_title(task)
    ax.grid(True, which="major", alpha=0.3)


def write_all(directory, test: str = "test") -> list[Path]:
    """Write one PNG per task, the combined panel ``sysid.png`` and ``table.md``; returns the
    paths written."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    directory = Path(directory)
    results = {t: sysid.load(directory / f"{t}.json") for t in sysid.TASKS
               if (directory / f"{t}.json").exists()}
    written = []
    for task, result in results.items():
        fig, ax = plt.subplots(figsize=(7.5, 3.6))
        plot_task(result, ax, test)
        ax.legend(fontsize=7, loc="center left", bbox_to_anchor=(1.02, 0.5))  # off the curves
        fig.tight_layout()
        written.append(directory / f"{task}.png")
        fig.savefig(written[-1], dpi=120)
        plt.close(fig)
    if results:
        fig, axes = plt.subplots(1, len(results), figsize=(3.6 * len(results), 4.2),
                                 squeeze=False)
        legend = {}
        for ax, result in zip(axes[0], results.values(), strict=True):
            plot_task(result, ax, test, sized=False)  # the sizes: the per-task figures, table
            legend |= dict(zip(*reversed(ax.get_legend_handles_labels()), strict=True))
        fig.legend(legend.values(), legend.keys(), loc="lower center", ncol=6, fontsize=7)
        fig.tight_layout(rect=(0, 0.04 + 0.035 * (len(legend) // 6 + 1), 1, 1))
        written.append(directory / "sysid.png")
        fig.savefig(written[-1], dpi=120)
        plt.close(fig)
    written.append(directory / "table.md")
    written[-1].write_text(table(results))
    return written


def _label(e: dict, task: str) -> str:
    """``"FNN (64)"``; the GP has one configuration, no size. A dagger marks an entry whose
    forecasts were scored unbounded (stored before forecast clipping), a double dagger one
    scored with another bound than its task's (:func:`sysid.stale`)."""
    name = e["model"] if e["model"] == "GP" else f"{e['model']} ({e['size']})"
    return name + ("" if "clip" in e else " †") + (" ‡" if _rebounded(e, task) else "")


def _rebounded(e: dict, task: str) -> bool:
    return "clip" in e and sysid.stale(e, task)


def _fmt(x) -> str:
    return "—" if x is None else ("0" if x == 0 else f"{x:.2g}")


def table(results: dict) -> str:
    """Markdown: per task and family (best size) the mean NMSE over the splits at the paper's
    table horizons, ours (worst split in parentheses) vs the paper's, parameter counts, the
    noise-free simulator, and the rAR-HMM on shortened test rollouts (:func:`sysid.evaluations`:
    the authors' code's 100 steps; the ball's training length). The extensions (ensembles,
    quadratic regimes), not in the paper, are set against the paper's rAR-HMM."""
    ref = paper()
    lines = []
    for task, result in results.items():
        hs = ("1", "20", "100") if task == "ball" else ("1", "10", "25")
        n = result["protocol"]["num_splits"]
        lines += [f"### {task} ({n} splits)", "",
                  "| model (size) | params (paper) | " + " | ".join(
                      f"h={h} ours (worst) | paper" for h in hs) + " |",
                  "|---|---|" + "---|---|" * len(hs)]
        best = sysid.best(result)
        for model in ORDER:
            if model not in best:
                continue
            e = best[model]
            p = ref["parameters"].get(PAPER.get(model, model), {}).get(task, {})
            cells = []
            for h in hs:
                s = e["test"].get(h)
                ours = "—" if s is None else f"{_fmt(s['mean'])} ({_fmt(s['worst'])})"
                paper_row = ref["nmse"].get(task, {}).get(PAPER.get(model, model), {})
                cells += [ours, _fmt(paper_row.get(h))]
            lines.append(f"| {_label(e, task)} | {e['num_params']} "
                         f"({p.get('total', '—')}) | " + " | ".join(cells) + " |")
        sim = result.get("simulator", {}).get("test")
        if sim:
            lines.append("| noise-free simulator (from the true state) | — | " + " | ".join(
                f"{_fmt(sim.get(h))} | " for h in hs) + "|")
        shortened = [k for k in sysid.scored_tests(best.get("rAR-HMM", {})) if k != "test"]
        for key in shortened:
            short = sysid.best(result, key)["rAR-HMM"]
            cells = []
            for h in hs:
                s = short[key].get(h)
                cells += ["—" if s is None else f"{_fmt(s['mean'])} ({_fmt(s['worst'])})", ""]
            lines.append(f"| {_label(short, task)}, {key[4:]}-step test rollouts | "
                         f"{short['num_params']} | " + " | ".join(cells) + " |")
        lines.append("")
    if any("clip" not in e for r in results.values() for e in r["entries"].values()):
        lines.append("† scored before forecast clipping (unbounded forecasts).")
    if any(_rebounded(e, t) for t, r in results.items() for e in r["entries"].values()):
        lines.append("‡ scored with other forecast bounds (`clip`, `limits`) than the task's "
                     "(docs/protocol.md); the next run of the study recomputes it.")
    return "\n".join(lines)
