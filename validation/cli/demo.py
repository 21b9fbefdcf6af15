"""``mcd demo``: the command line of :func:`validation.demo.run_demo`."""
from __future__ import annotations

import argparse
from pathlib import Path

from validation.demo import run_demo
from validation.evaluate import format_table


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="generate a small sequence, run all methods, write a report with figures")
    p.add_argument("--out", type=Path, default=Path("out/demo"), help="output folder (default: out/demo)")
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    demo = run_demo(args.out, args.seed)
    print(format_table(demo.bench.metrics))
    print(f"[mcd demo] report: {demo.bench.report_path.resolve()}")
    print(f"[mcd demo] body mesh and picture: {demo.body.ply}, {demo.body.png}")
    return 1 if demo.bench.failures else 0
