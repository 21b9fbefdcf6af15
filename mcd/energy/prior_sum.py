"""The weighted prior sum of Stages 2 and 3 and the PROX/POSA baselines (a pure function).

Shapes: B frames, P pose joints, S shape size.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from mcd.body.pose_prior import PosePrior
from mcd.energy.priors import hyperbend_term, joint_limit_term, neutral_pull_term, shape_prior_term

__all__ = ["PriorWeights", "prior_sum"]


@dataclass(frozen=True)
class PriorWeights:
    """Factors of the prior terms; a term with factor 0 is left out. joint_limit: on the joint-limit
    excess (rad^2); neutral_pull: on the neutral-pose pull (rad^2); hyperbend: on the elbow/knee
    hyper-bending penalty; anchor: on the squared distance of the pose to an anchor pose (rad^2);
    shape: on the squared distance of the shape to the neutral one."""

    joint_limit: float
    neutral_pull: float
    hyperbend: float = 0.0
    anchor: float = 0.0
    shape: float = 0.0


def prior_sum(pose: torch.Tensor, prior: PosePrior, weights: PriorWeights, anchor_pose: torch.Tensor | None = None,
              shape: torch.Tensor | None = None, neutral_shape: torch.Tensor | None = None) -> torch.Tensor:
    """(B,) weighted sum of the priors of B bodies, in the order joint limits, neutral pull,
    hyper-bending, pose anchor, shape.

    pose: (B, P, 3) axis-angle; anchor_pose: (B, P, 3), needed when ``weights.anchor`` != 0;
    shape: (B, S) and neutral_shape: (S,), needed when ``weights.shape`` != 0 (a shape shared by
    the sequence is passed expanded, so its prior counts once per frame).
    """
    if weights.anchor and (anchor_pose is None or anchor_pose.shape != pose.shape):
        raise ValueError(f"anchor_pose: expected shape {tuple(pose.shape)} (B, P, 3) with an anchor weight, got "
                         f"{None if anchor_pose is None else tuple(anchor_pose.shape)}")
    if weights.shape and (shape is None or neutral_shape is None):
        raise ValueError("shape, neutral_shape: expected (B, S) and (S,) tensors with a shape weight, got None")
    out = weights.joint_limit * joint_limit_term(pose, prior) + weights.neutral_pull * neutral_pull_term(pose, prior)
    if weights.hyperbend:
        out = out + weights.hyperbend * hyperbend_term(pose, prior)
    if weights.anchor:
        out = out + weights.anchor * (pose - anchor_pose).square().flatten(1).sum(-1)
    if weights.shape:
        out = out + weights.shape * shape_prior_term(shape, neutral_shape)
    return out
