"""The body-vertex / scene-target rows of Stage 2's contact terms E_obs and E_un.

Shapes: T frames, M rows of a sequence (sorted by frame).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from mcd.stages.raycast_contacts import FrameHits

__all__ = ["ContactPairs", "contact_pairs"]


@dataclass
class ContactPairs:
    """Rows (body vertex of a frame, scene target), sorted by frame.

    frame, vertex: (M,) long; target: (M, 3); splits: (T+1,) rows of frame t are splits[t]:splits[t+1];
    normal: (M, 3) target surface normals when the residual is point-to-plane, else None.
    """

    frame: torch.Tensor
    vertex: torch.Tensor
    target: torch.Tensor
    splits: np.ndarray
    normal: torch.Tensor | None = None

    @staticmethod
    def build(per_frame: list[tuple[np.ndarray, np.ndarray]], dtype) -> "ContactPairs":
        """Rows of T frames from per-frame ((R_t,) vertex ids, (R_t, 3) targets)."""
        frame = np.concatenate([np.full(len(v), t, np.int64) for t, (v, _) in enumerate(per_frame)])
        vertex = np.concatenate([v for v, _ in per_frame]).astype(np.int64)
        target = np.concatenate([p for _, p in per_frame]).reshape(-1, 3)
        splits = np.r_[0, np.cumsum([len(v) for v, _ in per_frame])].astype(np.int64)
        return ContactPairs(torch.as_tensor(frame), torch.as_tensor(vertex), torch.as_tensor(target, dtype=dtype), splits)

    def rows(self, a: int, b: int) -> slice:
        """The rows of frames a..b-1."""
        return slice(int(self.splits[a]), int(self.splits[b]))


def contact_pairs(hits: list[FrameHits], probs: np.ndarray, threshold: float, dtype) -> tuple[ContactPairs, ContactPairs]:
    """E_obs pairs (vertex, its hit) and E_un rows (the other contacts) of the usable frames."""
    obs, un = [], []
    for t, h in enumerate(hits):
        if not h.usable:
            obs.append((np.zeros(0, np.int64), np.zeros((0, 3))))
            un.append((np.zeros(0, np.int64), np.zeros((0, 3))))
            continue
        obs.append((h.vertex_ids, h.points))
        others = np.setdiff1d(np.flatnonzero(probs[t] >= threshold), h.vertex_ids)
        un.append((others, np.zeros((len(others), 3))))
    return ContactPairs.build(obs, dtype), ContactPairs.build(un, dtype)
