"""Robust penalties of the energy terms (Geman-McClure), elementwise.

Shapes: any; they map squared residuals to penalties of the same shape.
"""
from __future__ import annotations

import torch

def geman_mcclure(sq_residual: torch.Tensor, rho: float) -> torch.Tensor:
    """Geman-McClure robustifier rho^2 r^2 / (r^2 + rho^2), elementwise.

    sq_residual: (...) squared residuals r^2 (any unit u^2); rho: scale in u.
    Behaves like r^2 for r << rho and saturates at rho^2, so outliers pull with a bounded force.
    """
    _check_rho(rho)
    return rho**2 * sq_residual / (sq_residual + rho**2)


def geman_mcclure_unscaled(sq_residual: torch.Tensor, rho: float) -> torch.Tensor:
    """Unscaled Geman-McClure r^2 / (r^2 + rho^2) in [0, 1), elementwise (3D contact terms)."""
    _check_rho(rho)
    return sq_residual / (sq_residual + rho**2)


def _check_rho(rho: float) -> None:
    if not rho > 0:
        raise ValueError(f"rho: expected a positive robustifier scale, got {rho}")
