"""``mcd demo``: generate a small sofa sequence, run every method, print the table, write the report."""
from __future__ import annotations

import argparse
from pathlib import Path

#: One short sit-down-and-shift on the soft sofa: small enough for a fresh machine in minutes.
DEMO_CONFIG = {
    "generator": {
        "sequences": 1,
        "scene": {"furniture": ["sofa"]},
        "motion": {"kinds": ["seated_shift"], "frames": 8},
        "occlusion": {"probability": 0.0},
    },
}


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="generate a small sequence, run all methods, write a report with figures")
    p.add_argument("--out", type=Path, default=Path("out/demo"), help="output folder (default: out/demo)")
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from mcd.io._files import write_json
    from validation.bench import run_bench
    from validation.demo_body import pose_and_write
    from validation.evaluate import format_table

    args.out.mkdir(parents=True, exist_ok=True)
    body = pose_and_write(args.out / "body")
    config = write_json(args.out / "demo_config.json", DEMO_CONFIG)
    bench = run_bench(args.out, preset="quick", config=config, seed=args.seed)
    print(format_table(bench.metrics))
    print(f"[mcd demo] report: {bench.report_path.resolve()}")
    print(f"[mcd demo] body mesh and picture: {body.ply}, {body.png}")
    return 1 if bench.failures else 0
