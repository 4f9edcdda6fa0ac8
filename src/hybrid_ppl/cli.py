"""Command line: ``hybrid-ppl sysid [--task ...] [--models ...] [--quick] [--out results]``."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def _parser() -> argparse.ArgumentParser:
    from .experiments import sysid

    ap = argparse.ArgumentParser(prog="hybrid-ppl", description=__doc__)
    sub = ap.add_subparsers(dest="command", required=True)
    s = sub.add_parser("sysid", help="the system-identification study (paper Figure 3, Table 1)",
                       description="Fit every model x size on the splits of each task, score all "
                       "horizons, write <out>/sysid[-quick]/<task>.json/.csv, figures and "
                       "table.md. Resumes an interrupted run.")
    s.add_argument("--task", nargs="+", default=list(sysid.TASKS), choices=list(sysid.TASKS))
    s.add_argument("--models", nargs="+", default=list(sysid.MODELS), choices=sysid.MODELS)
    s.add_argument("--quick", action="store_true",
                   help="3 splits, one size per family, 50 EM iterations (a few minutes)")
    s.add_argument("--splits", type=int, default=None, help="override the number of splits")
    s.add_argument("--out", default="results", help="results root (default: results)")
    s.add_argument("--fresh", action="store_true", help="discard stored entries and start over")
    s.add_argument("--no-cache", action="store_true",
                   help="do not use the persistent JAX compilation cache "
                   "($HYBRID_PPL_CACHE or ~/.cache/hybrid_ppl/jax)")
    s.add_argument("--no-progress", action="store_true")
    return ap


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    import dataclasses

    from . import config
    from .experiments import figures, sysid

    config.enable_x64()
    if not args.no_cache:
        config.enable_compilation_cache()
    protocol = sysid.QUICK if args.quick else sysid.FULL
    if args.splits is not None:
        protocol = dataclasses.replace(protocol, num_splits=args.splits)
    out = Path(args.out) / ("sysid-quick" if args.quick else "sysid")
    sysid.run(args.task, args.models, protocol, out, progress=not args.no_progress,
              fresh=args.fresh)
    for path in figures.write_all(out):
        print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
