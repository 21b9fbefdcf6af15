"""``mcd demo``: the most complete run the project offers, on a small example."""
from __future__ import annotations

import argparse
from pathlib import Path


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="run a small end-to-end example and write a report")
    p.add_argument("--out", type=Path, default=Path("out/demo"), help="output folder (default: out/demo)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from validation.demo_body import pose_and_write

    result = pose_and_write(args.out)
    print(f"[mcd demo] wrote {result.ply} and {result.png}")
    return 0
