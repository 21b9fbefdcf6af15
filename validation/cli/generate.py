"""``mcd generate``: the command line of :func:`synth.generate.generate`."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from mcd.config import ConfigError, merge_config
from synth.config import load_config
from synth.generate import generate


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "generate", help="generate a synthetic dataset with exact ground truth",
        description="Generate (or resume) a synthetic dataset in format v1.",
    )
    p.add_argument("--preset", default="quick", help="named preset: quick (CI) or standard (benchmark)")
    p.add_argument("--config", type=Path, default=None,
                   help="YAML/JSON file overriding preset parameters (physics included)")
    p.add_argument("--seed", type=int, default=None, help="master seed (overrides the config)")
    p.add_argument("--smplx-model", type=Path, default=None, metavar="DIR",
                   help="SMPL-X bodies from this model folder (SMPLX_<GENDER>.npz) instead of Anny: sets "
                        "body.model smplx, body.model_path DIR and body.resolution full")
    p.add_argument("--out", type=Path, required=True, help="dataset folder (resumed when it exists)")
    p.add_argument("--workers", type=int, default=1, help="parallel worker processes")
    p.add_argument("--preview", action="store_true", help="write a contact-sheet PNG per sequence")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Run ``mcd generate`` from parsed arguments; returns the exit status (2: a bad config)."""
    try:
        cfg = load_config(args.preset, args.config, seed=args.seed)
        if args.smplx_model is not None:
            cfg = merge_config(cfg, {"body": {"model": "smplx", "model_path": str(args.smplx_model.resolve()),
                                              "resolution": "full"}})
    except ConfigError as exc:
        print(f"mcd generate: {exc}", file=sys.stderr)
        return 2
    report = generate(cfg, args.out, workers=args.workers, preview=args.preview, progress=not args.no_progress)
    print(f"mcd generate: {len(report.written)} sequences written, {len(report.skipped)} already complete, "
          f"{report.frames} frames in {report.seconds:.1f} s ({report.frames_per_second:.2f} frames/s) "
          f"-> {report.out_dir}")
    if report.failed:
        print(f"mcd generate: {len(report.failed)} sequence(s) failed after every attempt: "
              f"{', '.join(report.failed)} (reasons in {report.out_dir / 'failures.json'})", file=sys.stderr)
        return 1
    return 0
