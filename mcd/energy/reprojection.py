"""E_J: the confidence-weighted robust reprojection term of every fitting stage.

Shapes: B batch, K keypoints.
"""
from __future__ import annotations

import torch

from mcd.camera import project_points
from mcd.energy.robust import geman_mcclure


def reprojection_term(
    points_cam: torch.Tensor,
    keypoints: torch.Tensor,
    K: torch.Tensor,
    dist: torch.Tensor | None,
    rho: float = 100.0,
    keypoint_weights: torch.Tensor | None = None,
) -> torch.Tensor:
    """Confidence-weighted robust reprojection energy E_J per batch element.

    points_cam: (B, K, 3) model keypoints in the OpenCV camera frame (m).
    keypoints: (B, K, 3) detections (u, v, confidence) in pixels; confidence 0 = missing.
    K: (3, 3) intrinsics; dist: (5,) k1, k2, p1, p2, k3 or None.
    rho: Geman-McClure scale (px). keypoint_weights: optional (K,) per-keypoint weights.
    Returns (B,) sum over keypoints of conf * weight * GM(|pi(X) - x|^2), in px^2.
    """
    if points_cam.ndim != 3 or points_cam.shape[-1] != 3:
        raise ValueError(f"points_cam: expected shape (B, K, 3), got {tuple(points_cam.shape)}")
    if keypoints.shape != points_cam.shape:
        raise ValueError(
            f"keypoints: expected shape {tuple(points_cam.shape)} (B, K, 3) like points_cam, "
            f"got {tuple(keypoints.shape)}"
        )
    uv = project_points(points_cam, K, dist)
    sq = (uv - keypoints[..., :2]).square().sum(-1)
    weight = keypoints[..., 2]
    if keypoint_weights is not None:
        if keypoint_weights.shape != (points_cam.shape[1],):
            raise ValueError(
                f"keypoint_weights: expected shape ({points_cam.shape[1]},), got {tuple(keypoint_weights.shape)}"
            )
        weight = weight * keypoint_weights
    return (weight * geman_mcclure(sq, rho)).sum(-1)
