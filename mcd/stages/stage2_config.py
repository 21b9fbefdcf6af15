"""Stage 2's settings (:class:`Stage2Config`); the stage is :mod:`mcd.stages.stage2`."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from mcd.config import DictConfig, bounds
from mcd.energy.weights import EnergyWeights
from mcd.stages.raycast_contacts import RaycastConfig

__all__ = ["Stage2Config"]


@dataclass(frozen=True)
class Stage2Config(DictConfig):
    """Stage 2 settings (:mod:`mcd.stages.stage2`; docs/method.md describes the stage). Where the
    reference implementation has a value, the default is it, converted to this code's normalisation.

    raycast: raycast contact estimation (:class:`~mcd.stages.raycast_contacts.RaycastConfig`).
    energy: E2's weights and robustifier scales (:class:`~mcd.energy.weights.EnergyWeights`).
    rigid_pen_weight: weight of E_rigid, the mean over the body's vertices of relu(-d)^2 (m^2), d the
        signed distance to the scene's rigid parts (not in the paper; 0 gives the paper's objective).
        1e6: 1% of the vertices 1 cm deep cost as much as a 3 cm mean contact error, enough to keep
        feet out of the floor without bending the shared shape and poses to clear it.
    rigid_sdf_voxel_m, rigid_sdf_margin_m: E_rigid's signed-distance grid
        (:func:`mcd.geometry.sdf.sdf_from_scene`, built once per call): its spacing (m), and the
        margin (m) around the bodies the translation pass starts from that it covers.
    realign_iterations: L-BFGS iterations of the realignment before the raycast (each Stage-1 body
        turned about its root and moved to fit the detections, pose and shape held:
        ``stage2_start.realigned_start``); 0 skips it. A start turned by 60 deg made
        the raycast register the wrong vertices (``init_rotation`` stress, ``quick``: PJE 378 mm,
        realigned 123 mm, against 97 unturned; moved 0.5 m: 275 -> 123 mm). realign_min_gain: a frame is realigned only where
        that takes its E_J below this fraction of the start's, so that a start that fits its
        detections (Stage 1's) is kept as it is.
    transl_iterations, transl_lr: translation-only Adam pass, 100 iterations at 0.1 (reference).
    full_iterations, full_lr: full Adam pass on translation, orientation and pose, 100 at 1e-3
        (reference). shape_lr: Adam rate of the shared shape, 3e-3: on Anny's phenotypes, 100
        iterations can then correct a ~10% size error, while faster rates let the contacts bend the
        other phenotypes.
    lr_milestones, lr_gamma: step decay, the rate is multiplied by 0.3 at 50% and 75% of each pass (the
        reference decays the full pass; decaying the translation pass too lets Adam settle to
        millimetres instead of hovering at the 0.1 m step size).
    optimize_shape: optimise the shared shape in the full pass.
    rescale: rescale the Stage-1 bodies about the camera centre by the sequence's depth ratio before
        the passes (docs/method.md); the shape is fitted by Adam (``rescale_iterations`` at
        ``rescale_lr``, inside the shape bounds) to the scaled vertices of ``rescale_frames``
        evenly spaced frames. rescale_tolerance: when the fitted shape's size misses the ratio by
        more than this fraction (5%), no body of the model has that size: the hits are not contacts,
        and every frame falls back ("implausible_scale"). rescale_range: ratios outside it (0.7-1.4,
        bodies of about 1.2-2.4 m from Stage 1's near-neutral 1.7 m) fall back the same way.
    outlier_window, outlier_distance: a frame whose translation-pass start lies more than
        ``outlier_distance`` (m) from the median of the usable frames within ``outlier_window``
        frames on either side (at least two of them) falls back ("temporal_outlier"). 0.15 m: about
        three times the fastest motion between two frames at 5 fps, and half the depth error a
        wrongly selected hit cluster makes. outlier_scatter: the bound is at least this many times
        the median of that distance over the sequence, so that detections noisy enough to scatter
        every frame's start keep their frames (the temporal terms then average the depth) while an
        isolated jump still falls back. A frame without usable hits starts from Stage 1 moved by
        the correction the hits made on its neighbours (interpolated between them).
    pose_joints: pose joints optimised in the full pass; None = the pose prior's joints (Stage 1's
        ``fit_joints`` default). Others keep their Stage-1 value.
    nearest: nearest scene points of E_un: "surface" (closest point on the triangles, point-to-plane
        residual) or "vertices" (nearest scene vertex, the paper's Chamfer); both from an index built
        once per scene.
    nearest_every: E_un's nearest points are re-queried every this many iterations, 5; the
        point-to-plane residual stays right while the body slides along the surface in between, and
        the queries are the only per-iteration cost that grows with the scene.
    chunk_frames: the body model is evaluated on at most this many frames at a time (gradients
        accumulate, so the result is that of one batch; bounds memory).
    fit_resolution: Anny topology the passes evaluate ("low": a body evaluation is about 20x cheaper
        than "full", same parameters, as in Stage 1); None = the input model. The raycast uses the
        input model, whose vertices the fit model's surface carries (:class:`mcd.body.topology.SurfaceMap`).
        Ignored for SMPL-X.
    """

    raycast: RaycastConfig = field(default_factory=RaycastConfig)
    energy: EnergyWeights = field(default_factory=EnergyWeights)
    rigid_pen_weight: float = field(default=1.0e6, metadata=bounds(0.0))
    rigid_sdf_voxel_m: float = field(default=0.03, metadata=bounds(0.0, lo_open=True))
    rigid_sdf_margin_m: float = field(default=0.1, metadata=bounds(0.0))
    realign_iterations: int = field(default=30, metadata=bounds(0))
    realign_min_gain: float = field(default=0.5, metadata=bounds(0.0, 1.0))
    transl_iterations: int = field(default=100, metadata=bounds(0))
    transl_lr: float = field(default=0.1, metadata=bounds(0.0, lo_open=True))
    full_iterations: int = field(default=100, metadata=bounds(0))
    full_lr: float = field(default=1e-3, metadata=bounds(0.0, lo_open=True))
    shape_lr: float = field(default=3e-3, metadata=bounds(0.0, lo_open=True))
    lr_milestones: tuple[float, ...] = field(default=(0.5, 0.75), metadata=bounds(0.0, 1.0, lo_open=True, hi_open=True))
    lr_gamma: float = field(default=0.3, metadata=bounds(0.0, lo_open=True))
    optimize_shape: bool = True
    rescale: bool = True
    rescale_frames: int = field(default=8, metadata=bounds(1))
    rescale_iterations: int = field(default=60, metadata=bounds(1))
    rescale_lr: float = field(default=0.03, metadata=bounds(0.0, lo_open=True))
    rescale_tolerance: float = field(default=0.05, metadata=bounds(0.0, lo_open=True))
    rescale_range: tuple[float, float] = (0.7, 1.4)
    outlier_window: int = field(default=2, metadata=bounds(1))
    outlier_distance: float = field(default=0.15, metadata=bounds(0.0, lo_open=True))
    outlier_scatter: float = field(default=3.0, metadata=bounds(0.0))
    pose_joints: tuple[str, ...] | None = None
    nearest: Literal["surface", "vertices"] = "surface"
    nearest_every: int = field(default=5, metadata=bounds(1))
    chunk_frames: int = field(default=64, metadata=bounds(1))
    fit_resolution: Literal["low", "full"] | None = "low"

    def __post_init__(self) -> None:
        super().__post_init__()
        low, high = self.rescale_range
        if not 0.0 < low <= 1.0 <= high:
            raise self.field_error("rescale_range", f"expected (low, high) with 0 < low <= 1 <= high, got "
                                                    f"{self.rescale_range}")
