"""Stage-2 time per frame and its growth with the scene mesh size.

A seated Anny body on a box chair (the scene of tests/test_stage2.py), T frames with a small
sway, the chair subdivided 1-to-4 (same surface) to scene meshes from ~5k to ~1.2M vertices.
For each size: the one-off scene index build, then ``run_stage2`` with that index, split into
raycast, translation pass and full pass (wall clock); seconds per frame exclude the index build,
and "cpu s/fr" is the process CPU time per frame (all threads), which is what a shared machine
does not distort.

Run: .venv/bin/python benchmarks/bench_stage2.py [--frames 30] [--levels 4 5 6 7 8]
     [--resolution full] [--fit-resolution low] [--json out.json]
On 2 cores: taskset -c 0,1 env OMP_NUM_THREADS=2 .venv/bin/python benchmarks/bench_stage2.py
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np
import torch

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from mcd.body import load_body_model  # noqa: E402
from mcd.geometry import subdivide  # noqa: E402
from mcd.io.structures import SceneMesh  # noqa: E402
from mcd.stages.raycast_contacts import SceneIndex  # noqa: E402
from mcd.stages.stage2 import run_stage2  # noqa: E402
from mcd.stages.stage2_config import Stage2Config  # noqa: E402
from tests.test_stage2 import seated_scene  # noqa: E402


def subdivided(scene: SceneMesh, levels: int) -> SceneMesh:
    mesh = subdivide(scene.vertices, scene.faces, levels)
    n = len(mesh.vertices)
    return SceneMesh(vertices=mesh.vertices, faces=mesh.faces, labels=np.zeros(n, np.int32),
                     label_names=scene.label_names, deformable=np.zeros(n, bool), part_ids=np.zeros(n, np.int32))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=30)
    ap.add_argument("--levels", type=int, nargs="+", default=[4, 5, 6, 7, 8])
    ap.add_argument("--resolution", default="full", help="body model given to Stage 2 (the pipeline's: full)")
    ap.add_argument("--fit-resolution", default="low", help="Stage2Config.fit_resolution ('none' = input model)")
    ap.add_argument("--json", default=None, help="also write the table as JSON here")
    ap.add_argument("--config", default=None, help="Stage2Config overrides as a JSON object")
    args = ap.parse_args()

    model = load_body_model("anny", args.resolution)
    base = seated_scene(model, frames=args.frames, width=640, image_height=480)
    T = args.frames
    sway = torch.as_tensor(np.stack([0.01 * np.sin(np.linspace(0, 2 * np.pi, T)), np.zeros(T), np.zeros(T)], 1))
    stage1 = base.stage1.replace(transl=base.stage1.transl + sway.float())
    fit = None if args.fit_resolution == "none" else args.fit_resolution
    overrides = json.loads(args.config) if args.config else {}
    cfg = Stage2Config.from_dict({"fit_resolution": fit, **overrides})
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}, body anny/{args.resolution} "
          f"(V={model.num_vertices}), fit {fit or args.resolution}, T={T}, image 640x480")
    print(f"{'levels':>6} {'N':>9} {'F':>9} {'index s':>8} {'raycast':>8} {'transl':>8} {'full':>8} "
          f"{'s/frame':>8} {'cpu s/fr':>8} {'hits/fr':>8} {'transl err cm':>13}")
    rows = []
    for levels in args.levels:
        scene = subdivided(base.scene_cam, levels)
        index = SceneIndex.from_scene(scene, nearest=cfg.nearest)
        start, cpu = time.perf_counter(), time.process_time()
        res = run_stage2(stage1, base.keypoints, base.masks, base.probs, scene, base.K, None, model, cfg,
                         scene_index=index)
        wall, cpu = time.perf_counter() - start, time.process_time() - cpu
        tm = res.timings
        err = 100 * float((res.params.transl - base.gt.transl - sway.float()).norm(dim=-1).mean())
        row = {"levels": levels, "scene_vertices": len(scene.vertices), "scene_faces": len(scene.faces),
               "index_build_s": index.build_seconds, "raycast_s": tm.raycast, "translation_pass_s": tm.translation_pass,
               "full_pass_s": tm.full_pass, "total_s": wall, "seconds_per_frame": wall / T,
               "cpu_seconds_per_frame": cpu / T,
               "hits_per_frame": float(np.mean([h.n_hits for h in res.hits])), "transl_error_cm": err}
        rows.append(row)
        print(f"{levels:>6} {row['scene_vertices']:>9} {row['scene_faces']:>9} {index.build_seconds:>8.3f} "
              f"{tm.raycast:>8.3f} {tm.translation_pass:>8.3f} {tm.full_pass:>8.3f} {wall / T:>8.3f} {cpu / T:>8.3f} "
              f"{row['hits_per_frame']:>8.1f} {err:>13.2f}")
    if args.json:
        tmp = args.json + ".tmp"
        with open(tmp, "w") as fh:
            json.dump({"frames": T, "body": args.resolution, "fit_resolution": fit, "rows": rows}, fh, indent=2)
        os.replace(tmp, args.json)


if __name__ == "__main__":
    main()
