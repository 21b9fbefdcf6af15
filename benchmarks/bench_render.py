"""Rendering and generation speed of synth (issue 4, section 6).

Measures
* rendered frames/s of ``synth.render.Renderer.render`` (RGB + SEG + person-free SEG,
  all outputs read back) at 640x480: the default sofa scene, the full-resolution Anny
  body moving every frame (vertex buffers rewritten each frame); target >= 10;
* end-to-end generation frames/s (scene build + motion + physics + render + detections +
  write) of the ``quick`` and ``standard`` presets, over a limited number of sequences.

Usage::

    OMP_NUM_THREADS=1 python benchmarks/bench_render.py [--frames 60] [--width 640 --height 480]
        [--e2e quick standard] [--e2e-sequences 1] [--json out.json]
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time


def bench_render(frames: int, width: int, height: int, backend: str) -> dict:
    import numpy as np
    import torch

    from mcd.body import PART_NAMES, load_body_model
    from synth.config import CameraConfig, RenderConfig
    from synth.appearance import sample_appearance
    from synth.cameras import body_facing_direction, sample_camera
    from synth.render import Renderer
    from synth.scenes import build_scene, default_recipe

    rng = np.random.default_rng(0)
    build = build_scene(default_recipe("sofa"), edge_length=0.03)
    model = load_body_model("anny", resolution="full")
    params = model.default_params(frames)
    seat = build.supports["seat"].centre
    t = torch.linspace(0.0, 1.0, frames)[:, None]
    params.transl[:] = torch.as_tensor(seat + [0.0, 0.3, 0.9], dtype=params.transl.dtype) + 0.1 * t
    params.global_orient[:, 2] = 3.14159  # face the room (+y)
    with torch.no_grad():
        out = model(params)
    verts = out.vertices.double().numpy()
    scene_v = build.mesh.vertices
    cam = sample_camera(rng, verts, CameraConfig(), width, height,
                        facing=body_facing_direction(out.keypoints[0].double().numpy()))
    app = sample_appearance(rng, build.mesh.label_names, RenderConfig())
    soft = build.mesh.deformable
    with Renderer(cam, build.mesh, model.faces.numpy(), model.part_labels.numpy(), PART_NAMES, app,
                  backend=backend) as r:
        r.render(verts[0], scene_v)  # first frame uploads meshes and compiles shaders
        load = os.getloadavg()[0]
        t0, c0 = time.perf_counter(), time.process_time()
        for k in range(frames):
            # The soft parts "deform" every frame (as simulated ones do): re-shaded and re-uploaded.
            moved = scene_v.copy()
            moved[soft, 2] -= 1e-4 * (k + 1)
            r.render(verts[k], moved)
        dt, cpu = time.perf_counter() - t0, time.process_time() - c0
    return {"width": width, "height": height, "frames": frames, "backend": backend,
            "body_vertices": int(verts.shape[1]), "scene_vertices": int(len(scene_v)),
            "scene_faces": int(len(build.mesh.faces)), "soft_scene_vertices": int(soft.sum()),
            "seconds": dt, "frames_per_second": frames / dt, "cpu_ms_per_frame": 1000 * cpu / frames,
            "load_average_1min": load}


def bench_generate(preset_name: str, sequences: int) -> dict:
    from synth.generate import generate

    with tempfile.TemporaryDirectory() as tmp:
        report = generate(preset_name, tmp, progress=False, limit=sequences)
    return {"preset": preset_name, "sequences": len(report.written), "frames": report.frames,
            "seconds": report.seconds, "frames_per_second": report.frames_per_second}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=60)
    p.add_argument("--width", type=int, default=640)
    p.add_argument("--height", type=int, default=480)
    p.add_argument("--backend", default="osmesa", choices=("osmesa", "egl"))
    p.add_argument("--e2e", nargs="*", default=["quick"], help="presets for end-to-end generation timing")
    p.add_argument("--e2e-sequences", type=int, default=1, help="sequences generated per preset")
    p.add_argument("--json", type=str, default=None, help="also write the results here")
    args = p.parse_args(argv)

    results = {"machine": {"python": sys.version.split()[0], "platform": platform.platform(),
                           "cpus": os.cpu_count(), "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS")}}
    results["render"] = bench_render(args.frames, args.width, args.height, args.backend)
    r = results["render"]
    print(f"render {r['width']}x{r['height']} ({r['backend']}): {r['frames_per_second']:.1f} frames/s "
          f"over {r['frames']} frames (target >= 10); {r['cpu_ms_per_frame']:.0f} ms CPU per frame "
          f"(all threads); 1-min load average {r['load_average_1min']:.1f} on {os.cpu_count()} CPUs")
    results["generate"] = []
    for name in args.e2e:
        g = bench_generate(name, args.e2e_sequences)
        results["generate"].append(g)
        print(f"generate {name}: {g['frames_per_second']:.2f} frames/s ({g['frames']} frames, "
              f"{g['sequences']} sequences, {g['seconds']:.1f} s)")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
