"""The POSA baseline: PROX's optimisation with the contact candidates of a body-centric estimator.

POSA (Hassan et al. 2021) predicts per-vertex contact probabilities on the body from its pose
(a cVAE whose weights are licensed); the body then sits in the scene through PROX-style
penetration and contact terms. Here the probabilities come from ``mcd.contacts`` (the default
estimator, or any other) and the vertices at probability >= ``contact_threshold`` of each frame
replace PROX's fixed body parts (:mod:`mcd.baselines.prox`). Shapes: T frames, V body vertices.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np
import torch

from mcd.baselines.config import BaselineConfig
from mcd.baselines.prox import BaselineResult, fit_baseline
from mcd.baselines.scene import BaselineScene
from mcd.body import BodyModel, BodyParams
from mcd.config import bounds
from mcd.io.structures import SceneMesh

__all__ = ["PosaConfig", "posa_contact_sets", "run_posa"]


@dataclass(frozen=True)
class PosaConfig(BaselineConfig):
    """POSA settings: :class:`~mcd.baselines.prox.BaselineConfig` plus contact_threshold, the
    probability at or above which a vertex is a contact candidate (0.5, POSA's)."""

    method: ClassVar[str] = "posa"
    contact_threshold: float = field(default=0.5, metadata=bounds(0.0, 1.0, lo_open=True))


def posa_contact_sets(contact_probs, threshold: float = 0.5) -> np.ndarray:
    """(T, V) bool candidates: contact_probs (T, V) in [0, 1] at or above ``threshold``."""
    p = np.asarray(contact_probs.detach().cpu() if isinstance(contact_probs, torch.Tensor) else contact_probs)
    if p.ndim != 2 or p.dtype.kind not in "fiub":
        raise ValueError(f"contact_probs: expected a numeric (T, V) array, got shape {p.shape} dtype {p.dtype}")
    p = p.astype(np.float64)
    if not np.isfinite(p).all() or p.min(initial=0.0) < 0 or p.max(initial=0.0) > 1:
        raise ValueError("contact_probs: expected finite probabilities in [0, 1]")
    return p >= threshold


def run_posa(
    stage1_params: BodyParams,
    keypoints,
    contact_probs,
    scene_cam: SceneMesh,
    K,
    dist,
    body_model: BodyModel,
    config: PosaConfig | None = None,
    scene: BaselineScene | None = None,
    frame_gaps: np.ndarray | None = None,
) -> BaselineResult:
    """The POSA baseline on T frames.

    contact_probs: (T, V) per-vertex contact probabilities of the Stage-1 bodies (``mcd.contacts``,
    on body_model's V vertices). The other arguments as :func:`mcd.baselines.prox.fit_baseline`.
    """
    cfg = PosaConfig() if config is None else config
    if not isinstance(cfg, PosaConfig):
        raise TypeError(f"config: expected a PosaConfig, got {type(cfg).__name__}")
    sets = posa_contact_sets(contact_probs, cfg.contact_threshold)
    return fit_baseline(stage1_params, keypoints, scene_cam, K, dist, body_model, sets, cfg, scene, frame_gaps)
