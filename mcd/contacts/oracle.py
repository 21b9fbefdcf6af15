"""Oracle contact estimators for ablations and stress tests: ground truth, and ground truth degraded.

Shapes: T frames, V body vertices.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from mcd.config import DictConfig, bounds
from mcd.contacts.base import ContactEstimator, body_vertices, unit_gravity
from mcd.geometry.mesh import k_ring, vertex_adjacency


def _check_gt(gt_contacts) -> np.ndarray:
    gt = np.asarray(gt_contacts.detach().cpu() if isinstance(gt_contacts, torch.Tensor) else gt_contacts)
    if gt.ndim != 2 or gt.dtype != bool:
        raise ValueError(f"gt_contacts: expected a (T, V) bool array, got shape {gt.shape} dtype {gt.dtype}")
    return gt


class OracleContactEstimator(ContactEstimator):
    """Returns the ground-truth contacts (T, V) bool as probabilities 0 / 1.

    ``estimate`` checks that the bodies are the T frames of the ground truth (B = T, same V).
    """

    def __init__(self, gt_contacts):
        self.labels = _check_gt(gt_contacts)
        self.num_vertices = self.labels.shape[1]

    def estimate(self, body, gravity_dir) -> torch.Tensor:
        v = body_vertices(body, self.num_vertices)
        unit_gravity(gravity_dir, v.dtype)
        if v.shape[0] != len(self.labels):
            raise ValueError(f"body: expected the ground truth's {len(self.labels)} frames, got {v.shape[0]}")
        return torch.as_tensor(self._labels(), dtype=torch.float32)

    def _labels(self) -> np.ndarray:
        return self.labels


@dataclass(frozen=True)
class NoisyOracleConfig(DictConfig):
    """Degradations of the ground truth, applied in this order.

    dilation: grow each frame's contact set by this many rings of mesh neighbours.
    erosion: then shrink it by this many rings. flip_rate: then flip each vertex's label
    independently with this probability. seed: the flips' random stream.
    """

    flip_rate: float = field(default=0.0, metadata=bounds(0.0, 1.0))
    dilation: int = field(default=0, metadata=bounds(0))
    erosion: int = field(default=0, metadata=bounds(0))
    seed: int = field(default=0, metadata=bounds(0))


def grow_contacts(labels: np.ndarray, faces: np.ndarray, rings: int) -> np.ndarray:
    """(T, V) bool contact sets grown by ``rings`` rings of mesh neighbours (faces: (F, 3))."""
    adjacency = vertex_adjacency(faces, labels.shape[1])
    return np.stack([k_ring(faces, frame, rings, adjacency) for frame in labels])


def shrink_contacts(labels: np.ndarray, faces: np.ndarray, rings: int) -> np.ndarray:
    """(T, V) bool contact sets shrunk by ``rings`` rings: the complement grown, complemented."""
    return ~grow_contacts(~labels, faces, rings)


class NoisyOracleContactEstimator(OracleContactEstimator):
    """Ground-truth contacts dilated, eroded and randomly flipped (deterministic for a seed).

    gt_contacts: (T, V) bool; faces: (F, 3) of the body mesh (for the mesh neighbourhoods).
    """

    def __init__(self, gt_contacts, faces, config: NoisyOracleConfig | None = None):
        super().__init__(gt_contacts)
        self.config = config or NoisyOracleConfig()
        if not isinstance(self.config, NoisyOracleConfig):
            raise TypeError(f"config: expected a NoisyOracleConfig, got {type(self.config).__name__}")
        f = np.asarray(faces.detach().cpu() if isinstance(faces, torch.Tensor) else faces)
        if f.ndim != 2 or f.shape[1] != 3 or f.size == 0 or f.max() >= self.num_vertices or f.min() < 0:
            raise ValueError(f"faces: expected (F, 3) indices into {self.num_vertices} vertices, got shape {f.shape}")
        labels = self.labels
        if self.config.dilation:
            labels = grow_contacts(labels, f, self.config.dilation)
        if self.config.erosion:
            labels = shrink_contacts(labels, f, self.config.erosion)
        flips = np.random.default_rng(self.config.seed).random(labels.shape) < self.config.flip_rate
        self.degraded = labels ^ flips

    def _labels(self) -> np.ndarray:
        return self.degraded
