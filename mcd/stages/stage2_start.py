"""Where Stage 2's passes start: the sequence's depth rescale and the temporal outlier test.

Scaling a body about the camera centre leaves every projection unchanged (it is the null space of
E_J), and Stage 1's depth error is mostly that one scale; the raycast hits measure it
(docs/method.md). Shapes: T frames, V vertices, S shape size.
"""
from __future__ import annotations

import numpy as np
import roma
import torch

from mcd.body.base import BodyModel, BodyParams
from mcd.energy.reprojection import reprojection_term
from mcd.optim.lbfgs import batched_lbfgs, revert_nonfinite_rows
from mcd.stages.inputs import confident_keypoints
from mcd.stages.hypotheses import ray_depth_to_transl, transl_to_ray_depth
from mcd.optim.loop import chunked_adam, constant_rate
from mcd.stages.raycast_contacts import FrameHits
from mcd.stages.stage2_config import Stage2Config

__all__ = ["realigned_start", "stage2_realigned", "sequence_depth_ratio", "rescaled_start", "temporal_outliers",
           "interpolated_offsets"]


def realigned_start(model: BodyModel, params: BodyParams, keypoints: torch.Tensor, K: torch.Tensor,
                    dist: torch.Tensor | None, iterations: int, rho_px: float, min_gain: float) -> BodyParams:
    """Bodies (T frames) turned about their root joint and moved so that their keypoints fit the
    detections (T, 25, 3) best, pose and shape held: E_J over the 6 rigid dofs of each frame (the root
    as image position and log depth, :func:`~mcd.stages.hypotheses.transl_to_ray_depth`), one L-BFGS
    each. A frame is moved only where that lowers its E_J below ``min_gain`` times the start's.

    The raycast takes its contact vertices and rays from these bodies, so a start turned or moved
    away from the image (a wrong Stage 1, or ``init_perturbation``) would register the wrong vertices
    against the wrong surfaces. Stage 1's own bodies are near this energy's minimum and stay: moved
    anyway, for a few per cent less E_J on Stage 2's confident keypoints, and with their depth, they
    lost Stage 1's depth anchor (``quick``: PJE of ``mcd_full`` 97 -> 121 mm). A moved frame gets the
    depth its image size says at its pose; the hits then correct it.
    """
    with torch.no_grad():
        out = model(params)
        kp3, root = out.keypoints, out.joints[:, 0]
    u0 = transl_to_ray_depth(root)

    def keypoints_of(x: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
        R = roma.rotvec_to_rotmat(x[:, :3])
        new_root = ray_depth_to_transl(u0[rows] + x[:, 3:])
        return torch.einsum("nij,nkj->nki", R, kp3[rows] - root[rows, None]) + new_root[:, None]

    x0 = torch.zeros(params.batch_size, 6, dtype=kp3.dtype)
    fit = batched_lbfgs(lambda x, rows: reprojection_term(keypoints_of(x, rows), keypoints[rows], K, dist, rho=rho_px),
                        x0, iterations, history=10)
    x, _ = revert_nonfinite_rows(x0, fit.x)
    with torch.no_grad():
        e0 = reprojection_term(kp3, keypoints, K, dist, rho=rho_px)
    moved = (fit.energy < min_gain * e0)[:, None]  # (T, 1)
    x = x.detach()
    orient = roma.rotmat_to_rotvec(roma.rotvec_to_rotmat(x[:, :3]) @ roma.rotvec_to_rotmat(params.global_orient))
    transl = params.transl + ray_depth_to_transl(u0 + x[:, 3:]) - root
    return params.replace(global_orient=torch.where(moved, orient, params.global_orient),
                          transl=torch.where(moved, transl, params.transl))


def stage2_realigned(body_model: BodyModel, params: BodyParams, keypoints: torch.Tensor, K: torch.Tensor,
                     dist: torch.Tensor | None, cfg: Stage2Config) -> BodyParams:
    """:func:`realigned_start` with Stage 2's settings: its fit model, its confident keypoints of the
    (T, 25, 3) detections, ``realign_iterations`` and ``realign_min_gain``; ``params`` as they are when
    ``realign_iterations`` is 0."""
    if not cfg.realign_iterations:
        return params
    kp = confident_keypoints(keypoints, cfg.energy.keypoint_min_confidence)
    return realigned_start(body_model.fitting_model(cfg.fit_resolution), params, kp, K, dist,
                           cfg.realign_iterations, cfg.energy.rho_px, cfg.realign_min_gain)


def sequence_depth_ratio(hits: list[FrameHits]) -> float | None:
    """The sequence's depth correction: median over usable frames of their hits' median depth ratio
    (hit distance / Stage-1 vertex distance; rays through body gaps excluded), None without any."""
    ratios = [float(np.median(h.depth_ratio[~h.through_gap])) for h in hits
              if h.usable and (~h.through_gap).any()]
    return float(np.median(ratios)) if ratios else None


def rescaled_start(model: BodyModel, params: BodyParams, ratio: float, cfg: Stage2Config) -> BodyParams | None:
    """Bodies of one shared shape closest to ``params`` (T, ...) scaled by ``ratio`` about the camera centre,
    or None when no shape of the model reaches that size (within ``cfg.rescale_tolerance``).

    Pose and orientation are kept; the shape is fitted on the centred vertices of ``cfg.rescale_frames``
    evenly spaced frames, then each frame's translation matches the scaled centroid.
    """
    T = params.batch_size
    frames = np.unique(np.linspace(0, T - 1, min(T, cfg.rescale_frames)).round().astype(np.int64))
    sub = params.index(torch.as_tensor(frames))
    with torch.no_grad():
        target = ratio * model(sub).vertices
    target = target - target.mean(1, keepdim=True)
    shape = params.shape[0].clone().requires_grad_(True)
    lo, hi = model.shape_bounds

    def loss(a: int, b: int, it: int) -> torch.Tensor:
        v = model(sub.replace(shape=shape.expand(len(frames), -1))).vertices
        return (v - v.mean(1, keepdim=True) - target).square().sum(-1).mean()

    def clamp(it: int) -> None:
        with torch.no_grad():
            shape.clamp_(lo, hi)

    chunked_adam([{"params": [shape], "lr": cfg.rescale_lr}], cfg.rescale_iterations, constant_rate, 1, 1, loss,
                 after_step=clamp, what="Stage 2 rescale")
    with torch.no_grad():
        v = model(sub.replace(shape=shape.expand(len(frames), -1))).vertices
        reached = float((v - v.mean(1, keepdim=True)).norm(dim=-1).mean() / target.norm(dim=-1).mean()) * ratio
    if abs(reached / ratio - 1.0) > cfg.rescale_tolerance:
        return None
    shape = shape.detach().expand(T, -1).clone()
    with torch.no_grad():
        centroid_old = torch.cat([model(params.index(slice(a, a + cfg.chunk_frames))).vertices.mean(1)
                                  for a in range(0, T, cfg.chunk_frames)])
        moved = params.replace(shape=shape)
        centroid_new = torch.cat([model(moved.index(slice(a, a + cfg.chunk_frames))).vertices.mean(1)
                                  for a in range(0, T, cfg.chunk_frames)])
    return moved.replace(transl=params.transl + ratio * centroid_old - centroid_new)


def temporal_outliers(transl: np.ndarray, usable: np.ndarray, window: int, distance: float,
                      scatter: float = 0.0) -> np.ndarray:
    """(T,) bool: usable frames whose translation (T, 3) is farther from the median of the usable frames
    within ``window`` frames on either side than ``distance``, and than ``scatter`` times the median of
    that distance over the sequence's judged frames (frames with fewer than two such neighbours are kept).

    The scatter bound keeps a sequence whose every start is equally uncertain (noisy detections: hits
    that agree to 10 % of a 3.5 m depth) from losing all its frames; an isolated jump stands out of it.
    """
    T = len(transl)
    gap = np.full(T, np.nan)
    for t in np.flatnonzero(usable):
        near = [u for u in range(max(0, t - window), min(T, t + window + 1)) if u != t and usable[u]]
        if len(near) >= 2:
            gap[t] = np.linalg.norm(transl[t] - np.median(transl[near], axis=0))
    judged = np.isfinite(gap)
    if not judged.any():
        return np.zeros(T, dtype=bool)
    bound = max(distance, scatter * float(np.median(gap[judged])))
    return judged & (np.nan_to_num(gap) > bound)


def interpolated_offsets(offset: np.ndarray, known: np.ndarray) -> np.ndarray:
    """(T, 3) offsets: ``offset`` where ``known`` (T,) is True, linearly interpolated in the frame index
    elsewhere (held constant beyond the first and last known frame); unchanged when none is known."""
    if not known.any() or known.all():
        return offset.copy()
    t, k = np.arange(len(offset)), np.flatnonzero(known)
    return np.stack([np.interp(t, k, offset[k, d]) for d in range(offset.shape[1])], 1)
