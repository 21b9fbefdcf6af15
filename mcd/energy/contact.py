"""E_obs, E_un and Stage 3's E_pen: robust scene-contact terms averaged per frame (pure functions).

Each term is, per frame, the mean over its rows (a body vertex and its scene target) of the
unscaled Geman-McClure penalty of the residual, so a frame's weight does not depend on the body
mesh's resolution or on how many contacts it has. Shapes: M rows of a sequence chunk, B frames.
"""
from __future__ import annotations

import torch

from mcd.energy.robust import geman_mcclure_unscaled

__all__ = ["per_frame_mean", "contact_term"]


def per_frame_mean(values: torch.Tensor, frame: torch.Tensor, n_frames: int) -> torch.Tensor:
    """(B,) mean of the (M,) values per frame, B = n_frames; 0 for a frame without rows.

    frame: (M,) long, the frame in [0, B) of each row.
    """
    if values.ndim != 1 or frame.shape != values.shape:
        raise ValueError(f"values, frame: expected (M,) and (M,), got {tuple(values.shape)} and {tuple(frame.shape)}")
    total = values.new_zeros(n_frames).index_add(0, frame, values)
    counts = values.new_zeros(n_frames).index_add(0, frame, torch.ones_like(values))
    return total / counts.clamp(min=1)


def contact_term(vertices: torch.Tensor, targets: torch.Tensor, frame: torch.Tensor, n_frames: int, rho: float,
                 normals: torch.Tensor | None = None) -> torch.Tensor:
    """(B,) per-frame mean of GM(r^2; rho) over M rows, in [0, 1).

    vertices: (M, 3) body points (differentiable); targets: (M, 3) their scene points; frame: (M,)
    long in [0, B), B = n_frames; rho: GM scale (m). normals: None for the point-to-point residual
    r = |v - s|, or (M, 3) unit scene normals at the targets for the point-to-plane residual
    r = (v - s) . n: the first-order distance to the surface, which stays right while the body
    slides along it between two nearest-point queries.
    """
    if vertices.ndim != 2 or vertices.shape[-1] != 3 or targets.shape != vertices.shape:
        raise ValueError(f"vertices, targets: expected (M, 3) each, got {tuple(vertices.shape)} and "
                         f"{tuple(targets.shape)}")
    if normals is not None and normals.shape != vertices.shape:
        raise ValueError(f"normals: expected shape {tuple(vertices.shape)} (M, 3), got {tuple(normals.shape)}")
    d = vertices - targets
    sq = d.square().sum(-1) if normals is None else (d * normals).sum(-1).square()
    return per_frame_mean(geman_mcclure_unscaled(sq, rho), frame, n_frames)
