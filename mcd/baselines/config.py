"""Settings of the PROX and POSA baselines (:mod:`mcd.baselines.prox`, :mod:`mcd.baselines.posa`)."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar, Literal

from mcd.body import PART_NAMES
from mcd.config import DictConfig, bounds, choices

__all__ = ["PROX_CONTACT_PARTS", "BaselineConfig", "ProxConfig"]

#: PROX's contact body parts (its SMPL-X segments L_Leg, R_Leg, L_Hand, R_Hand, gluteus, back, thighs).
PROX_CONTACT_PARTS: tuple[str, ...] = (
    "gluteus", "back", "thigh_left", "thigh_right", "lower_leg_left", "lower_leg_right", "hand_left", "hand_right",
)


@dataclass(frozen=True)
class BaselineConfig(DictConfig):
    """Settings shared by the PROX and POSA baselines (weights in Stage 2's normalisation).

    keypoint_min_confidence: keypoints with confidence <= this are ignored (0.3, as Stage 2).
    rho_px: Geman-McClure scale of E_J (px). reprojection_weight: lJ = 0.01, as Stage 2 (px^2 summed
        over keypoints), so that every method after Stage 1 balances its data term the same way.
    joint_limit_weight, pose_prior_weight, hyperbend_weight: Stage 1's last annealing step scaled by
        lJ: 1e4 x 0.01 = 100, 5 x 0.01 = 0.05, 1 x 0.01 = 0.01 (PROX keeps its angle prior).
    penetration_weight: lpen = 3e7 on E_pen (mean of squared depths over all V vertices, m^2): a
        penetration of 1 cm by 5% of the vertices costs 150, as much as lJ E_J of a body shifted
        about 15 cm across the image (25 keypoints, 3 m away, f = 500 px), so penetrations of
        centimetres are pushed out, mostly along the camera ray where E_J barely resists.
    contact_weight: lc = 100 on E_contact (mean GM over the active vertices, in [0, 1)), below Stage
        2's contact weights: PROX's fixed candidates include parts that touch nothing (hands, a back
        without a backrest near a wall), and at higher weights those wrong contacts outweigh E_J.
    rho_contact_m: GM scale of E_contact (0.05 m, PROX and Stage 2).
    contact_radius_m: candidates farther than this from the scene are inactive (0.1 m = 2 rho).
    contact_angle_deg: the largest angle between the body normal and the reversed scene normal of
        an active contact (45 deg, PROX).
    temporal_transl_weight, temporal_orient_weight, temporal_pose_weight: 10, 100, 10 (Stage 2's),
        on squared differences (m^2, rad^2) between consecutive frames.
    iterations, lr, pose_lr: Adam, 100 iterations; translation at lr 0.01 (PROX's body may need
        to move decimetres: no raycast pass has placed it first), orientation and pose at 1e-3
        (Stage 2's rate; at 0.01 Adam's unit-size steps bend weakly constrained joints and the
        Procrustes-aligned error grows).
    lr_milestones, lr_gamma: the rate is multiplied by 0.3 at 50% and 75% of the iterations.
    pose_joints: optimised pose joints; None = the pose prior's joints (Stage 1's default). Shape
        stays at Stage 1's value.
    nearest: nearest scene points of E_contact: "surface" (closest point on the triangles and that
        face's normal, exact on coarse meshes) or "vertices" (nearest scene vertex and its vertex
        normal, PROX's Chamfer). nearest_every: re-query every this many iterations.
    sdf_voxel_m, sdf_truncation_m, sdf_margin_m, sdf_max_points: the SDF grid spacing, the cap on
        positive distances, the margin around the Stage-1 bodies the grid covers, and the grid size
        cap (:func:`mcd.geometry.sdf.sdf_from_scene`).
    fit_resolution: Anny topology evaluated inside the optimisation ("low", as Stage 1; the
        parameters are the same at every resolution); ignored for other body models.
    chunk_frames: the body model runs on at most this many frames at a time (bounds memory).
    penetration_flag_m: frames whose deepest vertex lies deeper than this at the end are flagged.
    """

    #: The method name prefixing the result's report keys (``prox_contact``...).
    method: ClassVar[str] = "baseline"

    keypoint_min_confidence: float = field(default=0.3, metadata=bounds(0.0, 1.0, hi_open=True))
    rho_px: float = field(default=100.0, metadata=bounds(0.0, lo_open=True))
    reprojection_weight: float = field(default=0.01, metadata=bounds(0.0))
    joint_limit_weight: float = field(default=100.0, metadata=bounds(0.0))
    pose_prior_weight: float = field(default=0.05, metadata=bounds(0.0))
    hyperbend_weight: float = field(default=0.01, metadata=bounds(0.0))
    penetration_weight: float = field(default=3.0e7, metadata=bounds(0.0))
    contact_weight: float = field(default=100.0, metadata=bounds(0.0))
    rho_contact_m: float = field(default=0.05, metadata=bounds(0.0, lo_open=True))
    contact_radius_m: float = field(default=0.1, metadata=bounds(0.0, lo_open=True))
    contact_angle_deg: float = field(default=45.0, metadata=bounds(0.0, 180.0, lo_open=True))
    temporal_transl_weight: float = field(default=10.0, metadata=bounds(0.0))
    temporal_orient_weight: float = field(default=100.0, metadata=bounds(0.0))
    temporal_pose_weight: float = field(default=10.0, metadata=bounds(0.0))
    iterations: int = field(default=100, metadata=bounds(0))
    lr: float = field(default=0.01, metadata=bounds(0.0, lo_open=True))
    pose_lr: float = field(default=1e-3, metadata=bounds(0.0, lo_open=True))
    lr_milestones: tuple[float, ...] = field(default=(0.5, 0.75), metadata=bounds(0.0, 1.0, lo_open=True, hi_open=True))
    lr_gamma: float = field(default=0.3, metadata=bounds(0.0, lo_open=True))
    pose_joints: tuple[str, ...] | None = None
    nearest: Literal["surface", "vertices"] = "surface"
    nearest_every: int = field(default=1, metadata=bounds(1))
    sdf_voxel_m: float = field(default=0.02, metadata=bounds(0.0, lo_open=True))
    sdf_truncation_m: float = field(default=0.2, metadata=bounds(0.0, lo_open=True))
    sdf_margin_m: float = field(default=0.3, metadata=bounds(0.0))
    sdf_max_points: int = field(default=4_000_000, metadata=bounds(8))
    fit_resolution: Literal["low", "full"] = "low"
    chunk_frames: int = field(default=64, metadata=bounds(1))
    penetration_flag_m: float = field(default=0.02, metadata=bounds(0.0, lo_open=True))


@dataclass(frozen=True)
class ProxConfig(BaselineConfig):
    """PROX settings: :class:`BaselineConfig` plus contact_parts, the fixed contact body parts
    (names of ``mcd.body.PART_NAMES``; default :data:`PROX_CONTACT_PARTS`)."""

    method: ClassVar[str] = "prox"
    contact_parts: tuple[str, ...] = field(default=PROX_CONTACT_PARTS, metadata=choices(*PART_NAMES))
