"""The example method: MoCapDeform's Stage 1, then each frame's root translation averaged with its
neighbours' (a centred moving average), a stand-in for a method of one's own.

It follows the plug-in protocol of docs/methods.md: ``fit(inputs, config, seed) -> MethodEstimate``,
registered as the entry point ``my_method`` in this package's pyproject.toml.
"""
from __future__ import annotations

import torch

from mcd.methods import MethodEstimate, MethodInputs
from mcd.pipeline import FitConfig
from mcd.stages.stage1 import fit_stage1

#: Frames on either side averaged into each frame's translation.
WINDOW = 1


def smooth(values: torch.Tensor, window: int) -> torch.Tensor:
    """(T, D) centred moving average over up to 2 * window + 1 frames (fewer at the ends)."""
    if values.ndim != 2 or window < 0:
        raise ValueError(f"smooth: expected (T, D) values and window >= 0, got {tuple(values.shape)}, {window}")
    T = values.shape[0]
    return torch.stack([values[max(0, t - window):t + window + 1].mean(0) for t in range(T)])


def fit(inputs: MethodInputs, config: FitConfig, seed: int) -> MethodEstimate:
    """Stage 1 under ``config.stage1`` on ``inputs.body_model``, translations smoothed over time.

    seed: unused, nothing here is random (mcd has seeded torch and NumPy with it already).
    """
    s1 = fit_stage1(inputs.keypoints, inputs.K, inputs.dist, inputs.image_size, inputs.body_model, config.stage1)
    reports = s1.frame_reports()
    return MethodEstimate(body=s1.params.replace(transl=smooth(s1.params.transl, WINDOW)),
                          flags=[r.flags for r in reports], losses=[r.losses for r in reports])
