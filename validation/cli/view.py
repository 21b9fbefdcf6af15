"""``mcd view``: the command line of :func:`validation.view.write_view`."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path



def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("view", help="write a Rerun recording (.rrd) of sequences and results, to turn around in 3D",
                       description="Write a Rerun recording (.rrd) of sequences and results: camera, detections, "
                                   "rest and ground-truth scenes, each method's body and deformed scene coloured by "
                                   "its error, contacts, raycast hits and per-frame error plots (docs/viewing.md).")
    p.add_argument("data", type=Path, help="dataset folder, sequence folder or PROX-style recording")
    p.add_argument("results", type=Path, nargs="*", help="results folders written by mcd fit (one per method)")
    p.add_argument("--sequence", help="only this sequence (default: every sequence of DATA)")
    p.add_argument("--out", type=Path, required=True, help="the .rrd file to write")
    p.add_argument("--spawn", action="store_true", help="open the written file in the Rerun viewer")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    # Imported here: the Rerun SDK takes about a second to import, which every other command would pay.
    from validation.view import open_viewer, write_view

    try:
        summary = write_view(args.data, args.results, args.sequence, args.out)
    except ValueError as exc:
        print(f"mcd view: {exc}", file=sys.stderr)
        return 2
    methods = sorted({m for ms in summary.methods.values() for m in ms})
    print(f"[mcd view] wrote {summary.path} ({summary.num_bytes / 1e6:.1f} MB, {summary.seconds:.1f} s): "
          f"{len(summary.sequences)} sequence(s), methods: {', '.join(methods) or 'none'}")
    print(f"[mcd view] open it with: rerun {summary.path}   (or: rerun --web-viewer {summary.path})")
    if args.spawn:
        open_viewer(summary.path)
    return 0
