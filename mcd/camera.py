"""Pinhole camera with OpenCV distortion (k1, k2, p1, p2, k3).

Conventions (docs/conventions.md, Frames): the camera frame is OpenCV's (x right, y down,
z forward); pixel (u, v) has u along the image width, and pixel centres sit at
integer coordinates. The OpenGL camera used by pyrender (y up, z backward, pixel
centres at half-integers) is reached only through
:func:`opencv_to_opengl_camera_pose` and :func:`opencv_to_pyrender_intrinsics`.

The functions accept torch tensors (differentiable, any float dtype and device)
or NumPy arrays (returned as NumPy, computed in float64). Mixed inputs follow the
first torch tensor's dtype and device.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from mcd.tolerances import MIN_PROJECT_DEPTH, UNDISTORT_TOL_PX

__all__ = [
    "PyrenderIntrinsics",
    "distort_normalized",
    "project_points",
    "world_to_camera_points",
    "undistort_pixels",
    "pixels_to_rays",
    "opencv_to_opengl_camera_pose",
    "opencv_to_pyrender_intrinsics",
    "intrinsics_from_fov",
]

# OpenCV camera axes (y down, z forward) to OpenGL camera axes (y up, z backward).
_CV_TO_GL = np.diag([1.0, -1.0, -1.0, 1.0])


# ----------------------------------------------------------------------------- input handling
def _to_tensors(**arrays: Any) -> tuple[dict[str, torch.Tensor], bool]:
    """Convert named inputs (None skipped) to tensors of one float dtype and device.

    The first floating torch tensor sets dtype and device; with none, float64 on CPU.
    Also returns whether no input was a tensor (the caller then returns NumPy).
    """
    tensors = [a for a in arrays.values() if isinstance(a, torch.Tensor)]
    ref = next((a for a in tensors if torch.is_floating_point(a)), None)
    dtype = ref.dtype if ref is not None else torch.float64
    device = ref.device if ref is not None else (tensors[0].device if tensors else None)
    out: dict[str, torch.Tensor] = {}
    for name, a in arrays.items():
        if a is None:
            continue
        if not isinstance(a, torch.Tensor):
            if not isinstance(a, (np.ndarray, list, tuple, float, int)):
                raise TypeError(f"{name}: expected a torch.Tensor or numpy.ndarray, got {type(a).__name__}")
            a = np.asarray(a)
            if not np.issubdtype(a.dtype, np.number):
                raise TypeError(f"{name}: expected a numeric array, got dtype {a.dtype}")
            a = torch.as_tensor(np.ascontiguousarray(a))
        out[name] = a.to(device=device, dtype=dtype)
    return out, not tensors


def _finish(x: torch.Tensor, as_numpy: bool) -> torch.Tensor | np.ndarray:
    return x.detach().cpu().numpy() if as_numpy else x


def _check_last_dim(x: torch.Tensor, name: str, n: int, shape_doc: str) -> None:
    if x.ndim < 1 or x.shape[-1] != n:
        raise ValueError(f"{name}: expected shape {shape_doc}, got {tuple(x.shape)}")


def _check_K(K: torch.Tensor) -> None:
    if K.shape != (3, 3):
        raise ValueError(f"K: expected shape (3, 3), got {tuple(K.shape)}")


def _check_dist(dist: torch.Tensor) -> None:
    if dist.shape != (5,):
        raise ValueError(f"dist: expected shape (5,) = (k1, k2, p1, p2, k3), got {tuple(dist.shape)}")


def _check_pose(T: torch.Tensor, name: str) -> None:
    if T.shape != (4, 4):
        raise ValueError(f"{name}: expected shape (4, 4), got {tuple(T.shape)}")


# ----------------------------------------------------------------------------- camera model
def _distort(xy: torch.Tensor, dist: torch.Tensor) -> torch.Tensor:
    k1, k2, p1, p2, k3 = dist.unbind(-1)
    x, y = xy[..., 0], xy[..., 1]
    r2 = x * x + y * y
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
    yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
    return torch.stack([xd, yd], dim=-1)


def _normalized_to_pixels(xy: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    u = K[0, 0] * xy[..., 0] + K[0, 1] * xy[..., 1] + K[0, 2]
    v = K[1, 1] * xy[..., 1] + K[1, 2]
    return torch.stack([u, v], dim=-1)


def _pixels_to_normalized(uv: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    y = (uv[..., 1] - K[1, 2]) / K[1, 1]
    x = (uv[..., 0] - K[0, 2] - K[0, 1] * y) / K[0, 0]
    return torch.stack([x, y], dim=-1)


def distort_normalized(xy, dist):
    """Apply OpenCV lens distortion to normalised image coordinates.

    xy: (..., 2) undistorted normalised coordinates (x/z, y/z).
    dist: (5,) k1, k2, p1, p2, k3.
    Returns (..., 2) distorted normalised coordinates.
    """
    t, as_np = _to_tensors(xy=xy, dist=dist)
    _check_last_dim(t["xy"], "xy", 2, "(..., 2)")
    _check_dist(t["dist"])
    return _finish(_distort(t["xy"], t["dist"]), as_np)


def project_points(points_cam, K, dist=None):
    """Project camera-frame points to distorted pixel coordinates (as cv2.projectPoints).

    points_cam: (..., 3) points in the OpenCV camera frame, metres.
    K: (3, 3) intrinsics. dist: (5,) k1, k2, p1, p2, k3, or None for no distortion.
    Returns (..., 2) pixels (u, v).

    Depths below ``MIN_PROJECT_DEPTH`` are clamped to it, so points at or behind
    the camera land far outside the image instead of giving inf/NaN or a mirrored
    image position.
    """
    t, as_np = _to_tensors(points_cam=points_cam, K=K, dist=dist)
    p = t["points_cam"]
    _check_last_dim(p, "points_cam", 3, "(..., 3)")
    _check_K(t["K"])
    z = p[..., 2:3].clamp(min=MIN_PROJECT_DEPTH)
    xy = p[..., :2] / z
    if "dist" in t:
        _check_dist(t["dist"])
        xy = _distort(xy, t["dist"])
    return _finish(_normalized_to_pixels(xy, t["K"]), as_np)


def world_to_camera_points(points_world, world_to_camera):
    """Transform world-frame points into the camera frame.

    points_world: (..., 3) metres, world frame (z up).
    world_to_camera: (4, 4) rigid transform to the OpenCV camera frame.
    Returns (..., 3) camera-frame points.
    """
    t, as_np = _to_tensors(points_world=points_world, world_to_camera=world_to_camera)
    p, T = t["points_world"], t["world_to_camera"]
    _check_last_dim(p, "points_world", 3, "(..., 3)")
    _check_pose(T, "world_to_camera")
    return _finish(p @ T[:3, :3].T + T[:3, 3], as_np)


def undistort_pixels(uv, K, dist=None, max_iterations: int = 100):
    """Remove lens distortion from pixels (as cv2.undistortPoints, iterated to convergence).

    uv: (..., 2) distorted pixels. K: (3, 3). dist: (5,) or None.
    Returns (..., 2) undistorted normalised coordinates (x/z, y/z).

    Uses OpenCV's fixed-point iteration, computed in float64 and unrolled, so it
    is differentiable. Raises ValueError when the iteration does not reach
    ``UNDISTORT_TOL_PX`` reprojection error (strong distortion far outside the
    image, where the model is not invertible).
    """
    if max_iterations < 1:
        raise ValueError(f"max_iterations: expected >= 1, got {max_iterations}")
    t, as_np = _to_tensors(uv=uv, K=K, dist=dist)
    uv_t = t["uv"]
    _check_last_dim(uv_t, "uv", 2, "(..., 2)")
    _check_K(t["K"])
    if not torch.isfinite(uv_t).all():
        raise ValueError("uv: contains non-finite pixel coordinates")
    uv64, K64 = uv_t.double(), t["K"].double()
    xy0 = _pixels_to_normalized(uv64, K64)
    if "dist" not in t:
        return _finish(xy0.to(uv_t.dtype), as_np)
    _check_dist(t["dist"])
    d64 = t["dist"].double()
    k1, k2, p1, p2, k3 = d64.unbind(-1)
    xy = xy0
    for _ in range(max_iterations):
        x, y = xy[..., 0], xy[..., 1]
        r2 = x * x + y * y
        icdist = 1.0 / (1.0 + r2 * (k1 + r2 * (k2 + r2 * k3)))
        dx = 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
        dy = p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
        xy = torch.stack([(xy0[..., 0] - dx) * icdist, (xy0[..., 1] - dy) * icdist], dim=-1)
        with torch.no_grad():
            err = (_normalized_to_pixels(_distort(xy, d64), K64) - uv64).norm(dim=-1)
            worst = float(err.max()) if err.numel() else 0.0
        if worst < UNDISTORT_TOL_PX:
            break
    if not math.isfinite(worst) or worst >= UNDISTORT_TOL_PX:
        n_bad = int((~(err < UNDISTORT_TOL_PX)).sum())
        raise ValueError(
            f"undistort_pixels: {n_bad} of {err.numel()} points did not converge within "
            f"{max_iterations} iterations (worst reprojection error {worst:.3g} px); "
            "the distortion model is not invertible there"
        )
    return _finish(xy.to(uv_t.dtype), as_np)


def pixels_to_rays(uv, K, dist=None):
    """Unit viewing-ray directions through pixels, in the OpenCV camera frame.

    uv: (..., 2) distorted pixels. K: (3, 3). dist: (5,) or None.
    Returns (..., 3) unit vectors with positive z; rays start at the camera centre.
    """
    xy = undistort_pixels(uv, K, dist)
    if isinstance(xy, np.ndarray):
        d = np.concatenate([xy, np.ones_like(xy[..., :1])], axis=-1)
        return d / np.linalg.norm(d, axis=-1, keepdims=True)
    d = torch.cat([xy, torch.ones_like(xy[..., :1])], dim=-1)
    return d / d.norm(dim=-1, keepdim=True)


# ----------------------------------------------------------------------------- conversions
def opencv_to_opengl_camera_pose(world_to_camera) -> np.ndarray:
    """Camera pose for pyrender (OpenGL camera: y up, z backward) from an OpenCV extrinsic.

    world_to_camera: (4, 4) rigid transform world -> OpenCV camera frame.
    Returns (4, 4) float64 camera_to_world pose of the OpenGL camera (pyrender node pose).
    This is the only place in the package where the two camera conventions meet.
    """
    T = np.asarray(world_to_camera.detach().cpu() if isinstance(world_to_camera, torch.Tensor)
                   else world_to_camera, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"world_to_camera: expected shape (4, 4), got {T.shape}")
    R, t = T[:3, :3], T[:3, 3]
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) <= 0:
        raise ValueError("world_to_camera: rotation block is not a proper rotation matrix")
    cam_to_world = np.eye(4)
    cam_to_world[:3, :3] = R.T
    cam_to_world[:3, 3] = -R.T @ t
    return cam_to_world @ _CV_TO_GL


@dataclass(frozen=True)
class PyrenderIntrinsics:
    """Arguments of ``pyrender.IntrinsicsCamera`` (pixels; pixel centres at half-integers)."""

    fx: float
    fy: float
    cx: float
    cy: float


def opencv_to_pyrender_intrinsics(K) -> PyrenderIntrinsics:
    """pyrender intrinsics that render the pixel grid an OpenCV K describes.

    K: (3, 3) OpenCV intrinsics (pixel centres at integers, zero skew).
    OpenGL rasterises pixel centres at half-integers, hence the +0.5 on the
    principal point; without it renders are off by half a pixel.
    """
    K = np.asarray(K.detach().cpu() if isinstance(K, torch.Tensor) else K, dtype=np.float64)
    if K.shape != (3, 3):
        raise ValueError(f"K: expected shape (3, 3), got {K.shape}")
    if abs(K[0, 1]) > 1e-12:
        raise ValueError(f"K: pyrender has no skew parameter, got K[0, 1] = {K[0, 1]}")
    return PyrenderIntrinsics(fx=float(K[0, 0]), fy=float(K[1, 1]),
                              cx=float(K[0, 2]) + 0.5, cy=float(K[1, 2]) + 0.5)


def intrinsics_from_fov(width: int, height: int, fov_deg: float, axis: str = "vertical") -> np.ndarray:
    """Square-pixel K (3, 3) with the principal point at the image centre.

    fov_deg: full field of view in degrees along ``axis`` ("vertical", like
    pyrender's yfov, or "horizontal"). The centre is ((width-1)/2, (height-1)/2)
    because OpenCV puts pixel centres at integer coordinates.
    """
    if width <= 0 or height <= 0:
        raise ValueError(f"width, height: expected positive, got {width}, {height}")
    if not 0.0 < fov_deg < 180.0:
        raise ValueError(f"fov_deg: expected in (0, 180), got {fov_deg}")
    if axis not in ("vertical", "horizontal"):
        raise ValueError(f"axis: expected 'vertical' or 'horizontal', got {axis!r}")
    extent = height if axis == "vertical" else width
    f = 0.5 * extent / math.tan(0.5 * math.radians(fov_deg))
    return np.array([[f, 0.0, (width - 1) / 2.0], [0.0, f, (height - 1) / 2.0], [0.0, 0.0, 1.0]])

