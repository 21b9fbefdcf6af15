"""Typed configuration of the fitting stages (plain dataclasses; ``to_dict``/``from_dict`` for files).

Weights multiply energies whose units are: reprojection px^2, pose terms rad^2,
shape (phenotype or beta units)^2. Later stages add their configs here.
"""
from __future__ import annotations

from dataclasses import dataclass, field

from mcd.config import DictConfig


@dataclass(frozen=True)
class AnnealStep:
    """One L-BFGS run of Stage 1 at fixed prior weights.

    pose_prior_weight: lambda_theta on the pull toward the neutral pose.
    shape_prior_weight: lambda_beta on the L2 shape prior.
    hyperbend_weight: lambda_alpha on the elbow/knee exp() penalty.
    iterations: L-BFGS iterations (each may evaluate the energy a few times in the line search).
    """

    pose_prior_weight: float
    shape_prior_weight: float
    hyperbend_weight: float
    iterations: int

    def __post_init__(self) -> None:
        for name in ("pose_prior_weight", "shape_prior_weight", "hyperbend_weight"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"AnnealStep.{name}: expected >= 0, got {getattr(self, name)}")
        if int(self.iterations) != self.iterations or self.iterations < 1:
            raise ValueError(f"AnnealStep.iterations: expected a positive integer, got {self.iterations}")


#: Strong prior first (the body turns and scales, limbs stay near rest), weak prior last.
DEFAULT_ANNEAL = (
    AnnealStep(pose_prior_weight=1000.0, shape_prior_weight=100.0, hyperbend_weight=30.0, iterations=15),
    AnnealStep(pose_prior_weight=100.0, shape_prior_weight=30.0, hyperbend_weight=10.0, iterations=15),
    AnnealStep(pose_prior_weight=20.0, shape_prior_weight=10.0, hyperbend_weight=3.0, iterations=20),
    AnnealStep(pose_prior_weight=5.0, shape_prior_weight=5.0, hyperbend_weight=1.0, iterations=30),
)

_SHAPE_MODES = ("shared", "per_frame")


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
    torch_threads: torch intra-op threads during the fit (restored afterwards); None leaves torch's
        setting. The fit's tensors are small, so more threads mostly add synchronisation; 1 is the
        default (``benchmarks/bench_stage1.py --threads N`` measures it).
    """

    rho_px: float = 100.0
    min_confidence: float = 0.0
    fit_joints: tuple[str, ...] | None = None
    shape_mode: str = "shared"
    optimize_shape: bool = True
    joint_limit_weight: float = 1.0e4
    camera_iterations: int = 30
    rigid_rotation_weight: float = 1000.0
    retry_factor: float = 3.0
    hypothesis_steps: int = 1
    anneal: tuple[AnnealStep, ...] = field(default=DEFAULT_ANNEAL)
    shape_iterations: int = 10
    flip_threshold: float = 0.4
    lbfgs_history: int = 20
    fit_resolution: str = "low"
    default_depth_m: float = 3.0
    poor_fit_px: float = 25.0
    torch_threads: int | None = 1

    def __post_init__(self) -> None:
        if not self.rho_px > 0:
            raise ValueError(f"Stage1Config.rho_px: expected > 0, got {self.rho_px}")
        if not 0.0 <= self.min_confidence < 1.0:
            raise ValueError(f"Stage1Config.min_confidence: expected in [0, 1), got {self.min_confidence}")
        if self.shape_mode not in _SHAPE_MODES:
            raise ValueError(f"Stage1Config.shape_mode: expected one of {_SHAPE_MODES}, got {self.shape_mode!r}")
        if not self.anneal:
            raise ValueError("Stage1Config.anneal: expected at least one AnnealStep, got none")
        if any(not isinstance(s, AnnealStep) for s in self.anneal):
            raise TypeError("Stage1Config.anneal: expected a tuple of AnnealStep")
        if self.fit_resolution not in ("low", "full"):
            raise ValueError(f"Stage1Config.fit_resolution: expected 'low' or 'full', got {self.fit_resolution!r}")
        if not self.rigid_rotation_weight >= 0:
            raise ValueError(f"Stage1Config.rigid_rotation_weight: expected >= 0, got {self.rigid_rotation_weight}")
        if not self.retry_factor >= 1:
            raise ValueError(f"Stage1Config.retry_factor: expected >= 1, got {self.retry_factor}")
        positive = ("joint_limit_weight", "default_depth_m", "poor_fit_px")
        for name in positive:
            if not getattr(self, name) > 0:
                raise ValueError(f"Stage1Config.{name}: expected > 0, got {getattr(self, name)}")
        for name in ("camera_iterations", "shape_iterations", "lbfgs_history", "hypothesis_steps"):
            if int(getattr(self, name)) != getattr(self, name) or getattr(self, name) < 1:
                raise ValueError(f"Stage1Config.{name}: expected a positive integer, got {getattr(self, name)}")
        if self.torch_threads is not None and (int(self.torch_threads) != self.torch_threads
                                               or self.torch_threads < 1):
            raise ValueError(f"Stage1Config.torch_threads: expected None or a positive integer, got {self.torch_threads}")
        if not self.flip_threshold >= 0:
            raise ValueError(f"Stage1Config.flip_threshold: expected >= 0, got {self.flip_threshold}")
