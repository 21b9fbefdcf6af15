"""Similarity Procrustes (Umeyama 1991): the scale, rotation and translation that best
map one point set onto another in the least-squares sense, solved by
``roma.rigid_points_registration``. Batched; torch (differentiable) or NumPy.
P points per set.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import roma
import torch

from mcd.tolerances import EPS_LENGTH

__all__ = ["ProcrustesResult", "similarity_procrustes"]


@dataclass
class ProcrustesResult:
    """aligned: (..., P, 3) = scale * source @ R^T + t; scale: (...,); R: (..., 3, 3)
    proper rotation; t: (..., 3). Same array type as the inputs."""

    aligned: torch.Tensor | np.ndarray
    scale: torch.Tensor | np.ndarray
    R: torch.Tensor | np.ndarray
    t: torch.Tensor | np.ndarray


def similarity_procrustes(source, target, with_scale: bool = True) -> ProcrustesResult:
    """Align source onto target. source, target: (..., P, 3) with P >= 3 corresponding points.

    Reflections are excluded (det R = +1). with_scale=False gives the rigid fit.
    NumPy inputs are solved in float64; torch inputs keep their dtype and device.
    Raises ValueError when the source set is degenerate (all points coincide).
    """
    as_numpy = not (isinstance(source, torch.Tensor) or isinstance(target, torch.Tensor))
    ref = source if isinstance(source, torch.Tensor) else target if isinstance(target, torch.Tensor) else None
    dtype = ref.dtype if ref is not None and torch.is_floating_point(ref) else torch.float64
    device = ref.device if ref is not None else None
    X = torch.as_tensor(np.asarray(source) if not isinstance(source, torch.Tensor) else source,
                        dtype=dtype, device=device)
    Y = torch.as_tensor(np.asarray(target) if not isinstance(target, torch.Tensor) else target,
                        dtype=dtype, device=device)
    if X.ndim < 2 or X.shape[-1] != 3 or X.shape[-2] < 3:
        raise ValueError(f"source: expected shape (..., P, 3) with P >= 3, got {tuple(X.shape)}")
    if X.shape != Y.shape:
        raise ValueError(f"target: expected the source's shape {tuple(X.shape)}, got {tuple(Y.shape)}")
    # roma divides by the source's spread: a point cloud collapsed to one point has no alignment.
    if (((X - X.mean(-2, keepdim=True)) ** 2).sum((-2, -1)) <= EPS_LENGTH**2).any():
        raise ValueError("source: degenerate point set (all points coincide), no alignment defined")
    if with_scale:
        R, t, scale = roma.rigid_points_registration(X, Y, compute_scaling=True)
    else:
        (R, t), scale = roma.rigid_points_registration(X, Y), X.new_ones(X.shape[:-2])
    aligned = scale[..., None, None] * (X @ R.transpose(-2, -1)) + t[..., None, :]
    out = ProcrustesResult(aligned=aligned, scale=scale, R=R, t=t)
    if as_numpy:
        out = ProcrustesResult(*(x.detach().cpu().numpy() for x in (out.aligned, out.scale, out.R, out.t)))
    return out
