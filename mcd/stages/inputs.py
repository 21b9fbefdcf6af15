"""Input checks shared by the sequence fits (Stages 2 and 3, the PROX/POSA baselines).

Shapes: T frames.
"""
from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np
import torch

from mcd.body.base import BodyModel, BodyParams
from mcd.io.structures import SceneMesh
from mcd.tolerances import SCENE_EXTENT_RANGE_M

__all__ = ["SequenceInputs", "as_tensor", "check_contact_probs", "check_model_and_params", "check_sequence_inputs",
           "confident_keypoints"]

def as_tensor(x, name: str, dtype=None) -> torch.Tensor:
    """A detached tensor of ``x`` (torch.Tensor or numpy.ndarray), converted to ``dtype`` when given."""
    if isinstance(x, torch.Tensor):
        return x.detach().to(dtype) if dtype is not None else x.detach()
    if isinstance(x, np.ndarray):
        return torch.as_tensor(x, dtype=dtype)
    raise TypeError(f"{name}: expected a torch.Tensor or numpy.ndarray, got {type(x).__name__}")


@dataclass
class SequenceInputs:
    """Checked inputs of a sequence fit, in the body model's dtype.

    params: BodyParams (T, ...), detached; keypoints: (T, 25, 3); K: (3, 3); dist: (5,) or None.
    """

    params: BodyParams
    keypoints: torch.Tensor
    K: torch.Tensor
    dist: torch.Tensor | None


def check_model_and_params(body_model, params, params_name: str = "stage1_params") -> None:
    """TypeError unless ``body_model`` is a BodyModel and ``params`` (named ``params_name``) BodyParams."""
    if not isinstance(body_model, BodyModel):
        raise TypeError(f"body_model: expected a BodyModel, got {type(body_model).__name__}")
    if not isinstance(params, BodyParams):
        raise TypeError(f"{params_name}: expected BodyParams, got {type(params).__name__}")


def check_scene_scale(scene: SceneMesh, where: str) -> None:
    """Raise ValueError unless the scene (``where`` names it) measures like a scene in metres."""
    v = np.asarray(scene.vertices, dtype=np.float64)
    if not np.isfinite(v).all():
        raise ValueError(f"{where}: scene vertices contain non-finite values")
    extent = float(np.max(v.max(axis=0) - v.min(axis=0))) if len(v) else 0.0
    lo, hi = SCENE_EXTENT_RANGE_M
    if not lo <= extent <= hi:
        hint = (" (a scene in millimetres measures thousands: scale its vertices by 0.001)" if extent > hi
                else " (is it in kilometres, or a single small object?)")
        raise ValueError(f"{where}: scene extent {extent:.4g} along its largest axis; expected metres, "
                         f"{lo}-{hi}{hint}")


def check_sequence_inputs(stage1_params, keypoints, scene_cam, K, dist, body_model,
                          params_name: str = "stage1_params") -> SequenceInputs:
    """Types, shapes and finiteness of the inputs every sequence fit takes.

    stage1_params: BodyParams (T, ...), T >= 1, the start (named ``params_name`` in errors);
    keypoints: (T, 25, 3) BODY_25 (u, v, confidence); scene_cam: a SceneMesh; K: (3, 3); dist: (5,)
    or None; body_model: a BodyModel.
    """
    check_model_and_params(body_model, stage1_params, params_name)
    if not isinstance(scene_cam, SceneMesh):
        raise TypeError(f"scene_cam: expected a SceneMesh (camera frame), got {type(scene_cam).__name__}")
    T = stage1_params.batch_size
    if T < 1:
        raise ValueError(f"{params_name}: expected at least one frame, got 0")
    dt = body_model.dtype
    params = stage1_params.detach().to(dtype=dt)
    for f in fields(BodyParams):
        if not torch.isfinite(getattr(params, f.name)).all():
            raise ValueError(f"{params_name}.{f.name}: contains non-finite values")
    kp = as_tensor(keypoints, "keypoints", dt)
    if kp.shape != (T, 25, 3):
        raise ValueError(f"keypoints: expected shape ({T}, 25, 3) (T, 25, 3) BODY_25, got {tuple(kp.shape)}")
    K_t = as_tensor(K, "K", dt)
    if K_t.shape != (3, 3):
        raise ValueError(f"K: expected shape (3, 3), got {tuple(K_t.shape)}")
    dist_t = None if dist is None else as_tensor(dist, "dist", dt).reshape(-1)
    if dist_t is not None and dist_t.shape != (5,):
        raise ValueError(f"dist: expected shape (5,) = (k1, k2, p1, p2, k3), got {tuple(dist_t.shape)}")
    for name, x in (("keypoints", kp), ("K", K_t), ("dist", dist_t)):
        if x is not None and not torch.isfinite(x).all():
            raise ValueError(f"{name}: contains non-finite values")
    return SequenceInputs(params=params, keypoints=kp, K=K_t, dist=dist_t)


def check_contact_probs(contact_probs, n_frames: int, n_vertices: int) -> np.ndarray:
    """(T, V) float64 contact probabilities, checked for shape and finiteness."""
    probs = as_tensor(contact_probs, "contact_probs", torch.float64).cpu().numpy()
    if probs.shape != (n_frames, n_vertices):
        raise ValueError(f"contact_probs: expected shape ({n_frames}, {n_vertices}) (T, V), got {probs.shape}")
    if not np.isfinite(probs).all():
        raise ValueError("contact_probs: contains non-finite values")
    return probs


def confident_keypoints(keypoints: torch.Tensor, min_confidence: float) -> torch.Tensor:
    """A copy of (T, 25, 3) keypoints with the confidence of those at or below ``min_confidence`` set to 0
    (a reprojection term then ignores them)."""
    kp = keypoints.clone()
    kp[..., 2] = torch.where(kp[..., 2] > min_confidence, kp[..., 2], torch.zeros_like(kp[..., 2]))
    return kp
