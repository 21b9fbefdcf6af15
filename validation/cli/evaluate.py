"""``mcd evaluate``: the command line of :func:`validation.evaluate.evaluate`."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from mcd.io._files import write_json
from validation.evaluate import evaluate, format_table


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("evaluate", help="score results against ground truth")
    p.add_argument("data", type=Path, help="dataset folder, sequence folder or PROX-style recording")
    p.add_argument("results", type=Path, nargs="+",
                   help="results folders written by mcd fit, or external results (a folder with a method.json: "
                        "body meshes of any topology or SMPL-X pickles; docs/results-format.md)")
    p.add_argument("--json", type=Path, help="write the report as JSON here")
    p.add_argument("--allow-partial", action="store_true",
                   help="score a method that lacks results for some sequences on the others (they are listed)")
    p.add_argument("--smplx-model", type=Path, metavar="DIR",
                   help="SMPL-X model folder (SMPLX_<GENDER>.npz) to pose SMPL-X bodies with: external SMPL-X "
                        "parameter pickles, an SMPL-X-bodied dataset's ground truth, SMPL-X results of mcd fit")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    try:
        report = evaluate(args.data, args.results, allow_partial=args.allow_partial, smplx_model=args.smplx_model)
    except ValueError as exc:  # DatasetFormatError included: it names the file and field
        print(f"[mcd evaluate] {exc}", file=sys.stderr)
        return 2
    print(format_table(report))
    for method, names in report["missing"].items():
        print(f"[mcd evaluate] {method}: scored without {len(names)} sequence(s): {', '.join(names)}")
    if args.json:
        write_json(args.json, report)
        print(f"[mcd evaluate] wrote {args.json}")
    return 0
