"""Stage 3 seconds per frame, amortised over a sequence.

A seated body shifts its weight and leans back (``synth.motion.seated_shift``) on a seat cushion
of the default sofa scene (``synth.scenes``, soft edges 3 cm), sunk 2.5 cm into the rest cushion
(the simulation's settling, without the simulation); contacts are the body vertices within 1 cm of the
rest scene; keypoints are the body's own projections; no ray hits (E_obs off). Stage 3 runs with
its default settings on all T frames at once; ``--model elastic`` runs ``mcd_elastic``'s refinement
(``mcd.stages.stage3_elastic``) instead of ARAP.

Run: OMP_NUM_THREADS=2 .venv/bin/python benchmarks/bench_stage3.py [--frames 30] [--resolution full]
     [--model arap|elastic]
Prints the scene and body sizes, the timing breakdown and the per-frame diagnostics' means.
"""
from __future__ import annotations

import argparse
import time

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from mcd.body import BodyParams, load_body_model
from mcd.camera import project_points
from mcd.geometry import InsideIndex
from mcd.stages.raycast_contacts import world_to_camera_scene
from mcd.stages.stage3 import run_stage3
from mcd.stages.stage3_config import Stage3Config
from mcd.stages.stage3_elastic import ElasticConfig, run_stage3_elastic
from synth.motion import CLEARANCE, MotionAnchor, anchor_frame, seated_shift
from synth.scenes import SceneRecipe, Sofa, build_scene


def look_at(eye, target) -> np.ndarray:
    """(4, 4) world -> OpenCV camera transform of a camera at eye looking at target (world z up)."""
    z = np.asarray(target, float) - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    R = np.stack([x, np.cross(z, x), z])
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, -R @ eye
    return T


def seated_sequence(model, frames: int, depth: float, seed: int = 0):
    """Scene (camera frame), params (T, ...), keypoints (T, 25, 3), contact probs (T, V), K, gravity (3,)
    in the camera frame."""
    build = build_scene(SceneRecipe(Sofa()), edge_length=0.03)
    seat = build.supports["seat_0"]
    motion = seated_shift(model, MotionAnchor.from_scene(build, "seat_0"), num_frames=frames, fps=5.0, seed=seed)
    go, transl = motion.to_world(*anchor_frame(seat))
    transl[:, 2] -= depth + CLEARANCE  # the motion leaves a clearance above the rest cushion
    eye = seat.centre + np.array([0.0, 2.8, 0.7])
    w2c = look_at(eye, seat.centre + np.array([0.0, 0.15, 0.15]))
    R = w2c[:3, :3]
    dt = model.dtype
    params = BodyParams(shape=torch.tensor(motion.shape, dtype=dt).expand(frames, -1),
                        pose=torch.tensor(motion.pose, dtype=dt),
                        global_orient=torch.tensor((Rotation.from_matrix(R) * Rotation.from_rotvec(go)).as_rotvec(),
                                                   dtype=dt),
                        transl=torch.tensor(transl @ R.T + w2c[:3, 3], dtype=dt))
    scene = world_to_camera_scene(build.mesh, w2c)
    K = np.array([[1000.0, 0.0, 639.5], [0.0, 1000.0, 359.5], [0.0, 0.0, 1.0]])
    with torch.no_grad():
        out = model(params)
    uv = project_points(out.keypoints, torch.as_tensor(K, dtype=dt))
    keypoints = torch.cat([uv, torch.ones_like(uv[..., :1])], -1)
    inside = InsideIndex(scene.vertices, scene.faces, part_ids=scene.part_ids)
    probs = np.stack([(inside.signed_distance(x) < 0.01).astype(np.float64) for x in out.vertices.numpy()])
    return scene, params, keypoints, probs, K, R @ np.array([0.0, 0.0, -1.0])


def body_model_seconds(model, params, iterations: int) -> float:
    """Seconds of ``iterations`` forward+backward passes of the body model on all frames."""
    start = time.perf_counter()
    for _ in range(iterations):
        pose = params.pose.clone().requires_grad_(True)
        model(params.replace(pose=pose)).vertices.square().sum().backward()
    return time.perf_counter() - start


def non_collision(scene, scene_vertices, body_vertices) -> float:
    """Mean over frames of the fraction of body vertices (T, V, 3) outside the scenes (T, N, 3)."""
    return float(np.mean([1.0 - InsideIndex(sv, scene.faces, part_ids=scene.part_ids).contains(bv).mean()
                          for sv, bv in zip(scene_vertices, body_vertices)]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=30)
    ap.add_argument("--resolution", choices=("full", "low"), default="full")
    ap.add_argument("--depth", type=float, default=0.025, help="how far the body sits in the rest cushion (m)")
    ap.add_argument("--model", choices=("arap", "elastic"), default="arap", help="the scene deformation model")
    args = ap.parse_args()
    model = load_body_model("anny", args.resolution)
    scene, params, keypoints, probs, K, gravity = seated_sequence(model, args.frames, args.depth)
    cfg = Stage3Config()
    if args.model == "elastic":
        res = run_stage3_elastic(params, keypoints, probs, scene, K, None, model, gravity, ElasticConfig(refine=cfg))
    else:
        res = run_stage3(params, keypoints, probs, scene, K, None, model, cfg)
    d, tm = res.diagnostics, res.diagnostics.timings
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}")
    print(f"T={args.frames} V={model.num_vertices} N={len(scene.vertices)} F={len(scene.faces)} "
          f"soft N={int(scene.deformable.sum())}")
    print(f"seconds: total {tm.total:.2f}  prepare {tm.prepare:.2f}  scene updates ({args.model}) {tm.arap:.2f}  "
          f"pose {tm.pose:.2f}")
    print(f"seconds per frame (amortised): {tm.per_frame:.3f}")
    calib = body_model_seconds(model, params, cfg.iterations)
    print(f"calibration, under the same load: the body model alone ({cfg.iterations} forward+backward passes of "
          f"{args.frames} bodies) takes {calib:.2f} s of the pose time")
    print(f"movable {d.n_movable.mean():.0f}  controls per update {d.n_controls.mean(0).round(1).tolist()}  "
          f"ARAP iterations {d.arap_iterations.mean():.1f}  solver builds {d.solver_builds} reuses {d.solver_reuses}")
    print(f"max displacement {1000 * d.max_displacement.mean():.1f} mm  flipped {d.n_flipped.sum()} "
          f"({100 * d.flipped_fraction.max():.4f}% max)  deformed frames {int(res.deformed.sum())}/{args.frames}")
    with torch.no_grad():
        before = model(params).vertices.double().numpy()
        after = model(res.params).vertices.double().numpy()
    rest = np.broadcast_to(scene.vertices, res.scene_vertices.shape)
    print(f"non-collision: Stage-3 input on the rest scene {100 * non_collision(scene, rest, before):.2f}%, "
          f"output on its own deformed scene {100 * non_collision(scene, res.scene_vertices, after):.2f}%")


if __name__ == "__main__":
    main()
