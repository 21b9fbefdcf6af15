"""``mcd stress``: the command line of :func:`validation.stress.run_stress`."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import validation.stress
from validation.cli.fit import METHOD_HELP
from validation.report import ordered_methods
from validation.stress import AXES, run_stress


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("stress", help="accuracy of every method against one difficulty level",
                       description=validation.stress.__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--axis", required=True, choices=sorted(AXES))
    p.add_argument("--levels", type=float, nargs="+",
                   help="levels (default per axis: " + "; ".join(f"{a.name} {list(a.default_levels)}"
                                                                 for a in AXES.values()) + ")")
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.add_argument("--methods", "--method", nargs="+", dest="methods",
                   help=f"methods, each {METHOD_HELP} (default: every built-in method)")
    p.add_argument("--preset", default="quick", help="generator preset when no --data is given")
    p.add_argument("--data", type=Path, help="existing dataset (all axes but occlusion)")
    p.add_argument("--config", type=Path, help="YAML/JSON with optional 'generator' and 'fit' sections")
    p.add_argument("--seed", type=int, help="seed of the generator, the methods and the perturbations")
    p.add_argument("--sequences", type=int, help="only the first N sequences (e.g. --preset standard --sequences 4)")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bars")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    levels = args.levels if args.levels else AXES[args.axis].default_levels
    try:
        report = run_stress(args.axis, levels, args.out, args.methods, args.preset, args.data, args.config, args.seed,
                            progress=not args.no_progress, sequences=args.sequences)
    except ValueError as exc:
        print(f"mcd stress: {exc}", file=sys.stderr)
        return 2
    c = report.content
    print(f"{'method':<10}" + "".join(f"{lv:>14g}" for lv in c["levels"]) + "   (PJE mm / non-collision %)")
    for m in ordered_methods(c["results"]):
        cells = [("-" if r["pje_mm"] is None else f"{r['pje_mm']:.1f}") + "/" +
                 ("-" if r["non_collision_pct"] is None else f"{r['non_collision_pct']:.1f}") for r in c["results"][m]]
        print(f"{m:<10}" + "".join(f"{x:>14}" for x in cells))
    for t in c["targets"]:
        if t["holds"] is False:
            print(f"[mcd stress] target not met at {c['axis']} = {t['level']:g}: {t['target']}")
    print(f"[mcd stress] wrote {report.json_path} and {report.png_path}"
          + (f"; {report.failures} failure(s) recorded there" if report.failures else ""))
    return 1 if report.failures else 0
