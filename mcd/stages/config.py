"""Typed configuration of the fitting stages (:class:`~mcd.config.DictConfig` dataclasses: fields
checked on construction, ``to_dict``/``from_dict`` for files).

Weights multiply energies whose units are: reprojection px^2, pose terms rad^2,
shape (phenotype or beta units)^2. Later stages add their configs here.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from mcd.config import DictConfig, bounds


@dataclass(frozen=True)
class AnnealStep(DictConfig):
    """One L-BFGS run of Stage 1 at fixed prior weights.

    pose_prior_weight: lambda_theta on the pull toward the neutral pose.
    shape_prior_weight: lambda_beta on the L2 shape prior.
    hyperbend_weight: lambda_alpha on the elbow/knee exp() penalty.
    iterations: L-BFGS iterations (each may evaluate the energy a few times in the line search).
    """

    pose_prior_weight: float = field(metadata=bounds(0.0))
    shape_prior_weight: float = field(metadata=bounds(0.0))
    hyperbend_weight: float = field(metadata=bounds(0.0))
    iterations: int = field(metadata=bounds(1))


#: Strong prior first (the body turns and scales, limbs stay near rest), weak prior last.
DEFAULT_ANNEAL = (
    AnnealStep(pose_prior_weight=1000.0, shape_prior_weight=100.0, hyperbend_weight=30.0, iterations=15),
    AnnealStep(pose_prior_weight=100.0, shape_prior_weight=30.0, hyperbend_weight=10.0, iterations=15),
    AnnealStep(pose_prior_weight=20.0, shape_prior_weight=10.0, hyperbend_weight=3.0, iterations=20),
    AnnealStep(pose_prior_weight=5.0, shape_prior_weight=5.0, hyperbend_weight=1.0, iterations=30),
)


@dataclass(frozen=True)
class Stage1Config(DictConfig):
    """Stage 1 (SMPLify-X style initial fit) settings.

    rho_px: Geman-McClure scale of the reprojection term (px).
    min_confidence: keypoints with confidence <= this are ignored.
    fit_joints: pose joints to optimise (the model's names); None = the pose prior's joints
        (Anny: hips, knees, ankles, spine, neck, head, clavicles, shoulders, elbows). Others stay at rest.
    shape_mode: "shared" (one shape for the sequence) or "per_frame".
    optimize_shape: False keeps the shape given to ``fit_stage1`` (or the neutral shape).
    joint_limit_weight: weight of the joint-limit box penalty (all anneal steps).
    camera_iterations: L-BFGS iterations of the rigid step (orientation + translation per start hypothesis).
    rigid_rotation_weight: pull of the rigid step's orientation toward its start (px^2 per rad^2).
    retry_factor: a frame whose final energy exceeds this times the sequence's median is refitted
        once from its best orientation not yet tried (shape held); the lower energy is kept.
    hypothesis_steps: anneal steps run on every start of a frame (each neutral mode as the starting
        pose, and the orientations its 2D cannot rule out) before only its lowest energy goes on.
    anneal: the pose steps, strong prior to weak.
    shape_iterations: L-BFGS iterations on a shared shape after each pose step (frames held fixed).
    flip_threshold: when the image shoulder (and hip) width relative to what a body facing the camera
        would show is below this, both yaw signs are fitted and the better kept; likewise the pitch
        signs when the image torso length relative to the model's is below it.
    lbfgs_history: L-BFGS history size.
    fit_resolution: resolution of the body model evaluated inside the fit (``BodyModel.fitting_model``;
        a model with one resolution ignores it). The parameters mean the same at every resolution, so
        the coarse "low" one is the default: Stage 1 needs only keypoints.
    default_depth_m: depth of a frame whose torso gives no depth cue and no other frame does either.
    poor_fit_px: frames whose mean reprojection error exceeds this are flagged "poor_fit".
    depth_anchor_weight: pull (px^2 per unit of log depth squared) of each frame's root depth toward
        where the hypothesis steps left it, during the later, weaker-prior steps. Depth is barely
        observable from keypoints: once the prior weakens, a body brought nearer the camera can
        fold its limbs toward it and chase the detections' noise, so without the pull the
        depth drifts toward the camera (measured on ``quick``'s two sequences: 2-7 % nearer on clean
        detections, about half the depth at 10 px noise; with the pull, PJE of Stage 1 alone
        494 -> 373 mm clean and 1,477 -> 691 mm at 10 px). 1e4: a 10 % depth change costs
        100 px^2, about four keypoints 5 px off. 0 switches it off.
    noise_reference_px: detections noisier than this (``mcd.stages.keypoints.detection_noise_px``,
        per axis) get pose and hyperbend prior weights scaled by (noise / noise_reference_px)^2, at
        most ``max_prior_scale``: the anneal's weights balance px^2 residuals of detections a few px
        off, and with noisier ones the limbs chase the noise (on ``quick`` at 10 px, prior x12 took
        PA-PJE of Stage 1 from 154 to 116 mm). 4.5 px: above what clean generated detections read
        (2-4.3 px, motion included), so they are unchanged. Frames that are not a motion (independent
        images, or a fast motion at a low frame rate) read as noise too: switch it off (None) for them.
    max_prior_scale: the most the noise may scale the prior weights.
    temporal_factor: for detections noisier than ``noise_reference_px`` the last pose step is run on
        all frames at once (``mcd.stages.pose_steps.temporal_pass``) with a temporal term, the
        squared second differences of the model keypoints in px, weighted by this times the
        Whittaker smoother's lambda for that noise (``mcd.stages.keypoints.smoothing_strength``).
        Per frame, a noisy body turns, bends and moves in depth from one frame to the next (on
        ``quick`` at 10 px, 10-55 deg between frames of a seated shift). Swept on ``quick`` at 5 / 10 px
        (docs/method.md): 3. 0 switches it off; frames that are not a motion (independent images)
        read as noise and must switch it off, or the reference (None) with it. Needs the shared
        shape and more anneal steps than ``hypothesis_steps`` (else every step runs per frame).
    torch_threads: torch intra-op threads during the fit (restored afterwards); None leaves torch's
        setting. The fit's tensors are small, so more threads mostly add synchronisation; 1 is the
        default (``benchmarks/bench_stage1.py --threads N`` measures it).
    """

    rho_px: float = field(default=100.0, metadata=bounds(0.0, lo_open=True))
    min_confidence: float = field(default=0.0, metadata=bounds(0.0, 1.0, hi_open=True))
    fit_joints: tuple[str, ...] | None = None
    shape_mode: Literal["shared", "per_frame"] = "shared"
    optimize_shape: bool = True
    joint_limit_weight: float = field(default=1.0e4, metadata=bounds(0.0, lo_open=True))
    camera_iterations: int = field(default=30, metadata=bounds(1))
    rigid_rotation_weight: float = field(default=1000.0, metadata=bounds(0.0))
    retry_factor: float = field(default=3.0, metadata=bounds(1.0))
    hypothesis_steps: int = field(default=1, metadata=bounds(1))
    anneal: tuple[AnnealStep, ...] = DEFAULT_ANNEAL
    shape_iterations: int = field(default=10, metadata=bounds(1))
    flip_threshold: float = field(default=0.4, metadata=bounds(0.0))
    lbfgs_history: int = field(default=20, metadata=bounds(1))
    fit_resolution: Literal["low", "full"] = "low"
    default_depth_m: float = field(default=3.0, metadata=bounds(0.0, lo_open=True))
    poor_fit_px: float = field(default=25.0, metadata=bounds(0.0, lo_open=True))
    depth_anchor_weight: float = field(default=1.0e4, metadata=bounds(0.0))
    noise_reference_px: float | None = field(default=4.5, metadata=bounds(0.0, lo_open=True))
    max_prior_scale: float = field(default=16.0, metadata=bounds(1.0))
    temporal_factor: float = field(default=3.0, metadata=bounds(0.0))
    torch_threads: int | None = field(default=1, metadata=bounds(1))

    def __post_init__(self) -> None:
        super().__post_init__()
        if not self.anneal:
            raise self.field_error("anneal", "expected at least one AnnealStep, got none")
