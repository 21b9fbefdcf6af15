"""Which scene vertices may deform (paper section 3.4.1: sofa, bed and the like are non-rigid).

The paper segments the scan with VMNet; here the scene description carries the
labels. Stage 3 asks a :class:`DeformableSegmenter` for a per-vertex mask, so a
learned 3D segmenter can replace :class:`LabelSegmenter` without touching the
stage. N scene vertices.
"""
from __future__ import annotations

import fnmatch
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from mcd.io.structures import SceneMesh

__all__ = ["DeformableSegmenter", "LabelSegmenter", "deformable_mask"]


@runtime_checkable
class DeformableSegmenter(Protocol):
    """Anything that marks the soft vertices of a scene mesh."""

    def deformable_mask(self, scene: SceneMesh) -> np.ndarray:
        """(N,) bool, True on vertices of non-rigid objects."""
        ...


@dataclass(frozen=True)
class LabelSegmenter:
    """Deformable parts from the scene's own semantics.

    deformable_labels: None reads ``SceneMesh.deformable`` (the generator's and the dataset's
    per-vertex flags); otherwise a tuple of case-insensitive shell patterns matched against
    ``SceneMesh.label_names`` (e.g. ``("sofa_seat*", "bed*")``) — a vertex is deformable when
    its label matches any pattern, whatever its flag says.
    """

    deformable_labels: tuple[str, ...] | None = None

    def __post_init__(self):
        labels = self.deformable_labels
        if labels is not None and (isinstance(labels, str) or not all(isinstance(p, str) for p in labels)):
            raise TypeError(f"deformable_labels: expected None or a tuple of label patterns, got {labels!r}")
        if labels is not None:
            object.__setattr__(self, "deformable_labels", tuple(labels))

    def deformable_mask(self, scene: SceneMesh) -> np.ndarray:
        n = len(scene.vertices)
        if self.deformable_labels is None:
            mask = np.asarray(scene.deformable)
            if mask.shape != (n,):
                raise ValueError(f"scene.deformable: expected shape ({n},), got {mask.shape}")
            return mask.astype(bool)
        labels = np.asarray(scene.labels)
        if labels.shape != (n,):
            raise ValueError(f"scene.labels: expected shape ({n},), got {labels.shape}")
        soft = np.array([any(fnmatch.fnmatch(name.lower(), p.lower()) for p in self.deformable_labels)
                         for name in scene.label_names], dtype=bool)
        if labels.size and (labels.min() < 0 or labels.max() >= len(soft)):
            raise ValueError(f"scene.labels: expected indices into {len(soft)} label_names, "
                             f"got range [{labels.min()}, {labels.max()}]")
        return soft[labels] if len(soft) else np.zeros(n, dtype=bool)


def deformable_mask(scene: SceneMesh, segmenter: DeformableSegmenter | None = None) -> np.ndarray:
    """(N,) bool deformable vertices of ``scene`` from ``segmenter`` (default: the scene's flags),
    checked for shape and type so a faulty segmenter fails here, not inside ARAP."""
    if not isinstance(scene, SceneMesh):
        raise TypeError(f"scene: expected a SceneMesh, got {type(scene).__name__}")
    segmenter = LabelSegmenter() if segmenter is None else segmenter
    if not isinstance(segmenter, DeformableSegmenter):
        raise TypeError(f"segmenter: expected an object with deformable_mask(scene), got {type(segmenter).__name__}")
    mask = np.asarray(segmenter.deformable_mask(scene))
    n = len(scene.vertices)
    if mask.shape != (n,) or mask.dtype != bool:
        raise ValueError(f"{type(segmenter).__name__}.deformable_mask: expected a ({n},) bool array, "
                         f"got shape {mask.shape} dtype {mask.dtype}")
    return mask
