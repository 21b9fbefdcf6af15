"""Stage 3's settings (:class:`Stage3Config`); the stage is :mod:`mcd.stages.stage3`."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from mcd.config import DictConfig, bounds
from mcd.energy.weights import EnergyWeights

__all__ = ["Stage3Config"]


@dataclass(frozen=True)
class Stage3Config(DictConfig):
    """Stage 3 settings (:mod:`mcd.stages.stage3`; docs/method.md describes the stage). Where the
    reference implementation has a value, the default is it.

    energy: the weights and scales of E2's terms in E3 (:class:`~mcd.energy.weights.EnergyWeights`;
        the pose anchor pulls toward the pose Stage 3 starts from, i.e. the Stage-2 pose).
    iterations, lr: Adam on translation, orientation and pose: 30 iterations at 5e-4 (reference).
    lr_step, lr_gamma: step decay, the rate halves every 15 iterations (reference StepLR(15, 0.5)).
    arap_every: controls are picked and the scene re-deformed every this many iterations, starting at
        iteration 0 (reference 10). final_arap: re-deform once more after the last pose step, so the
        output scene fits the output body.
    arap_iterations: ARAP local-global iterations per solve, at most (reference 10).
    arap_tol: a solve stops early when one iteration lowers the ARAP energy by less than this
        fraction; the solves after the first start from the frame's previous deformation and
        usually stop after a few iterations.
    arap_min_weight: cotangent weights are raised to at least this (Open3D clamps them at 0); a
        small positive floor keeps every mesh edge in the system, so a movable piece tied to the
        fixed scene only through right-angled triangles (zero weight) still gives a regular system.
    k_ring: rings of growth of the movable area (paper 3; the reference code uses 4).
    support_distance: deformable vertices within this distance (m) of the rigid scene rest on it and
        stay fixed (:func:`mcd.stages.controls.supported_vertices`); without them a movable area
        that covers a whole free-standing soft object has no anchor and is left undeformed.
    movable_radius: only body vertices within this distance (m) of a scene vertex seed the movable
        area and can give controls; it bounds a control's displacement, so a body placed deep inside
        furniture cannot drag the scene along.
    normal_dot_max: control test (3), body normal . scene normal below this (reference -0.8).
    collision_margin: collision test (2), the body vertex must lie more than this (m) behind the
        tangent plane (reference 0).
    control_offset: targets lie this far (m) deeper than their body vertex, so the body ends strictly
        outside its deformed scene rather than on the surface, where inside tests (the non-collision
        score) are ambiguous; 1 mm. 0 puts targets at the body vertex's depth (paper).
    control_target: "normal" moves a control v_c along its own normal to the depth of its body
        vertex v_c' (the projection of v_c' onto v_c's normal line); "body_vertex" moves it onto v_c'
        (the paper). They agree where the body's vertices are much denser than the scene's; where
        they are not, a body vertex sits up to half a scene edge beside v_c and "body_vertex" drags
        the surface sideways, so "normal" is the default.
    min_controls: a frame with fewer controls is not deformed (reference 2).
    pen_weight: lambda_pen on E_pen, a mean over the colliding vertices, 10. The reference weights it
        1 beside contact weights 10; Stage 2 averages its contact terms and weights them 100, so 10
        keeps the reference's balance.
    pen_rho: Geman-McClure scale of E_pen (m, the contact terms' 0.05).
    pen_radius: collisions are looked for within this distance (m) of the deformed scene.
    near_slack: only body vertices within max(pen_radius, movable_radius) + near_slack (m) of the rest
        scene at the start are ever tested for collision or control (the allowance for the body's
        motion and the scene's deformation during the stage; querying far vertices is costly).
    nearest_every: the nearest deformed-scene points of E_un and E_pen (with the scene normals there)
        are re-queried every this many iterations and after every scene update; in between, E_pen's
        normal test runs against the stored tangent planes (the body moves well under a millimetre
        per iteration at these rates).
    obs_on_deformed: E_obs targets follow the deformation of their triangle (E2 on M_s^k, paper
        eq. 5); False keeps them on the rest mesh as the reference code does.
    optimize_shape: also optimise one shape shared by the sequence (off: Stage 2 has fitted it).
    shape_lr: Adam rate of the shape when optimised.
    chunk_frames: the body model is evaluated on at most this many frames at a time (memory).
    solver_cache: ARAP factorisations kept per movable area (least recently used dropped).
    """

    energy: EnergyWeights = field(default_factory=EnergyWeights)
    iterations: int = field(default=30, metadata=bounds(0))
    lr: float = field(default=5e-4, metadata=bounds(0.0, lo_open=True))
    lr_step: int = field(default=15, metadata=bounds(1))
    lr_gamma: float = field(default=0.5, metadata=bounds(0.0, lo_open=True))
    arap_every: int = field(default=10, metadata=bounds(1))
    final_arap: bool = True
    arap_iterations: int = field(default=10, metadata=bounds(1))
    arap_tol: float = field(default=1e-3, metadata=bounds(0.0))
    arap_min_weight: float = field(default=1e-4, metadata=bounds(0.0))
    k_ring: int = field(default=3, metadata=bounds(0))
    support_distance: float = field(default=0.01, metadata=bounds(0.0))
    movable_radius: float = field(default=0.1, metadata=bounds(0.0, lo_open=True))
    normal_dot_max: float = field(default=-0.8, metadata=bounds(-1.0, 1.0))
    collision_margin: float = field(default=0.0, metadata=bounds(0.0))
    control_offset: float = field(default=1e-3, metadata=bounds(0.0))
    control_target: Literal["normal", "body_vertex"] = "normal"
    min_controls: int = field(default=2, metadata=bounds(0))
    pen_weight: float = field(default=10.0, metadata=bounds(0.0))
    pen_rho: float = field(default=0.05, metadata=bounds(0.0, lo_open=True))
    pen_radius: float = field(default=0.1, metadata=bounds(0.0, lo_open=True))
    near_slack: float = field(default=0.05, metadata=bounds(0.0))
    nearest_every: int = field(default=5, metadata=bounds(1))
    obs_on_deformed: bool = True
    optimize_shape: bool = False
    shape_lr: float = field(default=1e-3, metadata=bounds(0.0, lo_open=True))
    chunk_frames: int = field(default=64, metadata=bounds(1))
    solver_cache: int = field(default=16, metadata=bounds(1))
