"""The scene-deformation error map of several methods' results side by side, one frame, one scale.

Panels: the rest mesh and every given method that outputs a deformed scene
(``validation.report.deformation_map_figure``), at the frame with the largest ground-truth
deformation of the sequence (or ``--frame``).

Run: .venv/bin/python benchmarks/deformation_figure.py --data DATA --sequence NAME
     --results mcd_full=RES/mcd_full mcd_elastic=RES/mcd_elastic --out docs/img/x.png [--frame T]
"""
from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from mcd.io import read_sequence  # noqa: E402
from validation.report import choose_frame, deformation_map_figure, load_method_results  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, required=True)
    ap.add_argument("--sequence", required=True)
    ap.add_argument("--results", nargs="+", required=True, metavar="METHOD=DIR")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--frame", type=int)
    args = ap.parse_args()
    roots = {}
    for spec in args.results:
        method, sep, root = spec.partition("=")
        if not sep:
            ap.error(f"--results: expected METHOD=DIR, got {spec!r}")
        roots[method] = Path(root)
    seq = read_sequence(args.data / args.sequence)
    if seq.gt is None:
        ap.error(f"{args.sequence}: has no ground truth to measure the deformation against")
    results = {m: r[seq.name] for m, r in load_method_results(roots, [seq]).items()}
    t = choose_frame([seq]).frame if args.frame is None else args.frame
    if not 0 <= t < len(seq.frames):
        ap.error(f"--frame: expected 0..{len(seq.frames) - 1}, got {t}")
    print(deformation_map_figure(seq, t, results, args.out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
