"""The weights and scales of E2, the energy Stages 2 and 3 share (``Stage2Config.energy``,
``Stage3Config.energy``).

Weights are in this code's normalisation: E_J in px^2 summed over keypoints, the contact terms
averaged per frame (:mod:`mcd.energy.contact`), the temporal terms on squared changes between
consecutive frames; where the reference implementation has a value, the default is it, converted
(docs/method.md gives the measurements behind the others).
"""
from __future__ import annotations

from dataclasses import dataclass, field

from mcd.config import DictConfig, bounds
from mcd.energy.prior_sum import PriorWeights

__all__ = ["EnergyWeights"]


@dataclass(frozen=True)
class EnergyWeights(DictConfig):
    """E2's weights and robustifier scales.

    keypoint_min_confidence: keypoints with confidence <= this are ignored (reference 0.3).
    rho_px: Geman-McClure scale of E_J (px, reference 100). rho_contact_m: of E_obs and E_un (m, the
        reference's 0.05).
    reprojection_weight: lJ on E_J, 0.01 (reference).
    obs_weight, un_weight: lobs, lun on the mean GM over a frame's hits (its unseen contacts), 100.
        A mean keeps the balance independent of the body mesh's resolution and of how many contacts
        the mask shows; at 100 a mean contact error of 5 cm (GM 0.5) costs as much as ~20 px of
        reprojection error on every keypoint, so the contacts fix the depth and E_J the image
        alignment.
    temporal_transl_weight, temporal_orient_weight, temporal_pose_weight: 10, 100, 10 (reference), on
        squared changes between consecutive frames (m^2, rad^2).
    joint_limit_weight, pose_prior_weight, shape_prior_weight: the Stage-1 priors scaled by lJ (Stage 1
        weights its E_J by 1): 1e4 x 0.01 = 100 on the joint-limit excess; 5 x 0.01 = 0.05 on the
        neutral-pose pull and on the shape L2 (Stage 1's last annealing step).
    pose_anchor_weight: weight of the squared distance (rad^2) of the pose to the stage's starting
        pose, 100 (not in the paper; 0 gives the paper's objective). The contacts are the only new
        information on the root-relative pose, and their labels are imperfect; the anchor keeps the
        starting pose where they do not ask for a change.
    """

    keypoint_min_confidence: float = field(default=0.3, metadata=bounds(0.0, 1.0, hi_open=True))
    rho_px: float = field(default=100.0, metadata=bounds(0.0, lo_open=True))
    rho_contact_m: float = field(default=0.05, metadata=bounds(0.0, lo_open=True))
    reprojection_weight: float = field(default=0.01, metadata=bounds(0.0))
    obs_weight: float = field(default=100.0, metadata=bounds(0.0))
    un_weight: float = field(default=100.0, metadata=bounds(0.0))
    temporal_transl_weight: float = field(default=10.0, metadata=bounds(0.0))
    temporal_orient_weight: float = field(default=100.0, metadata=bounds(0.0))
    temporal_pose_weight: float = field(default=10.0, metadata=bounds(0.0))
    joint_limit_weight: float = field(default=100.0, metadata=bounds(0.0))
    pose_prior_weight: float = field(default=0.05, metadata=bounds(0.0))
    pose_anchor_weight: float = field(default=100.0, metadata=bounds(0.0))
    shape_prior_weight: float = field(default=0.05, metadata=bounds(0.0))

    def priors(self) -> PriorWeights:
        """The factors of :func:`mcd.energy.prior_sum.prior_sum` (joint limits, neutral pull, pose anchor, shape)."""
        return PriorWeights(self.joint_limit_weight, self.pose_prior_weight, anchor=self.pose_anchor_weight,
                            shape=self.shape_prior_weight)
