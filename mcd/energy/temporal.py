"""Temporal smoothness terms of Stages 2 and 3 and the PROX/POSA baselines (pure functions).

Shapes: T frames, P pose joints.
"""
from __future__ import annotations

import roma
import torch

__all__ = ["check_frame_gaps", "temporal_terms", "temporal_weights"]

_ORIENTATION_METRICS = ("rotvec", "chordal")


def check_frame_gaps(frame_gaps, n_frames: int, dtype: torch.dtype) -> torch.Tensor | None:
    """(T,) frame gaps (``mcd.io.Sequence.frame_gaps``) as a tensor, checked: finite and positive.
    None stays None (evenly spaced frames)."""
    if frame_gaps is None:
        return None
    gaps = torch.as_tensor(frame_gaps, dtype=dtype)
    if gaps.shape != (n_frames,):
        raise ValueError(f"frame_gaps: expected shape ({n_frames},) (T,), got {tuple(gaps.shape)}")
    if not (torch.isfinite(gaps).all() and (gaps > 0).all()):
        raise ValueError(f"frame_gaps: expected finite positive frame periods, got {gaps.tolist()[:8]}")
    return gaps


def temporal_terms(transl: torch.Tensor, orient: torch.Tensor, pose: torch.Tensor,
                   weights: tuple[float, float, float] = (1.0, 1.0, 1.0),
                   orientation: str = "rotvec", gaps: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
    """Weighted (T,) squared changes between consecutive frames; frame t carries the pair (t-1, t),
    frame 0 carries 0.

    transl: (T, 3); orient: (T, 3) axis-angle; pose: (T, P, 3) axis-angle. weights: the factors of
    "temporal_transl", "temporal_orient", "temporal_pose" (m^2, rad^2, rad^2 when 1).
    orientation: how the orientation change is measured. "rotvec": squared L2 of the change of
    rotation vector (the baselines'). "chordal": half the squared chordal distance
    |R_t - R_{t-1}|_F^2 / 2 = 2 (1 - cos a) (Stages 2 and 3), which equals a^2 for small angles a
    but is not fooled by two rotation vectors that wrap around pi for nearly the same rotation.
    gaps: (T,) time from frame t-1 to t in nominal frame periods (:func:`check_frame_gaps`); the
    pair over a gap of g periods is divided by g^2, so that the terms penalise the velocity and a
    dropped frame allows twice the step. None: evenly spaced frames.
    """
    if orientation not in _ORIENTATION_METRICS:
        raise ValueError(f"orientation: expected one of {_ORIENTATION_METRICS}, got {orientation!r}")
    T = transl.shape[0]
    if transl.shape != (T, 3) or orient.shape != (T, 3) or pose.ndim != 3 or pose.shape[0] != T:
        raise ValueError(f"transl, orient, pose: expected (T, 3), (T, 3), (T, P, 3), got {tuple(transl.shape)}, "
                         f"{tuple(orient.shape)}, {tuple(pose.shape)}")
    if gaps is not None and gaps.shape != (T,):
        raise ValueError(f"gaps: expected shape ({T},) (T,), got {tuple(gaps.shape)}")

    def diff(x: torch.Tensor) -> torch.Tensor:
        d = (x[1:] - x[:-1]).square().flatten(1).sum(-1)
        if gaps is not None:
            d = d / gaps[1:].square()
        return torch.cat([d.new_zeros(1), d])

    d_orient = diff(orient) if orientation == "rotvec" else 0.5 * diff(roma.rotvec_to_rotmat(orient))
    w_transl, w_orient, w_pose = weights
    return {"temporal_transl": w_transl * diff(transl), "temporal_orient": w_orient * d_orient,
            "temporal_pose": w_pose * diff(pose)}


def temporal_weights(cfg) -> tuple[float, float, float]:
    """(translation, orientation, pose) weights of a config with ``temporal_{transl,orient,pose}_weight``."""
    return cfg.temporal_transl_weight, cfg.temporal_orient_weight, cfg.temporal_pose_weight
