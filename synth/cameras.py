"""Cameras of the generator: look-at extrinsics, the direction a body faces, and the sampled camera
of a sequence (pinhole, no distortion), in the conventions of docs/conventions.md."""
from __future__ import annotations

import math

import numpy as np

from mcd.camera import intrinsics_from_fov, project_points, world_to_camera_points
from mcd.io.structures import CameraInfo
from synth.config import CameraConfig

__all__ = ["body_facing_direction", "look_at_world_to_camera", "sample_camera"]


def look_at_world_to_camera(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """OpenCV extrinsic (4, 4) world -> camera of a camera at ``eye`` looking at ``target``.

    eye, target, up: (3,) world coordinates (metres). The image x axis is horizontal
    (perpendicular to ``up``) and the image y axis points down.
    """
    eye, target, up = (np.asarray(a, dtype=np.float64).reshape(3) for a in (eye, target, up))
    z = target - eye
    if np.linalg.norm(z) < 1e-9:
        raise ValueError("look_at_world_to_camera: eye and target coincide")
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-6:
        raise ValueError("look_at_world_to_camera: viewing direction is parallel to up")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, y, z])
    T[:3, 3] = -T[:3, :3] @ eye
    return T


def body_facing_direction(keypoints) -> np.ndarray:
    """(3,) unit horizontal direction a body faces, from BODY_25 3D keypoints (25, 3) world.

    The left-right axis is the mean of shoulder and hip vectors; facing = left x up
    (z up). Falls back to +x when the body's left-right axis is vertical.
    """
    k = np.asarray(keypoints, dtype=np.float64)
    if k.shape != (25, 3):
        raise ValueError(f"keypoints: expected shape (25, 3), got {k.shape}")
    # BODY_25: 2 right shoulder, 5 left shoulder, 9 right hip, 12 left hip.
    left = (k[5] - k[2]) + (k[12] - k[9])
    left[2] = 0.0
    n = np.linalg.norm(left)
    if n < 1e-6:
        return np.array([1.0, 0.0, 0.0])
    return np.cross(left / n, [0.0, 0.0, 1.0])


def sample_camera(
    rng: np.random.Generator,
    body_vertices,
    cfg: CameraConfig,
    width: int,
    height: int,
    facing=None,
) -> CameraInfo:
    """Sample a static camera looking at a body sequence.

    body_vertices: (T, V, 3) or (V, 3) world body vertices (all frames are framed).
    facing: (3,) horizontal direction the body faces; azimuths are sampled in
    ``cfg.azimuth_deg`` around it (uniform over the circle when None).
    The camera stands ``cfg.distance`` (m, to the body's bounding-box centre) away at
    world height ``cfg.height`` (floor at z = 0), with vertical field of view
    ``cfg.fov_deg``; draws repeat until at least ``cfg.min_in_view`` of the vertices
    of every frame project into the image. Returns a pinhole CameraInfo (dist = 0).
    """
    v = np.asarray(body_vertices, dtype=np.float64)
    if v.ndim == 2:
        v = v[None]
    if v.ndim != 3 or v.shape[-1] != 3 or v.shape[1] == 0:
        raise ValueError(f"body_vertices: expected shape (T, V, 3) or (V, 3), got {np.shape(body_vertices)}")
    lo, hi = v.reshape(-1, 3).min(0), v.reshape(-1, 3).max(0)
    target = 0.5 * (lo + hi)
    base = 0.0
    if facing is not None:
        f = np.asarray(facing, dtype=np.float64).reshape(3)
        base = math.atan2(f[1], f[0])
    best, best_score = None, -1.0
    for _ in range(cfg.max_tries):
        if facing is None:
            az = rng.uniform(-math.pi, math.pi)
        else:
            az = base + math.radians(rng.uniform(*cfg.azimuth_deg))
        dist = rng.uniform(*cfg.distance)
        cam_z = rng.uniform(*cfg.height)
        dz = cam_z - target[2]
        horiz = math.sqrt(max(dist * dist - dz * dz, 0.25))
        eye = target + np.array([horiz * math.cos(az), horiz * math.sin(az), 0.0])
        eye[2] = cam_z
        K = intrinsics_from_fov(width, height, rng.uniform(*cfg.fov_deg), axis="vertical")
        T = look_at_world_to_camera(eye, target)
        cam = world_to_camera_points(v, T)
        uv = project_points(cam, K)
        inside = (cam[..., 2] > 0.1) & (uv[..., 0] >= -0.5) & (uv[..., 0] <= width - 0.5) \
            & (uv[..., 1] >= -0.5) & (uv[..., 1] <= height - 0.5)
        score = float(inside.mean(axis=1).min())
        if score > best_score:
            best, best_score = (K, T), score
        if score >= cfg.min_in_view:
            break
    if best_score < cfg.min_in_view:
        raise ValueError(
            f"sample_camera: no camera in {cfg.max_tries} draws keeps {cfg.min_in_view:.0%} of the body "
            f"in view (best {best_score:.1%}); widen camera.distance or camera.fov_deg"
        )
    K, T = best
    return CameraInfo(K=K, dist=np.zeros(5), world_to_camera=T, width=int(width), height=int(height))
