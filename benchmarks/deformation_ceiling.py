"""How much of the scene deformation Stage 3 can recover at best: Stage 3 from the true bodies.

For every sequence of a generated dataset, Stage 3 (``mcd.stages.stage3.run_stage3``) runs from the
ground-truth bodies with the ground-truth body contacts, on every ``--every``-th frame, once per
variant of its settings. Each variant's region deformation error (``validation.metrics``, vertices
displaced by more than 5 mm in the ground truth) is pooled over all scored vertex-frames and
divided by the undeformed rest mesh's; the share of the rest mesh's region error lying outside the
movable area bounds what any deformation inside it can recover.

Variants: ``paper`` (the defaults: the k = 3 ring of the paper), ``whole_part`` (k = 100: the whole
soft object is movable, held where it rests on the rigid scene), any Stage-3 settings as JSON, and
``elastic``: the volumetric linear-elastic model of the soft parts (``mcd.elastic``: TetGen tets, a
nominal Poisson's ratio, frictionless contact with the true body lowered onto the part from above),
held where it rests on the rigid scene. A variant JSON with ``"model": "elastic"`` sets its
``poisson``. The contact fixes the elastic dent's shape whatever Young's modulus is; the elastic rows
also give the force the dent would carry at the ground truth's own modulus, against the support force
the simulation recorded on that part (``force_ratio_at_gt_modulus``: below 1, the simulated foam is
stiffer than the continuum's linear elasticity on finer tets).

Ratios are pooled over all sequences and per furniture type.

Run: OMP_NUM_THREADS=1 .venv/bin/python benchmarks/deformation_ceiling.py --data DATA --out ceiling.json
     [--every 5] [--variant NAME JSON ...]
Writes the JSON atomically and prints one line per sequence and variant.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from mcd.body import load_body_model  # noqa: E402
from mcd.body.base import transform_params  # noqa: E402
from mcd.elastic import BodySurface, ElasticPart, soft_part_meshes  # noqa: E402
from mcd.io import read_dataset, read_sequence  # noqa: E402
from mcd.io._files import write_json  # noqa: E402
from mcd.io.versions import package_versions  # noqa: E402
from mcd.pipeline import FitConfig, prepare_inputs  # noqa: E402
from mcd.stages.controls import supported_vertices  # noqa: E402
from mcd.stages.deformable import deformable_mask  # noqa: E402
from mcd.stages.stage3 import run_stage3  # noqa: E402
from mcd.stages.stage3_config import Stage3Config  # noqa: E402
from validation.evaluate import params_np_to_torch  # noqa: E402
from validation.metrics import scene_deformation_error  # noqa: E402

VARIANTS = {"paper": {}, "whole_part": {"k_ring": 100}, "elastic": {"model": "elastic", "poisson": 0.3}}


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


def elastic_parts(scene, soft: np.ndarray, poisson: float, names: dict | None = None) -> list[ElasticPart]:
    """The elastic model of ``scene``'s soft parts (``soft`` (N,) bool), held where they rest on the rigid scene."""
    supported = supported_vertices(scene.vertices, scene.faces, soft, Stage3Config().support_distance)
    parts = []
    for mesh in soft_part_meshes(scene.vertices, scene.faces, soft, scene.part_ids, names):
        fixed = np.zeros(len(mesh.nodes), dtype=bool)
        fixed[:mesh.n_surface] = supported[mesh.scene_index] | ~soft[mesh.scene_index]
        parts.append(ElasticPart(mesh, fixed, poisson))
    return parts


def elastic_ceiling(seq, frames: np.ndarray, poisson: float) -> dict:
    """Region error sums (mm) of the rest mesh and of the elastic model pressed by the true bodies."""
    scene = seq.scene
    soft = deformable_mask(scene)
    # The generator names a label's parts label_0, label_1, ... in part-id order, a lone part by its label.
    label_of = {int(p): scene.label_names[scene.labels[np.flatnonzero(scene.part_ids == p)[0]]]
                for p in np.unique(scene.part_ids[soft])}
    names = {}
    for label in set(label_of.values()):
        ids = sorted(p for p, lab in label_of.items() if lab == label)
        names.update({p: label if len(ids) == 1 else f"{label}_{k}" for k, p in enumerate(ids)})
    parts = elastic_parts(scene, soft, poisson, names)
    faces = load_body_model(seq.gt.body.model).faces
    materials = seq.gt.sim_meta.get("materials", {})
    gt, rest = seq.gt.scene_vertices[frames], scene.vertices
    pred = np.broadcast_to(rest, gt.shape).copy()
    moved = np.zeros(gt.shape[:2], dtype=bool)
    forces, support, seconds, inverted, unconverged = [], [], [], 0, 0
    for k, t in enumerate(frames):
        start = time.perf_counter()
        body = BodySurface(seq.gt.vertices[t], faces)
        for part in parts:
            sol = part.solve(body, approach=[0.0, 0.0, 1.0])       # world frame: z up
            pred[k, part.mesh.scene_index] += sol.displacement[:part.mesh.n_surface]
            moved[k, part.mesh.scene_index] = np.linalg.norm(sol.displacement[:part.mesh.n_surface], axis=1) > 5e-4
            inverted += sol.inverted_tets
            unconverged += not sol.converged
            young = materials.get(part.mesh.name, {}).get("young")
            recorded = seq.gt.certificates[t].get("support_forces", {}).get(part.mesh.name, 0.0)
            if young and recorded > 0.05 * seq.gt.sim_meta.get("body_weight", np.inf):
                forces.append(-sol.force[:, 2].sum() * young)
                support.append(recorded)
        seconds.append(time.perf_counter() - start)
    before = scene_deformation_error(np.broadcast_to(rest, gt.shape), gt, rest)
    after = scene_deformation_error(pred, gt, rest)
    region = before.region_mask
    return {"n_region": int(region.sum()), "frames_with_area": int(moved.any(axis=1).sum()),
            "rest_sum_mm": float(before.per_vertex_mm[region].sum()),
            "pred_sum_mm": float(after.per_vertex_mm[region].sum()),
            "rest_sum_outside_moved_mm": float(before.per_vertex_mm[region & ~moved].sum()),
            "inverted_tets": int(inverted), "unconverged_solves": int(unconverged),
            "seconds_per_frame": float(np.median(seconds)) if seconds else 0.0,
            "force_ratio_at_gt_modulus": float(np.sum(forces) / np.sum(support)) if support else None}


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
    configs = {n: (v if v.get("model") == "elastic" else Stage3Config.from_dict(v)) for n, v in variants.items()}
    result = {"data": str(args.data), "every": args.every, "variants": variants,
              "package_versions": package_versions(), "sequences": {}}
    totals = {n: {} for n in variants}
    for entry in read_dataset(args.data):
        seq = read_sequence(entry)
        frames = np.arange(0, len(seq.frames), args.every)
        inputs, bodies = true_bodies(seq, frames)
        kind = seq.gt.sim_meta.get("furniture_type", "unknown")
        per = {"furniture_type": kind}
        for name, cfg in configs.items():
            if isinstance(cfg, dict):
                r = elastic_ceiling(seq, frames, float(cfg.get("poisson", 0.3)))
            else:
                r = sequence_ceiling(seq, frames, inputs, bodies, cfg)
            per[name] = r
            sums = np.array([r["rest_sum_mm"], r["pred_sum_mm"], r["rest_sum_outside_moved_mm"]])
            for key in ("all", kind):
                totals[name][key] = totals[name].get(key, np.zeros(3)) + sums
            ratio = r["pred_sum_mm"] / r["rest_sum_mm"] if r["rest_sum_mm"] else float("nan")
            print(f"{seq.name:32s} {name:12s} region ratio {ratio:.3f}  outside the moved area "
                  f"{r['rest_sum_outside_moved_mm'] / max(r['rest_sum_mm'], 1e-12):.2f}", flush=True)
        result["sequences"][seq.name] = per
    pooled = {n: {key: {"region_ratio": float(s[1] / s[0]), "rest_share_outside_moved": float(s[2] / s[0])}
                  for key, s in by.items() if s[0] > 0} for n, by in totals.items()}
    result["pooled"] = {n: p["all"] for n, p in pooled.items() if "all" in p}
    result["pooled_by_type"] = {n: {k: v for k, v in p.items() if k != "all"} for n, p in pooled.items()}
    for n, by in pooled.items():
        for key, p in by.items():
            print(f"pooled {n:12s} {key:8s} region ratio {p['region_ratio']:.3f}  rest error outside the moved "
                  f"area {p['rest_share_outside_moved']:.2f}")
    write_json(args.out, result)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
