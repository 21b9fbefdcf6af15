"""Where Stage 2's passes start: the sequence's depth rescale and the temporal outlier test.

Scaling a body about the camera centre leaves every projection unchanged (it is the null space of
E_J), and Stage 1's depth error is mostly that one scale; the raycast hits measure it
(docs/method.md). Shapes: T frames, V vertices, S shape size.
"""
from __future__ import annotations

import numpy as np
import torch

from mcd.body.base import BodyModel, BodyParams
from mcd.optim.loop import chunked_adam, constant_rate
from mcd.stages.raycast_contacts import FrameHits
from mcd.stages.stage2_config import Stage2Config

__all__ = ["sequence_depth_ratio", "rescaled_start", "temporal_outliers"]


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


def temporal_outliers(transl: np.ndarray, usable: np.ndarray, window: int, distance: float) -> np.ndarray:
    """(T,) bool: usable frames whose translation (T, 3) is farther than ``distance`` from the median of the
    usable frames within ``window`` frames on either side (frames with fewer than two such neighbours are
    kept)."""
    T = len(transl)
    out = np.zeros(T, dtype=bool)
    for t in np.flatnonzero(usable):
        near = [u for u in range(max(0, t - window), min(T, t + window + 1)) if u != t and usable[u]]
        if len(near) >= 2:
            out[t] = np.linalg.norm(transl[t] - np.median(transl[near], axis=0)) > distance
    return out
