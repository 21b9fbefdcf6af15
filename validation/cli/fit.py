"""``mcd fit``: the command line of :func:`validation.fit.fit_dataset`."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from mcd.config import config_from_dict, load_config_file
from mcd.io.prox import ProxRecordingConfig
from mcd.methods import ENTRY_POINT_GROUP
from mcd.pipeline import METHODS, FitConfig
from validation.fit import StrictRefusal, fit_dataset

#: What --method / --methods take, for every command's help.
METHOD_HELP = (f"a built-in method ({', '.join(METHODS)}), a plug-in 'package.module:function' or the name of an "
               f"entry point of group {ENTRY_POINT_GROUP} (docs/methods.md)")


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("fit", help="run a method on a dataset or a PROX-style recording")
    p.add_argument("data", type=Path, help="dataset folder, sequence folder or PROX-style recording folder")
    p.add_argument("--method", required=True, help=METHOD_HELP)
    p.add_argument("--out", type=Path, required=True, help="results folder")
    p.add_argument("--config", type=Path, help="YAML/JSON overrides of the FitConfig")
    p.add_argument("--seed", type=int, help="overrides config.seed")
    p.add_argument("--strict", action="store_true",
                   help="exit 3 when most frames failed or fell back (a warning otherwise; docs/errors.md)")
    g = p.add_argument_group("PROX-style recordings (defaults: PROX's own conventions; docs/dataset-format.md)")
    g.add_argument("--flip", action=argparse.BooleanOptionalAction, default=None,
                   help="un-mirror the stored Kinect frames and masks (default: on, as PROX)")
    g.add_argument("--intrinsics", choices=("prox_config", "calibration"),
                   help="PROX's fitting intrinsics without distortion (default), or calibration/Color.json's")
    g.add_argument("--prox-config", type=Path, help="PROX fitting config (YAML with focal_length_x/y, "
                   "camera_center_x/y); default PROX.yaml's values")
    g.add_argument("--deformable-labels", nargs="+", metavar="LABEL",
                   help="scene labels that deform (default: sofa bed)")
    g.add_argument("--semantics", type=Path, help="scene labels file (PROX-E *_withlabels.ply or .npz)")
    g.add_argument("--scene", help="scene name (default: the recording name up to its first '_')")
    g.add_argument("--image-size", type=int, nargs=2, metavar=("W", "H"), help="needed without a Color folder")
    g.add_argument("--fps", type=float, help="nominal frame rate (default: from the frame names' timestamps)")
    g.add_argument("--start", type=int, help="first frame (index into the sorted frames)")
    g.add_argument("--stop", type=int, help="frame index to stop before")
    g.add_argument("--step", type=int, help="take every STEP-th frame")
    p.set_defaults(func=run)


#: --option -> ProxRecordingConfig field.
_PROX_OPTIONS = {"flip": "flip_images", "intrinsics": "intrinsics", "prox_config": "prox_config",
                 "deformable_labels": "deformable_labels", "semantics": "semantics", "scene": "scene_name",
                 "image_size": "image_size", "fps": "fps", "start": "start", "stop": "stop", "step": "step"}


def build_prox_config(args: argparse.Namespace) -> ProxRecordingConfig:
    """The PROX reader config of the options given (the others keep PROX's defaults)."""
    given = {name: getattr(args, opt) for opt, name in _PROX_OPTIONS.items() if getattr(args, opt) is not None}
    for key in ("prox_config", "semantics"):
        if key in given:
            given[key] = str(given[key])
    return config_from_dict(ProxRecordingConfig, given)


def build_config(config_file: Path | None, seed: int | None) -> FitConfig:
    data = load_config_file(config_file) if config_file else {}
    if seed is not None:
        data["seed"] = seed
    return config_from_dict(FitConfig, data)


def run(args: argparse.Namespace) -> int:
    try:
        cfg = build_config(args.config, args.seed)
        prox = build_prox_config(args)
        failures = fit_dataset(args.data, args.method, args.out, cfg, strict=args.strict, prox=prox)
    except ValueError as exc:
        print(f"[mcd fit] {exc}", file=sys.stderr)
        return 2
    except StrictRefusal as exc:
        print(f"[mcd fit] --strict: {exc}; results in {args.out}", file=sys.stderr)
        return 3
    print(f"[mcd fit] results in {args.out}" + (f"; {len(failures)} sequence(s) failed, see "
                                                  f"{args.out / 'failures.json'}" if failures else ""))
    return 1 if failures else 0
