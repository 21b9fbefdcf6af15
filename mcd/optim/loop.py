"""The chunked Adam loop of Stages 2 and 3 and the PROX/POSA baselines.

An energy over T frames is a sum of per-frame terms, evaluated on at most ``chunk_frames``
frames at a time (the body model's memory grows with the batch), plus terms coupling the frames
(temporal smoothness), evaluated once on the whole sequence. Each part is back-propagated on its
own, so gradients accumulate to those of the whole energy while only one chunk's graph is alive.
"""
from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
import torch

__all__ = ["chunked_adam", "check_finite", "constant_rate", "milestone_scheduler"]

#: (optimizer) -> learning-rate scheduler stepped once per iteration.
Schedule = Callable[[torch.optim.Optimizer], torch.optim.lr_scheduler.LRScheduler]


def milestone_scheduler(milestones: Sequence[float], gamma: float, iterations: int) -> Schedule:
    """Step decay: the rate is multiplied by gamma at each fraction of ``milestones`` of the iterations."""
    steps = sorted({max(1, int(round(m * iterations))) for m in milestones})
    return lambda opt: torch.optim.lr_scheduler.MultiStepLR(opt, milestones=steps, gamma=gamma)


def constant_rate(opt: torch.optim.Optimizer) -> torch.optim.lr_scheduler.LRScheduler:
    """No decay: every iteration at the groups' rates."""
    return torch.optim.lr_scheduler.LambdaLR(opt, lambda _: 1.0)


def check_finite(loss: torch.Tensor, what: str, iteration: int) -> None:
    """Raise FloatingPointError naming ``what`` when the loss is not finite."""
    if not torch.isfinite(loss).all():
        raise FloatingPointError(f"{what}: non-finite energy at iteration {iteration}; the optimisation diverged "
                                 "(inputs were finite)")


def chunked_adam(
    groups: list[dict],
    iterations: int,
    schedule: Schedule,
    n_frames: int,
    chunk_frames: int,
    chunk_loss: Callable[[int, int, int], torch.Tensor],
    sequence_loss: Callable[[int], torch.Tensor] | None = None,
    before_iteration: Callable[[int], None] | None = None,
    after_step: Callable[[int], None] | None = None,
    what: str = "fit",
) -> np.ndarray:
    """Adam on the parameter groups (``torch.optim.Adam``'s format); returns the (iterations,)
    energy of each iteration, before its step.

    chunk_loss(a, b, it): scalar energy of frames a..b-1 at iteration it, for chunks of at most
    ``chunk_frames`` of the n_frames frames; sequence_loss(it): scalar energy of the terms coupling
    frames, or None. before_iteration(it) runs before the energy (scene updates, re-queried
    targets); after_step(it) after the optimiser and scheduler steps (clamping to bounds).
    A non-finite energy raises FloatingPointError naming ``what``.
    """
    if chunk_frames < 1:
        raise ValueError(f"chunk_frames: expected >= 1, got {chunk_frames}")
    opt = torch.optim.Adam(groups)
    sched = schedule(opt)
    history = np.zeros(iterations)
    for it in range(iterations):
        if before_iteration is not None:
            before_iteration(it)
        opt.zero_grad(set_to_none=True)
        total = 0.0
        for a in range(0, n_frames, chunk_frames):
            loss = chunk_loss(a, min(n_frames, a + chunk_frames), it)
            check_finite(loss, what, it)
            loss.backward()
            total += float(loss.detach())
        if sequence_loss is not None:
            loss = sequence_loss(it)
            check_finite(loss, what, it)
            loss.backward()
            total += float(loss.detach())
        opt.step()
        sched.step()
        if after_step is not None:
            after_step(it)
        history[it] = total
    return history
