"""What Stage 2 returns (:func:`mcd.stages.stage2.run_stage2`). Shapes: T frames."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mcd.body.base import BodyParams
from mcd.io.results import FLAG_FALLBACK_STAGE1
from mcd.stages.raycast_contacts import FrameHits
from mcd.stages.report import FrameReport

__all__ = ["Stage2Timings", "Stage2Result"]


@dataclass
class Stage2Timings:
    """Wall-clock seconds: index_build (the one-off scene index, 0 when one was passed in), raycast,
    translation_pass (with the sampling of E_rigid's grid, which depends on the bodies), full_pass,
    total (everything, index build included); n_frames: T."""

    index_build: float
    raycast: float
    translation_pass: float
    full_pass: float
    total: float
    n_frames: int

    @property
    def per_frame(self) -> float:
        """Seconds per frame, amortised over the sequence, without the one-off index build."""
        return (self.total - self.index_build) / max(self.n_frames, 1)


@dataclass
class Stage2Result:
    """Stage-2 bodies and diagnostics of T frames.

    params: BodyParams (T, ...) in the camera frame; shape is the same row for every frame (Stage 1's
        rows when no frame was usable: then params are Stage 1's).
    hits: T FrameHits, the scene contacts each frame was registered to.
    fallback: (T,) bool, frames without usable hits (Stage 1 + temporal terms only).
    flags: T strings, ``FrameHits.status`` ("ok" or why the frame fell back).
    losses: term name -> (T,) final per-frame values (weighted; temporal terms of the pair (t-1, t)
        are reported on frame t); names "reprojection", "obs", "un", "temporal_transl",
        "temporal_orient", "temporal_pose", "prior", "total".
    history: pass name ("translation", "full") -> (iterations,) total energy at each iteration.
    timings: Stage2Timings.
    """

    params: BodyParams
    hits: list[FrameHits]
    fallback: np.ndarray
    flags: list[str]
    losses: dict[str, np.ndarray]
    history: dict[str, np.ndarray]
    timings: Stage2Timings

    def frame_reports(self) -> list[FrameReport]:
        """T reports: flag "stage2_fallback:<status>" on fallback frames, and ``FLAG_FALLBACK_STAGE1``
        on every frame when none was placed (the Stage-1 bodies are returned); losses "stage2_<term>"."""
        unplaced = bool(self.fallback.all())
        return [FrameReport(flags=([f"stage2_fallback:{self.flags[t]}"] if self.fallback[t] else [])
                            + ([FLAG_FALLBACK_STAGE1] if unplaced else []),
                            losses={f"stage2_{k}": float(v[t]) for k, v in self.losses.items()})
                for t in range(len(self.flags))]
