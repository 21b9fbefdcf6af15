"""``mcd bench``: the command line of :func:`validation.bench.run_bench`."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import validation.bench
from validation.bench import run_bench
from validation.cli.fit import METHOD_HELP
from validation.evaluate import format_table


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bench", help="generate data, run the methods, evaluate and write the report",
                       description=validation.bench.__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", default="quick", help="generator preset (quick, standard); ignored with --data")
    p.add_argument("--config", type=Path, help="YAML/JSON with optional 'generator' and 'fit' sections")
    p.add_argument("--seed", type=int, help="seed of the generator and the methods")
    p.add_argument("--data", type=Path, help="use this dataset instead of generating one")
    p.add_argument("--methods", "--method", nargs="+", dest="methods",
                   help=f"methods to run, each {METHOD_HELP} (default: every built-in method)")
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bars")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    try:
        result = run_bench(args.out, args.preset, args.config, args.seed, args.data, args.methods,
                           progress=not args.no_progress)
    except ValueError as exc:
        print(f"mcd bench: {exc}", file=sys.stderr)
        return 2
    print(format_table(result.metrics))
    print(f"[mcd bench] report: {result.report_path}; metrics: {result.metrics_path}")
    if result.failures:
        print(f"[mcd bench] {len(result.failures)} method/sequence run(s) failed, see {result.run_path}")
        return 1
    return 0
