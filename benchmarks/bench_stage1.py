"""Stage-1 seconds per frame (amortised over a T-frame sequence) and accuracy on synthetic views.

Each set is one camera view of T posed Anny bodies (40% seated, 27% lying, 33% standing; poses
from synth.motion's postures, camera 2-4 m, 640x480, 50-70 deg FOV, azimuth within
+-75 deg of the body's facing; see tests/test_stage1.py::synthetic_view), ground-truth keypoints
of the full-resolution model. Reported per condition: PA-PJE and PJE on the main joints (mm,
validation.metrics), wall-clock and process-CPU seconds per frame (CPU time is what a shared
machine does not distort). Conditions: sigma = 2 px noise with 3% dropouts and an unknown shape
(the target: PA-PJE <= 60 mm, <= 0.5 s per frame), and noise-free with the true shape known.

Run: .venv/bin/python benchmarks/bench_stage1.py [--frames 30] [--sets 3] [--threads 1] [--json out.json]
(on 2 cores, taskset -c 0,1; one torch thread, the Stage1Config default, was the fastest here).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time

import numpy as np
import torch

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from mcd.body import load_body_model  # noqa: E402
from mcd.stages.config import Stage1Config  # noqa: E402
from mcd.stages.stage1 import fit_stage1  # noqa: E402
from tests.test_stage1 import HEIGHT, WIDTH, fitted_main_joints, synthetic_view  # noqa: E402
from validation.metrics import pa_pje, pje  # noqa: E402


def postures(T: int) -> list[str]:
    seated, lying = round(0.4 * T), round(0.27 * T)
    return ["seated"] * seated + ["lying"] * lying + ["standing"] * (T - seated - lying)


def run(T: int, sets: int, noise: float, known_shape: bool, low, threads: int) -> dict:
    pa, pj, wall, cpu, flags = [], [], 0.0, 0.0, {}
    for seed in range(sets):
        view = synthetic_view(postures(T), seed=100 + seed, noise_px=noise, dropout=0.03 if noise else 0.0)
        cfg = dataclasses.replace(Stage1Config(), optimize_shape=not known_shape, torch_threads=threads)
        shape = view.params.shape[0] if known_shape else None
        w0, c0 = time.perf_counter(), time.process_time()
        res = fit_stage1(view.keypoints, view.K, view.dist, (WIDTH, HEIGHT), low, cfg, shape=shape)
        wall += time.perf_counter() - w0
        cpu += time.process_time() - c0
        joints = fitted_main_joints(res.params)
        pa.append(pa_pje(joints, view.main_joints).per_frame_mm)
        pj.append(pje(joints, view.main_joints).per_frame_mm)
        for f in res.flags:
            for name in f:
                flags[name] = flags.get(name, 0) + 1
    pa, pj = np.concatenate(pa), np.concatenate(pj)
    return {"frames": int(len(pa)), "pa_pje_mm": float(pa.mean()), "pa_pje_median_mm": float(np.median(pa)),
            "pa_pje_p90_mm": float(np.percentile(pa, 90)), "pje_mm": float(pj.mean()),
            "wall_s_per_frame": wall / len(pa), "cpu_s_per_frame": cpu / len(pa), "flags": flags}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=30, help="frames per sequence (T)")
    ap.add_argument("--sets", type=int, default=3, help="synthetic sequences per condition")
    ap.add_argument("--threads", type=int, default=1, help="torch intra-op threads (Stage1Config.torch_threads)")
    ap.add_argument("--json", default=None, help="also write the results here")
    args = ap.parse_args()
    low = load_body_model("anny", resolution="low")
    warm = synthetic_view(["standing"], seed=0)
    fit_stage1(warm.keypoints, warm.K, warm.dist, (WIDTH, HEIGHT), low)  # warm-up: caches, first allocations
    results = {
        "sigma2_unknown_shape": run(args.frames, args.sets, 2.0, False, low, args.threads),
        "noise_free_known_shape": run(args.frames, args.sets, 0.0, True, low, args.threads),
    }
    print(f"Stage 1, T = {args.frames}, {args.sets} sequences per condition, {args.threads} thread(s)")
    print(f"{'condition':26s} {'frames':>6s} {'PA-PJE':>7s} {'median':>7s} {'p90':>6s} {'PJE':>6s} "
          f"{'wall s/fr':>9s} {'cpu s/fr':>8s}")
    for name, r in results.items():
        print(f"{name:26s} {r['frames']:6d} {r['pa_pje_mm']:7.1f} {r['pa_pje_median_mm']:7.1f} "
              f"{r['pa_pje_p90_mm']:6.1f} {r['pje_mm']:6.0f} {r['wall_s_per_frame']:9.3f} {r['cpu_s_per_frame']:8.3f}")
        print(f"{'':26s} flags: {r['flags']}")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"frames": args.frames, "sets": args.sets, "threads": args.threads, "results": results}, fh,
                      indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
