"""A wrong Stage-1 start on purpose: the bodies every later stage and baseline starts from, turned
and moved (``FitConfig.init_perturbation``; the ``init_rotation`` / ``init_translation`` stress axes).

Shapes: T frames.
"""
from __future__ import annotations

import math
import zlib
from dataclasses import dataclass, field

import numpy as np
import roma
import torch

from mcd.body import BodyParams
from mcd.config import DictConfig, bounds

__all__ = ["InitPerturbation", "perturb_start_params", "start_rng"]


@dataclass(frozen=True)
class InitPerturbation(DictConfig):
    """The Stage-1 bodies turned by ``rotation_deg`` about their root joint and moved by
    ``translation_m``, about one random axis and along one random direction per sequence drawn
    from ``seed`` and the sequence's name (:func:`start_rng`). Zero (the default) changes nothing."""

    rotation_deg: float = field(default=0.0, metadata=bounds(0.0, 180.0))
    translation_m: float = field(default=0.0, metadata=bounds(0.0, 10.0))
    seed: int = 0

    @property
    def active(self) -> bool:
        return self.rotation_deg > 0 or self.translation_m > 0


def start_rng(seed: int, sequence: str) -> np.random.Generator:
    """The random stream of one sequence's start perturbation (the same for every method)."""
    return np.random.default_rng([int(seed), zlib.crc32(b"init"), zlib.crc32(sequence.encode())])


def perturb_start_params(params: BodyParams, rotation_deg: float, translation_m: float,
                         rng: np.random.Generator) -> BodyParams:
    """Bodies (T frames) turned by ``rotation_deg`` about their root joint and moved by ``translation_m``.

    One random rotation axis and one random direction for all T frames (a wrong start of the
    sequence, not per-frame jitter). The models rotate about the root joint, so the turn changes
    only ``global_orient``.
    """
    if not (rotation_deg >= 0 and translation_m >= 0):
        raise ValueError(f"rotation_deg, translation_m: expected >= 0, got {rotation_deg}, {translation_m}")
    axis = rng.standard_normal(3)
    direction = rng.standard_normal(3)
    axis /= np.linalg.norm(axis)
    direction /= np.linalg.norm(direction)
    dt = params.global_orient.dtype
    delta = roma.rotvec_to_rotmat(torch.as_tensor(axis * math.radians(rotation_deg), dtype=dt))
    orient = roma.rotmat_to_rotvec(delta @ roma.rotvec_to_rotmat(params.global_orient))
    transl = params.transl + torch.as_tensor(direction * translation_m, dtype=params.transl.dtype)
    return params.replace(global_orient=orient, transl=transl)
