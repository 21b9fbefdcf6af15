"""The optimised tensors of a sequence fit (Stages 2 and 3, the PROX/POSA baselines).

Shapes: T frames, P pose joints, J optimised pose joints, S shape size.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from mcd.body.base import BodyParams

__all__ = ["SequenceVariables"]


@dataclass
class SequenceVariables:
    """transl (T, 3), orient (T, 3) and pose_sel (T, J, 3), the optimised joints pose_index (J,) of
    the P pose joints (the others fixed at pose_base (T, P, 3)); shape (S,) one row shared by the
    sequence, or (T, S) one per frame. Which of them are optimised is the caller's choice (those
    it gives the optimiser, leaves with ``requires_grad``)."""

    transl: torch.Tensor
    orient: torch.Tensor
    pose_sel: torch.Tensor
    shape: torch.Tensor
    pose_index: torch.Tensor
    pose_base: torch.Tensor

    @staticmethod
    def start(params: BodyParams, pose_index: torch.Tensor, shape: torch.Tensor | None = None,
              optimize_shape: bool = False) -> "SequenceVariables":
        """Leaves (with gradients) at BodyParams (T, ...) params for translation, orientation and the
        selected pose joints; the shape is ``shape`` ((S,) or (T, S); default params.shape), a leaf
        with gradients when ``optimize_shape``."""
        shape = params.shape if shape is None else shape
        return SequenceVariables(transl=params.transl.clone().requires_grad_(True),
                                 orient=params.global_orient.clone().requires_grad_(True),
                                 pose_sel=params.pose[:, pose_index].clone().requires_grad_(True),
                                 shape=shape.clone().requires_grad_(optimize_shape),
                                 pose_index=pose_index, pose_base=params.pose)

    def trainable(self) -> list[torch.Tensor]:
        """The motion tensors: transl, orient, pose_sel."""
        return [self.transl, self.orient, self.pose_sel]

    def grads(self) -> list[torch.Tensor | None]:
        """Gradients of the motion tensors, and of the shape when it has gradients."""
        return [x.grad for x in self.trainable() + ([self.shape] if self.shape.requires_grad else [])]

    @property
    def n_frames(self) -> int:
        return self.transl.shape[0]

    def pose(self, a: int, b: int) -> torch.Tensor:
        """(b - a, P, 3) full pose of frames a..b-1."""
        return self.pose_base[a:b].index_copy(1, self.pose_index, self.pose_sel[a:b])

    def shape_rows(self, a: int, b: int) -> torch.Tensor:
        """(b - a, S) shape of frames a..b-1."""
        return self.shape.expand(b - a, -1) if self.shape.ndim == 1 else self.shape[a:b]

    def params(self, a: int, b: int) -> BodyParams:
        """BodyParams (b - a, ...) of frames a..b-1 (graph kept)."""
        return BodyParams(shape=self.shape_rows(a, b), pose=self.pose(a, b), global_orient=self.orient[a:b],
                          transl=self.transl[a:b])
