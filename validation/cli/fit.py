"""``mcd fit``: the command line of :func:`validation.fit.fit_dataset`."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from mcd.config import config_from_dict, load_config_file
from mcd.pipeline import METHODS, FitConfig
from validation.fit import StrictRefusal, fit_dataset


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("fit", help="run a method on a dataset or a PROX-style recording")
    p.add_argument("data", type=Path, help="dataset folder, sequence folder or PROX-style recording folder")
    p.add_argument("--method", required=True, choices=sorted(METHODS))
    p.add_argument("--out", type=Path, required=True, help="results folder")
    p.add_argument("--config", type=Path, help="YAML/JSON overrides of the FitConfig")
    p.add_argument("--seed", type=int, help="overrides config.seed")
    p.add_argument("--strict", action="store_true",
                   help="exit 3 when most frames failed or fell back (a warning otherwise; docs/errors.md)")
    p.set_defaults(func=run)


def build_config(config_file: Path | None, seed: int | None) -> FitConfig:
    data = load_config_file(config_file) if config_file else {}
    if seed is not None:
        data["seed"] = seed
    return config_from_dict(FitConfig, data)


def run(args: argparse.Namespace) -> int:
    try:
        cfg = build_config(args.config, args.seed)
        failures = fit_dataset(args.data, args.method, args.out, cfg, strict=args.strict)
    except ValueError as exc:
        print(f"[mcd fit] {exc}", file=sys.stderr)
        return 2
    except StrictRefusal as exc:
        print(f"[mcd fit] --strict: {exc}; results in {args.out}", file=sys.stderr)
        return 3
    print(f"[mcd fit] results in {args.out}" + (f"; {len(failures)} sequence(s) failed, see "
                                                  f"{args.out / 'failures.json'}" if failures else ""))
    return 1 if failures else 0
