"""Cost of the soft-furniture simulation against soft-part resolution and dof parametrisation.

A rigid 70 kg block (0.34 x 0.34 m, ~6 kPa) is dropped on a seat cushion of the default sofa.

1. Timing: MuJoCo steps per second with the block in contact, for each soft-part edge
   length (soft surface vertices) and dof parametrisation ("full" runs fewer steps).
2. Settling with the default options (trilinear): steps to settle, sink, vertical contact
   force / weight, penetration of the soft surface into the block, per furniture type.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_scenes.py [--quick]

Frames/s assumes a frame needs ``--steps-per-frame`` steps; it uses the process CPU time,
which stays meaningful on a machine shared with other jobs (wall-clock steps/s also shown).
"""
from __future__ import annotations

import argparse
import os
import platform
from dataclasses import replace

from synth.physics.config import MjcfOptions
from synth.physics.mjcf import indentation_probe
from synth.scenes import build_scene, default_recipe

SUPPORT = {"sofa": "seat_0", "bed": "lying", "beanbag": "seat", "stool": "seat", "slab": "seat"}


def timing(edges, dofs, options: MjcfOptions, steps: int, steps_full: int, steps_per_frame: int) -> list[dict]:
    rows = []
    for e in edges:
        build = build_scene(default_recipe("sofa", occluders=False), edge_length=e)
        n_surf = sum(len(p.vertex_index) for p in build.soft_parts)
        for dof in dofs:
            n = steps_full if dof == "full" else steps
            o = replace(options, dof=dof)
            r = indentation_probe(build, o, support="seat_0", duration=n * o.timestep, speed_tol=0.0)
            cpu_sps = r.steps / r.cpu_time
            rows.append(dict(edge=e, surface=n_surf, dof=dof, nv=r.n_dof, sps=r.steps_per_second, cpu_sps=cpu_sps,
                             fps=cpu_sps / steps_per_frame, warnings=sum(r.warnings.values())))
            print(f"edge {e:.3f} m  soft surface {n_surf:5d}  {dof:9s}  nv {r.n_dof:6d}  "
                  f"{r.steps_per_second:7.1f} steps/s wall  {cpu_sps:7.1f} steps/s cpu  "
                  f"{rows[-1]['fps']:5.2f} frames/s  warnings {rows[-1]['warnings']}", flush=True)
    return rows


def settling(types, edge: float, options: MjcfOptions) -> list[dict]:
    rows = []
    for t in types:
        build = build_scene(default_recipe(t, occluders=False), edge_length=edge)
        r = indentation_probe(build, options, support=SUPPORT[t], duration=3.0)
        rows.append(dict(type=t, surface=sum(len(p.vertex_index) for p in build.soft_parts), nv=r.n_dof,
                         steps=r.steps, settled=r.settled, sink=r.sink, ratio=r.support_force / r.weight,
                         pen=r.penetration_p99, sps=r.steps / r.cpu_time, warnings=sum(r.warnings.values())))
        print(f"{t:8s} settled={r.settled} after {r.steps} steps  sink {100 * r.sink:.2f} cm  "
              f"F/W {rows[-1]['ratio']:.3f}  penetration p99 {100 * r.penetration_p99:.2f} cm  "
              f"{r.steps / r.cpu_time:.0f} steps/s cpu", flush=True)
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="one resolution, interpolated dofs, sofa only")
    ap.add_argument("--edges", type=float, nargs="+", default=[0.07, 0.045, 0.031])
    ap.add_argument("--dofs", nargs="+", default=["trilinear", "quadratic", "full"])
    ap.add_argument("--types", nargs="+", default=["sofa", "bed", "beanbag", "stool"])
    ap.add_argument("--steps", type=int, default=200, help="timed steps, interpolated dofs")
    ap.add_argument("--steps-full", type=int, default=30, help="timed steps, full dofs")
    ap.add_argument("--steps-per-frame", type=int, default=250)
    ap.add_argument("--node-spacing", type=float, default=MjcfOptions.node_spacing)
    ap.add_argument("--timestep", type=float, default=MjcfOptions.timestep)
    args = ap.parse_args()
    if args.quick:
        args.edges, args.dofs, args.types = [0.03], ["trilinear", "quadratic"], ["sofa"]
    options = MjcfOptions(node_spacing=args.node_spacing, timestep=args.timestep)
    print(f"# {platform.machine()}, {os.cpu_count()} cpus, OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS')}, "
          f"timestep {options.timestep} s, node spacing {options.node_spacing} m, solver {options.solver}")
    rows = timing(args.edges, args.dofs, options, args.steps, args.steps_full, args.steps_per_frame)
    settled = settling(args.types, 0.03, options)

    print(f"\n| edge (m) | soft surface verts | dof | nv | steps/s (wall) | steps/s (cpu) | "
          f"frames/s @{args.steps_per_frame} steps (cpu) |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['edge']:.3f} | {r['surface']} | {r['dof']} | {r['nv']} | {r['sps']:.0f} | {r['cpu_sps']:.0f} | "
              f"{r['fps']:.2f} |")
    print("\n| type | soft surface verts | nv | settled after (steps) | sink (cm) | F/W | penetration p99 (cm) | "
          "steps/s (cpu) |")
    print("|---|---|---|---|---|---|---|---|")
    for r in settled:
        print(f"| {r['type']} | {r['surface']} | {r['nv']} | {r['steps'] if r['settled'] else 'not settled'} | "
              f"{100 * r['sink']:.2f} | {r['ratio']:.3f} | {100 * r['pen']:.2f} | {r['sps']:.0f} |")


if __name__ == "__main__":
    main()
