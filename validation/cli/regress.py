"""``mcd regress``: the command line of :func:`validation.regress.run_regress`."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import validation.regress
from mcd.tolerances import REGRESS_REL_TOL
from validation.cli.fit import METHOD_HELP
from validation.evaluate import format_table
from validation.regress import DEFAULT_BASELINE, format_diff, run_regress


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("regress", help="accuracy regression against validation/baselines/quick.json",
                       description=validation.regress.__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--update", action="store_true", help="rewrite the baseline file from this run")
    p.add_argument("--baseline", type=Path, default=DEFAULT_BASELINE, help="baseline file (default: %(default)s)")
    p.add_argument("--data", type=Path, help="dataset folder instead of the cached quick preset")
    p.add_argument("--methods", "--method", nargs="+", dest="methods",
                   help=f"methods to fit, each {METHOD_HELP} (default: every built-in method)")
    p.add_argument("--config", type=Path, help="YAML/JSON FitConfig overrides")
    p.add_argument("--cache", type=Path, help="cache folder of the generated data (default: $MCD_CACHE_DIR or "
                                              "~/.cache/mocapdeform, + /regress)")
    p.add_argument("--out", type=Path, help="keep the fitted results in this (new) folder")
    p.add_argument("--rel-tol", type=float, default=REGRESS_REL_TOL, help="relative tolerance written by --update")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bars")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    try:
        outcome = run_regress(args.baseline, args.update, args.data, args.methods, args.config, args.cache,
                              args.out, args.rel_tol, progress=not args.no_progress)
    except (ValueError, FileNotFoundError) as exc:
        hint = "" if args.update or Path(args.baseline).is_file() else " (no baseline yet: run mcd regress --update)"
        print(f"mcd regress: {exc}{hint}", file=sys.stderr)
        return 2
    print(format_table(outcome.report))
    if outcome.comparison is None:
        print(f"[mcd regress] baseline rewritten: {outcome.baseline_path} (commit it on purpose)")
        return outcome.status
    cmp = outcome.comparison
    if cmp.passed:
        print(format_diff(cmp))
        better = [c for c in cmp.checks if c.status in ("better", "new")]
        print(f"[mcd regress] PASS: {len(cmp.checks)} checks against {outcome.baseline_path}"
              + (f"; {len(better)} better or new (consider --update)" if better else ""))
    else:
        print(f"[mcd regress] FAIL: {len(cmp.failures)} metric(s) worse than allowed by {outcome.baseline_path}:")
        print(format_diff(cmp, only=("worse", "missing")))
    return outcome.status
