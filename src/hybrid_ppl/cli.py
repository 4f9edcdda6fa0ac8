"""Command line: ``hybrid-ppl paper [--quick] [--out results]`` (both studies: every number and
figure of the paper), ``hybrid-ppl sysid [--task ...] [--models ...] [--quick] [--out results]``
and ``hybrid-ppl distill [--system ...] [--expert ...] [--quick] [--out results]``."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def _positive_int(text: str) -> int:
    """An argparse type: an integer >= 1 (a bad one is a usage error, before any work)."""
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {text!r}")
    return value


def _parser() -> argparse.ArgumentParser:
    from .experiments import distill, sysid

    ap = argparse.ArgumentParser(prog="hybrid-ppl", description=__doc__)
    sub = ap.add_subparsers(dest="command", required=True)
    s = sub.add_parser("sysid", help="the system-identification study (paper Figure 3, Table 1)",
                       description="Fit every model x size on the splits of each task, score all "
                       "horizons, write <out>/sysid[-quick]/<task>.json/.csv, figures and "
                       "table.md. Resumes an interrupted run.")
    s.add_argument("--task", nargs="+", default=list(sysid.TASKS), choices=list(sysid.TASKS))
    s.add_argument("--models", nargs="+", default=None, choices=sysid.MODELS,
                   help="default: every family; with --quick, all but the quadratic ones")
    s.add_argument("--quick", action="store_true",
                   help="3 splits, one size per family, 50 EM iterations (~5 min on 2 cores)")
    s.add_argument("--splits", type=_positive_int, default=None,
                   help="override the number of splits")
    s.add_argument("--out", default="results", help="results root (default: results)")
    s.add_argument("--fresh", action="store_true", help="discard stored entries and start over")
    s.add_argument("--redo", action="store_true",
                   help="recompute the selected tasks x models even where stored, keep the rest")
    s.add_argument("--no-cache", action="store_true",
                   help="do not use the persistent JAX compilation cache "
                   "($HYBRID_PPL_CACHE or ~/.cache/hybrid_ppl/jax)")
    s.add_argument("--no-progress", action="store_true")
    p = sub.add_parser("paper", help="both studies: every table, number and figure of the paper",
                       description="hybrid-ppl sysid, then hybrid-ppl distill, with all their "
                       "defaults (all tasks, models, systems, experts). Resumes.")
    p.add_argument("--quick", action="store_true", help="both studies' quick modes")
    p.add_argument("--out", default="results", help="results root (default: results)")
    p.add_argument("--no-cache", action="store_true",
                   help="do not use the persistent JAX compilation cache")
    p.add_argument("--no-progress", action="store_true")
    d = sub.add_parser("distill", help="policy distillation (paper Figures 4-5, success rates)",
                       description="Fit the closed-loop rAR-HMM to each expert's demonstrations "
                       "for each controller family, evaluate the hybrid policy on fresh "
                       "swing-ups, write <out>/distill[-quick]/<system>-<expert>.json, the fits "
                       "and figures. Demonstrations are read from --demos (made by the expert, "
                       "which needs the [experts] extra, when missing). Resumes.")
    d.add_argument("--system", nargs="+", default=list(distill.SYSTEMS), choices=distill.SYSTEMS)
    d.add_argument("--expert", nargs="+", default=list(distill.EXPERTS), choices=distill.EXPERTS)
    d.add_argument("--quick", action="store_true",
                   help="20 demonstrations, 40 EM iterations, one seed, 20 evaluation "
                   "rollouts, the polynomial family only (about a minute)")
    d.add_argument("--out", default="results", help="results root (default: results)")
    d.add_argument("--demos", default="results/distill/demos",
                   help="demonstrations directory (default: the committed results/distill/demos)")
    d.add_argument("--fresh", action="store_true", help="discard stored entries and start over")
    d.add_argument("--no-cache", action="store_true",
                   help="do not use the persistent JAX compilation cache")
    d.add_argument("--no-progress", action="store_true")
    return ap


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    import dataclasses

    from . import config

    config.enable_x64()
    if not args.no_cache:
        config.enable_compilation_cache()
    if args.command == "paper":
        flags = ["--out", args.out] + ["--quick"] * args.quick + \
            ["--no-progress"] * args.no_progress + ["--no-cache"] * args.no_cache
        return main(["sysid", *flags]) or main(["distill", *flags])
    if args.command == "distill":
        return _distill(args)
    from .experiments import figures, sysid

    protocol = sysid.QUICK if args.quick else sysid.FULL
    if args.splits is not None:
        protocol = dataclasses.replace(protocol, num_splits=args.splits)
    out = Path(args.out) / ("sysid-quick" if args.quick else "sysid")
    models = args.models or list(sysid.QUICK_MODELS if args.quick else sysid.MODELS)
    sysid.run(args.task, models, protocol, out, progress=not args.no_progress,
              fresh=args.fresh, redo=args.redo)
    for path in figures.write_all(out):
        print(path)
    return 0


def _distill(args) -> int:
    from .experiments import distill, distill_figures

    protocol = distill.QUICK if args.quick else distill.FULL
    out = Path(args.out) / ("distill-quick" if args.quick else "distill")
    results = distill.run(args.system, args.expert, protocol, out,
                          progress=not args.no_progress, fresh=args.fresh,
                          demos_dir=args.demos)
    for name, res in results.items():
        for fam, e in res["entries"].items():
            lo, hi = e["wilson95"]
            print(f"{name:16s} {fam:10s} success {e['successes']}/{e['num_eval']} "
                  f"(95% CI {lo:.2f}-{hi:.2f}), {e['hybrid_num_params']} parameters")
    for path in distill_figures.write_all(out):
        print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
