"""How much of the scene deformation Stage 3 can recover at best: Stage 3 from the true bodies.

For every sequence of a generated dataset, Stage 3 (``mcd.stages.stage3.run_stage3``) runs from the
ground-truth bodies with the ground-truth body contacts, on every ``--every``-th frame, once per
variant of its settings. Each variant's region deformation error (``validation.metrics``, vertices
displaced by more than 5 mm in the ground truth) is pooled over all scored vertex-frames and
divided by the undeformed rest mesh's; the share of the rest mesh's region error lying outside the
movable area bounds what any deformation inside it can recover.

Variants: ``paper`` (the defaults: the k = 3 ring of the paper), ``whole_part`` (k = 100: the whole
soft object is movable, held where it rests on the rigid scene), or any Stage-3 settings as JSON.

Run: OMP_NUM_THREADS=1 .venv/bin/python benchmarks/deformation_ceiling.py --data DATA --out ceiling.json
     [--every 5] [--variant NAME JSON ...]
Writes the JSON atomically and prints one line per sequence and variant.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from mcd.body.base import transform_params  # noqa: E402
from mcd.io import read_dataset, read_sequence  # noqa: E402
from mcd.io.versions import package_versions  # noqa: E402
from mcd.pipeline import FitConfig, prepare_inputs  # noqa: E402
from mcd.stages.stage3 import run_stage3  # noqa: E402
from mcd.stages.stage3_config import Stage3Config  # noqa: E402
from validation.evaluate import params_np_to_torch  # noqa: E402
from validation.metrics import scene_deformation_error  # noqa: E402

VARIANTS = {"paper": {}, "whole_part": {"k_ring": 100}}


def true_bodies(seq, frames: np.ndarray) -> tuple:
    """(fit inputs, ground-truth bodies of ``frames`` in the camera frame) of one sequence."""
    inputs = prepare_inputs(seq, FitConfig())
    w2c = np.asarray(seq.camera.world_to_camera, dtype=np.float64)
    R, t = (torch.as_tensor(x, dtype=torch.float32) for x in (w2c[:3, :3], w2c[:3, 3]))
    bodies = transform_params(inputs.body_model, params_np_to_torch(seq.gt.body), R, t)
    return inputs, bodies.index(torch.as_tensor(frames))


def sequence_ceiling(seq, frames: np.ndarray, inputs, bodies, stage3: Stage3Config) -> dict:
    """Region error sums (mm) of the rest mesh and of Stage 3 from the true ``bodies`` on ``frames``."""
    probs = inputs.gt_body_contacts[frames].astype(np.float32)
    out = run_stage3(bodies, inputs.keypoints[frames], probs, inputs.scene_cam, inputs.K, inputs.dist,
                     inputs.body_model, stage3)
    c2w = np.linalg.inv(np.asarray(seq.camera.world_to_camera, dtype=np.float64))
    pred = out.scene_vertices @ c2w[:3, :3].T + c2w[:3, 3]
    gt, rest = seq.gt.scene_vertices[frames], seq.scene.vertices
    before = scene_deformation_error(np.broadcast_to(rest, gt.shape), gt, rest)
    after = scene_deformation_error(pred, gt, rest)
    region = before.region_mask
    # Stage 3 leaves every vertex it does not move bitwise at its rest position.
    moved = (out.scene_vertices != np.asarray(inputs.scene_cam.vertices)).any(axis=-1)
    return {"n_region": int(region.sum()), "frames_with_area": int((out.diagnostics.n_movable > 0).sum()),
            "rest_sum_mm": float(before.per_vertex_mm[region].sum()),
            "pred_sum_mm": float(after.per_vertex_mm[region].sum()),
            "rest_sum_outside_moved_mm": float(before.per_vertex_mm[region & ~moved].sum())}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, required=True, help="dataset folder written by mcd generate")
    ap.add_argument("--out", type=Path, required=True, help="JSON to write")
    ap.add_argument("--every", type=int, default=5, help="score every this many frames")
    ap.add_argument("--variant", nargs=2, action="append", metavar=("NAME", "JSON"),
                    help="Stage-3 settings to try (default: paper and whole_part)")
    args = ap.parse_args()
    if args.every < 1:
        ap.error(f"--every: expected an integer >= 1, got {args.every}")
    variants = {n: json.loads(j) for n, j in args.variant} if args.variant else VARIANTS
    configs = {n: Stage3Config.from_dict(v) for n, v in variants.items()}
    result = {"data": str(args.data), "every": args.every, "variants": variants,
              "package_versions": package_versions(), "sequences": {}}
    totals = {n: np.zeros(3) for n in variants}
    for entry in read_dataset(args.data):
        seq = read_sequence(entry)
        frames = np.arange(0, len(seq.frames), args.every)
        inputs, bodies = true_bodies(seq, frames)
        per = {}
        for name, cfg in configs.items():
            r = sequence_ceiling(seq, frames, inputs, bodies, cfg)
            per[name] = r
            totals[name] += [r["rest_sum_mm"], r["pred_sum_mm"], r["rest_sum_outside_moved_mm"]]
            ratio = r["pred_sum_mm"] / r["rest_sum_mm"] if r["rest_sum_mm"] else float("nan")
            print(f"{seq.name:32s} {name:12s} region ratio {ratio:.3f}  outside the moved area "
                  f"{r['rest_sum_outside_moved_mm'] / max(r['rest_sum_mm'], 1e-12):.2f}", flush=True)
        result["sequences"][seq.name] = per
    result["pooled"] = {n: {"region_ratio": float(s[1] / s[0]), "rest_share_outside_moved": float(s[2] / s[0])}
                        for n, s in totals.items() if s[0] > 0}
    for n, p in result["pooled"].items():
        print(f"pooled {n:12s} region ratio {p['region_ratio']:.3f}  rest error outside the moved area "
              f"{p['rest_share_outside_moved']:.2f}")
    tmp = args.out.with_suffix(args.out.suffix + ".tmp")
    tmp.write_text(json.dumps(result, indent=1))
    tmp.replace(args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
