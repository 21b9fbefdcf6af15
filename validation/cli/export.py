"""``mcd export``: the command line of :func:`validation.export.export_prox`."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from validation.export import export_prox


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("export", help="write a dataset in a layout other tools read (PROX-style recordings)",
                       description="Write each sequence of a dataset as a PROX-style recording in PROX's own "
                                   "conventions, ground truth beside it (docs/dataset-format.md).")
    p.add_argument("data", type=Path, help="dataset folder or sequence folder")
    p.add_argument("--format", choices=("prox",), required=True, help="the layout to write")
    p.add_argument("--out", type=Path, required=True, help="folder to write into (one PROX root per sequence)")
    p.add_argument("--image-format", choices=("jpg", "png"), default="jpg",
                   help="colour frames as PROX (jpg) or lossless (png)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if not args.data.exists():
        print(f"[mcd export] {args.data}: no such dataset or sequence folder", file=sys.stderr)
        return 2
    if args.out.exists() and not args.out.is_dir():
        print(f"[mcd export] {args.out}: --out is a file; expected a folder", file=sys.stderr)
        return 2
    try:
        recordings = export_prox(args.data, args.out, args.image_format)
    except ValueError as exc:
        print(f"[mcd export] {exc}", file=sys.stderr)
        return 2
    print(f"[mcd export] {len(recordings)} PROX recording(s) in {args.out}; fit one with: mcd fit "
          f"{recordings[0] if recordings else args.out / '<scene>/recordings/<rec>'} --method mcd_full "
          "--intrinsics calibration --out RESULTS")
    return 0
