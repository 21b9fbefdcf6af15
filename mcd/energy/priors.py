"""E_theta, E_alpha, E_beta: the pose-prior, hyper-bending and shape terms (pure functions).

The prior itself (anatomical frames, joint-limit box, neutral modes) is built per body model in
:mod:`mcd.body.pose_prior`, whose docstring gives the tables. Shapes: B batch, P the model's pose
joints, J the prior's joints, S shape size.
"""
from __future__ import annotations

import torch

from mcd.body.pose_prior import GROUP_NAMES, PosePrior


def anatomical_components(pose: torch.Tensor, prior: PosePrior) -> torch.Tensor:
    """(B, J, 3) flexion / abduction / twist components a_j = F_j r_j of the prior joints.

    pose: (B, P, 3) axis-angle per pose joint of the model.
    """
    if pose.ndim != 3 or pose.shape[-1] != 3:
        raise ValueError(f"pose: expected shape (B, P, 3), got {tuple(pose.shape)}")
    return torch.einsum("jcd,bjd->bjc", prior.frames, pose[:, prior.pose_index])


def joint_limit_term(pose: torch.Tensor, prior: PosePrior) -> torch.Tensor:
    """(B,) squared excess of the anatomical components over the joint-limit box (rad^2)."""
    a = anatomical_components(pose, prior)
    excess = torch.relu(prior.lower - a) + torch.relu(a - prior.upper)
    return excess.square().sum((1, 2))


def _with_sole_pitch(a: torch.Tensor, prior: PosePrior) -> torch.Tensor:
    """(..., J, 3) components with each ankle's flexion replaced by the sole's pitch relative to the
    pelvis (hip + knee + ankle flexion; they add: the three turn about the same lateral axis)."""
    if not len(prior.leg_rows):
        return a
    hip, knee, ankle = prior.leg_rows.unbind(1)
    a = a.clone()
    a[..., ankle, 0] = a[..., hip, 0] + a[..., knee, 0] + a[..., ankle, 0]
    return a


def neutral_pull_term(pose: torch.Tensor, prior: PosePrior) -> torch.Tensor:
    """(B,) weighted squared distance of the prior joints to the nearest neutral pose (rad^2).

    Each joint group (each leg, the rest of the body) takes its own nearest mode.
    """
    a = _with_sole_pitch(anatomical_components(pose, prior), prior)
    d = (prior.pull * (a[:, None] - _with_sole_pitch(prior.modes, prior)).square()).sum(-1)  # (B, M, J)
    per_group = torch.zeros(*d.shape[:2], len(GROUP_NAMES), dtype=d.dtype).index_add(2, prior.groups, d)
    return per_group.min(1).values.sum(-1)


def hyperbend_term(pose: torch.Tensor, prior: PosePrior) -> torch.Tensor:
    """(B,) sum over elbows and knees of exp(straight - flexion)."""
    flex = anatomical_components(pose, prior)[:, prior.hinge_rows, 0]
    return torch.exp(prior.hinge_straight - flex).sum(-1)


def shape_prior_term(shape: torch.Tensor, neutral: torch.Tensor) -> torch.Tensor:
    """(B,) squared distance of (B, S) shapes to the (S,) neutral shape."""
    if shape.ndim != 2 or neutral.shape != (shape.shape[1],):
        raise ValueError(f"shape, neutral: expected (B, S) and (S,), got {tuple(shape.shape)} and {tuple(neutral.shape)}")
    return (shape - neutral).square().sum(-1)
