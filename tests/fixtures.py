"""Small sequences built in the tests: a seated body over a closed box scene, seen by a camera.

Ground truth is exact by construction (the keypoints are projections of the true body).
"""
from __future__ import annotations

import numpy as np
import torch
import trimesh

from mcd.body import load_body_model
from mcd.camera import intrinsics_from_fov, project_points
from mcd.io import BodyParamsNP, CameraInfo, FrameInputs, GroundTruth, SceneMesh, Sequence
from validation.demo_body import seated_params


def box_scene(seat_height: float = 0.45) -> SceneMesh:
    """A floor slab (rigid) and a soft seat box, each closed, world frame (z up)."""
    parts = [(trimesh.creation.box((4.0, 4.0, 0.1)), (0, 0, -0.05), "floor", False),
             (trimesh.creation.box((0.6, 0.6, seat_height)), (0, 0.1, seat_height / 2), "seat", True)]
    verts, faces, labels, deform, part_ids = [], [], [], [], []
    for i, (mesh, centre, _, soft) in enumerate(parts):
        mesh = mesh.subdivide().subdivide()
        faces.append(mesh.faces + sum(len(v) for v in verts))
        verts.append(mesh.vertices + np.asarray(centre))
        labels.append(np.full(len(mesh.vertices), i, np.int32))
        deform.append(np.full(len(mesh.vertices), soft))
        part_ids.append(np.full(len(mesh.vertices), i, np.int32))
    return SceneMesh(vertices=np.concatenate(verts), faces=np.concatenate(faces).astype(np.int64),
                     labels=np.concatenate(labels), label_names=[p[2] for p in parts],
                     deformable=np.concatenate(deform), part_ids=np.concatenate(part_ids))


def look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """(4, 4) world_to_camera of an OpenCV camera at ``eye`` looking at ``target`` (z up world)."""
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, -R @ eye
    return T


def seated_sequence(T: int = 3, width: int = 320, height: int = 240, name: str = "seated") -> Sequence:
    model = load_body_model("anny", "full")
    p = seated_params(model)
    p = p.index([0] * T)
    p.pose[:, model.pose_index(["spine03"])[0], 0] = torch.linspace(0.0, 0.1, T)
    with torch.no_grad():
        z = model(p).vertices[0, :, 2]
    # Soles on the floor, buttocks on the seat: the body rests on the scene.
    sole_z = float(z[torch.as_tensor(model.part_mask("sole_left", "sole_right"))].min())
    seat_z = float(z[torch.as_tensor(model.part_mask("gluteus"))].min()) - sole_z
    p.transl[:] = torch.tensor([0.0, 0.0, -sole_z])
    with torch.no_grad():
        out = model(p)
    K = intrinsics_from_fov(width, height, 60.0)
    w2c = look_at(np.array([0.3, -2.6, 1.3]), np.array([0.0, 0.0, 0.7]))
    kp_world = out.keypoints.double().numpy()
    kp_cam = kp_world @ w2c[:3, :3].T + w2c[:3, 3]
    uv = project_points(kp_cam, K, np.zeros(5))
    frames = [FrameInputs(rgb=np.zeros((height, width, 3), np.uint8), depth=np.zeros((height, width), np.float32),
                          person_mask=np.ones((height, width), bool), occluder_mask=np.zeros((height, width), bool),
                          keypoints=np.concatenate([uv[t], np.full((25, 1), 0.9)], 1).astype(np.float32))
              for t in range(T)]
    scene = box_scene(seat_z)
    body = BodyParamsNP(model="anny", model_version=model.version, shape=p.shape.double().numpy(),
                        pose=p.pose.double().numpy(), global_orient=p.global_orient.double().numpy(),
                        transl=p.transl.double().numpy())
    gt = GroundTruth(body=body, joints=out.joints.numpy(), vertices=out.vertices.numpy(),
                     scene_vertices=np.repeat(scene.vertices[None], T, 0).astype(np.float32),
                     body_contact=np.zeros((T, model.num_vertices), bool),
                     scene_contact=np.zeros((T, len(scene.vertices)), bool),
                     contact_forces=np.zeros(T), certificates=[{} for _ in range(T)], sim_meta={})
    cam = CameraInfo(K=K, dist=np.zeros(5), world_to_camera=w2c, width=width, height=height)
    return Sequence(name=name, scene=scene, camera=cam, frames=frames, fps=5.0, gt=gt, meta={})
