"""What Stage 3 returns (:func:`mcd.stages.stage3.run_stage3`): bodies, per-frame deformed scenes
and diagnostics. Shapes: T frames, N scene vertices (input topology), U scene updates.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mcd.body.base import BodyParams
from mcd.stages.report import FrameReport

__all__ = ["TERMS", "Stage3Timings", "Stage3Diagnostics", "Stage3Result"]

#: Per-frame loss terms of E3, in report order ("total" is their sum).
TERMS = ("reprojection", "obs", "un", "pen", "temporal_transl", "temporal_orient", "temporal_pose", "prior",
         "total")


@dataclass
class Stage3Timings:
    """Wall-clock seconds: prepare (mesh cleaning, indices, movable areas), arap (control selection,
    solves, index updates), pose (the Adam iterations, body model and correspondences), total;
    n_frames: T."""

    prepare: float
    arap: float
    pose: float
    total: float
    n_frames: int

    @property
    def per_frame(self) -> float:
        """Seconds per frame, amortised over the sequence (everything included)."""
        return self.total / max(self.n_frames, 1)


@dataclass
class Stage3Diagnostics:
    """What Stage 3 did, per frame (T rows) and per scene update (U = number of updates).

    n_movable: (T,) movable scene vertices. n_unanchored: (T,) deformable vertices left fixed because
    their piece of the movable area touched no fixed vertex. n_controls: (T, U) controls per update.
    arap_iterations: (T, U) local-global iterations per solve (0 where no solve ran).
    n_colliding: (T,) body vertices colliding with the frame's final deformed mesh (normal test within
    pen_radius). n_flipped: (T,) triangles whose normal turned by more than 90 degrees;
    flipped_fraction: (T,) the same over all F scene triangles. max_displacement: (T,) metres.
    losses: term name (``TERMS`` and the terms a Stage-3 variant adds) -> (T,) final weighted per-frame
    values (temporal terms of the pair (t-1, t) on frame t). history: (iterations,) total energy per iteration.
    solver_builds, solver_reuses: ARAP factorisations computed and reused.
    n_clean_faces_removed: degenerate or duplicated scene triangles dropped by the cleaning.
    """

    n_movable: np.ndarray
    n_unanchored: np.ndarray
    n_controls: np.ndarray
    arap_iterations: np.ndarray
    n_colliding: np.ndarray
    n_flipped: np.ndarray
    flipped_fraction: np.ndarray
    max_displacement: np.ndarray
    losses: dict[str, np.ndarray]
    history: np.ndarray
    solver_builds: int
    solver_reuses: int
    n_clean_faces_removed: int
    timings: Stage3Timings


@dataclass
class Stage3Result:
    """Stage-3 bodies and deformed scenes of T frames (camera frame).

    params: BodyParams (T, ...). scene_vertices: (T, N, 3) float64 per-frame deformed scene over the
    input topology of ``scene_cam`` (faces unchanged; rigid vertices bitwise equal to the rest scene).
    deformed: (T,) bool, frames whose scene moved. flags: T lists of strings, empty when nothing is to
    report: "no_deformable_contact" (no control on a deformable part at the final update: the frame's
    scene is the rest scene), "unanchored_movable_area" (see ``Stage3Diagnostics.n_unanchored``),
    "stage2_fallback" (Stage 2 found no usable hit: no E_obs or E_un, as in Stage 2; when every frame
    is, the bodies are returned unchanged and the scene at rest).
    diagnostics: Stage3Diagnostics.
    """

    params: BodyParams
    scene_vertices: np.ndarray
    deformed: np.ndarray
    flags: list[list[str]]
    diagnostics: Stage3Diagnostics

    def frame_reports(self, prefix: str = "stage3") -> list[FrameReport]:
        """T reports: flags "<prefix>_<flag>", losses "<prefix>_<term>" (the problem's terms, final
        weighted values)."""
        losses = self.diagnostics.losses
        return [FrameReport(flags=[f"{prefix}_{f}" for f in self.flags[t]],
                            losses={f"{prefix}_{k}": float(v[t]) for k, v in losses.items()})
                for t in range(len(self.deformed))]
