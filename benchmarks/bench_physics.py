"""Cost and outcome of the MuJoCo ground-truth simulation (synth.physics.simulate).

Run: OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_physics.py [--frames 30] [--no-images]
       [--types sofa beanbag bed stool] [--edges 0.05 0.04 0.03 0.025] [--node-spacings 0.1 0.07 0.05]

1. A T-frame sit-down on the sofa at several soft-part resolutions: (a) mesh edge length
   (surface vertices, which collide and are read back), (b) node spacing of the flex's
   interpolation grid (its degrees of freedom). Reported: soft surface vertices, flex
   dofs, simulated frames/s and steps/s (simulation loop only, which includes reading the
   deformed scene and the per-frame penetration check) and the end-to-end wall time
   (posing, proxies, compilation, contact labels).
2. Per furniture type, its typical motion (sofa/stool: sit_down, bed/beanbag: lie_down):
   deepest sink, force/weight ratio and p99 penetration of the last frame, certified
   frames, frames/s; a picture of the last frame to docs/img/sim_<type>.png.
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import time
from pathlib import Path

import numpy as np

os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")

from mcd.body import load_body_model  # noqa: E402
from synth.motion import MotionAnchor, make_motion  # noqa: E402
from synth.physics.config import SimConfig  # noqa: E402
from synth.physics.simulate import simulate_sequence  # noqa: E402
from synth.scenes import FURNITURE_TYPES, Room, SceneRecipe, build_scene, default_recipe  # noqa: E402

#: An adult of about 67 kg, 1.8 m at Anny's scale.
ADULT = np.array([0.5, 0.75, 0.5, 0.5, 0.45, 0.5])
MOTION = {"sofa": ("sit_down", "seat_0"), "stool": ("sit_down", "seat"), "bed": ("lie_down", "lying"),
          "beanbag": ("lie_down", "lying")}
IMG_DIR = Path(__file__).resolve().parents[1] / "docs" / "img"


def recipe(furniture_type: str) -> SceneRecipe:
    if furniture_type == "beanbag":
        # Away from the wall: a person reclining in it must not put the head through the wall.
        room = Room(size=(5.0, 4.5), walls=("back", "left"))
        return SceneRecipe(FURNITURE_TYPES["beanbag"](), room, position=(0.0, -0.6))
    return default_recipe(furniture_type, occluders=False)


def run(furniture_type: str, frames: int, edge: float, body, seed: int = 0, node_spacing: float | None = None,
        config: SimConfig | None = None, sim_seed: int | None = None):
    """(scene build, ground truth, wall seconds) of the type's typical motion with the benchmark adult;
    ``sim_seed`` (default ``seed``) picks the proxy spheres' sampling."""
    build = build_scene(recipe(furniture_type), edge_length=edge)
    name, support = MOTION[furniture_type]
    motion = make_motion(name, body, MotionAnchor.from_scene(build, support), num_frames=frames, seed=seed, shape=ADULT)
    config = config or SimConfig()
    if node_spacing is not None:
        config = dataclasses.replace(config, mjcf=dataclasses.replace(config.mjcf, node_spacing=node_spacing))
    t0 = time.perf_counter()
    gt = simulate_sequence(build, body, motion, config, seed=seed if sim_seed is None else sim_seed, support=support,
                           on_failure="record")
    return build, gt, time.perf_counter() - t0


def _sweep_row(label: str, build, gt, frames: int, wall: float) -> str:
    m = gt.sim_meta
    ok = sum(c["passed"] for c in gt.certificates)
    return (f"{label:>7} {int(build.mesh.deformable.sum()):>11d} {m['n_dof'] - 1:>8d} {m['total_steps']:>6d} "
            f"{m['total_steps'] / frames:>11.1f} {m['steps_per_second']:>8.1f} {m['frames_per_second']:>8.2f} "
            f"{wall:>12.1f} {100 * gt.certificates[-1]['sink']:>7.2f} {ok:>5d}/{frames}")


def save_picture(build, gt, path: Path, frame: int = -1) -> int:
    """Render the deformed scene with the body; bytes written. Soft parts shade from tan to
    red with displacement (full red at half the largest displacement, at least 3 cm)."""
    import pyrender
    import trimesh
    from PIL import Image

    mesh = build.mesh
    sv = gt.scene_vertices[frame]
    disp = np.linalg.norm(sv - mesh.vertices, axis=1)
    disp = np.clip(disp / max(0.03, 0.5 * disp.max()), 0.0, 1.0)
    colour = np.tile([0.72, 0.72, 0.74, 1.0], (len(sv), 1))
    soft = mesh.deformable
    colour[soft] = np.stack([0.78 + 0.22 * disp[soft], 0.58 * (1 - disp[soft]), 0.46 * (1 - disp[soft]),
                             np.ones(soft.sum())], axis=1)
    scene = pyrender.Scene(bg_color=[1, 1, 1, 1], ambient_light=[0.35, 0.35, 0.35])
    scene.add(pyrender.Mesh.from_trimesh(trimesh.Trimesh(sv, mesh.faces, vertex_colors=colour, process=False),
                                         smooth=False))
    body = load_body_model("anny", "full")
    bm = trimesh.Trimesh(gt.vertices[frame], body.faces.numpy(), process=False)
    # A see-through body shows the dent it makes.
    skin = pyrender.MetallicRoughnessMaterial(baseColorFactor=[0.35, 0.5, 0.8, 0.45], alphaMode="BLEND",
                                              metallicFactor=0.0, roughnessFactor=0.8)
    scene.add(pyrender.Mesh.from_trimesh(bm, material=skin, smooth=True))
    s = build.supports[gt.sim_meta["support"]]
    target = s.centre + np.array([0.0, 0.0, 0.15])
    eye = target + 2.0 * s.facing + 1.3 * s.lateral + np.array([0.0, 0.0, 0.9])
    f = (target - eye) / np.linalg.norm(target - eye)
    r = np.cross(f, [0.0, 0.0, 1.0])
    r /= np.linalg.norm(r)
    pose = np.eye(4)
    pose[:3, 0], pose[:3, 1], pose[:3, 2], pose[:3, 3] = r, np.cross(r, f), -f, eye
    scene.add(pyrender.PerspectiveCamera(yfov=np.radians(40)), pose=pose)
    scene.add(pyrender.DirectionalLight(intensity=3.0), pose=pose)
    renderer = pyrender.OffscreenRenderer(640, 480)
    img, _ = renderer.render(scene)
    renderer.delete()
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.stem + ".tmp.png")
    Image.fromarray(img).save(tmp, optimize=True)
    os.replace(tmp, path)
    return path.stat().st_size


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=30)
    ap.add_argument("--edges", type=float, nargs="*", default=[0.05, 0.04, 0.03, 0.025])
    ap.add_argument("--node-spacings", type=float, nargs="*", default=[0.1, 0.07, 0.05])
    ap.add_argument("--types", nargs="*", default=["sofa", "stool", "bed", "beanbag"])
    ap.add_argument("--no-images", action="store_true")
    args = ap.parse_args()
    body = load_body_model("anny", "full")
    print(f"load average {os.getloadavg()[0]:.1f}, OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS')}")

    header = (f"{'edge m':>7} {'soft surf V':>11} {'flex dof':>8} {'steps':>6} {'steps/frame':>11} "
              f"{'steps/s':>8} {'frames/s':>8} {'end-to-end s':>12} {'sink cm':>7} {'certified':>9}")
    print(f"\n[1a] sofa sit_down, {args.frames} frames, cost vs soft-part mesh resolution (edge length)")
    print(header)
    for edge in args.edges:
        build, gt, wall = run("sofa", args.frames, edge, body)
        print(_sweep_row(f"{edge:.3f}", build, gt, args.frames, wall))
    print(f"\n[1b] sofa sit_down, {args.frames} frames, edge 0.03 m, cost vs flex dof resolution (node spacing)")
    print(header.replace(" edge m", "node  m"))
    for spacing in args.node_spacings:
        build, gt, wall = run("sofa", args.frames, 0.03, body, node_spacing=spacing)
        print(_sweep_row(f"{spacing:.3f}", build, gt, args.frames, wall))

    print(f"\n[2] per furniture type (edge 0.03 m, {args.frames} frames; figures of the last frame)")
    print(f"{'type':>8} {'motion':>9} {'soft surf V':>11} {'sink cm':>7} {'F/W':>6} {'p99 pen mm':>10} "
          f"{'certified':>9} {'frames/s':>8} {'steps/s':>8} {'image':>24}")
    for ft in args.types:
        build, gt, wall = run(ft, args.frames, 0.03, body)
        c = gt.certificates[-1]
        ok = sum(x["passed"] for x in gt.certificates)
        img = "-"
        if not args.no_images:
            path = IMG_DIR / f"sim_{ft}.png"
            size = save_picture(build, gt, path)
            img = f"{path.relative_to(IMG_DIR.parents[1])} {size // 1024}KB"
        print(f"{ft:>8} {gt.sim_meta['motion']:>9} {int(build.mesh.deformable.sum()):>11d} {100 * c['sink']:>7.2f} "
              f"{c['force_ratio']:>6.3f} {1000 * c['penetration_p99']:>10.2f} {ok:>5d}/{args.frames} "
              f"{gt.sim_meta['frames_per_second']:>8.2f} {gt.sim_meta['steps_per_second']:>8.1f} {img:>24}")


if __name__ == "__main__":
    main()
