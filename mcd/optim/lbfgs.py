"""Batched L-BFGS with a strong-Wolfe line search: B independent problems, one history per row.

When B energies are independent (Stage 1's frames given the shape), each row gets its own
L-BFGS (own curvature history and strong-Wolfe step), all evaluated in one batched energy call.
A single ``torch.optim.LBFGS`` over the summed energy shares one step length and one curvature
estimate between unrelated rows and converged several times slower on Stage 1; it is kept
(:func:`shared_lbfgs`) for small coupled problems such as a shared body shape.

An energy is a callable ``energy(x_rows, rows) -> (b,)``: the energies of the b rows ``rows``
((b,) long indices into the batch) at ``x_rows`` (b, n).

Shapes: B rows (independent problems), n variables per row, m history size.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch


def _value_and_grad(energy, x: torch.Tensor, rows: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    x = x.detach().requires_grad_(True)
    with torch.enable_grad():
        f = energy(x, rows)
        (g,) = torch.autograd.grad(f.sum(), x)
    return f.detach(), g


def _cubic_min(x1, f1, g1, x2, f2, g2, lo, hi):
    """Minimiser of the cubic through (x1, f1, g1), (x2, f2, g2), clamped to [lo, hi]; midpoint if none."""
    d1 = g1 + g2 - 3 * (f1 - f2) / (x1 - x2)
    d2_sq = d1 * d1 - g1 * g2
    d2 = d2_sq.clamp(min=0).sqrt()
    m = torch.where(x1 <= x2, x2 - (x2 - x1) * ((g2 + d2 - d1) / (g2 - g1 + 2 * d2)),
                    x1 - (x1 - x2) * ((g1 + d2 - d1) / (g1 - g2 + 2 * d2)))
    ok = (d2_sq >= 0) & torch.isfinite(m)
    return torch.where(ok, torch.minimum(torch.maximum(m, lo), hi), 0.5 * (lo + hi))


def _strong_wolfe_rows(energy, x, rows, d, f0, g0, t, c1=1e-4, c2=0.9, tol_change=1e-9, max_evals=25):
    """Per-row strong-Wolfe line search (Nocedal & Wright, algorithms 3.5 and 3.6), vectorised.

    x, d, g0: (B, n); f0, t: (B,). Returns the accepted step (B,), energy (B,) and gradient (B, n).
    """
    B = x.shape[0]
    gtd0 = (g0 * d).sum(1)
    d_max = d.abs().amax(1)
    zero = torch.zeros_like(t)
    prev = [zero.clone(), f0.clone(), g0.clone(), gtd0.clone()]  # t, f, g, gtd of the previous trial
    lo = [zero.clone(), f0.clone(), g0.clone(), gtd0.clone()]
    hi = [zero.clone(), f0.clone(), g0.clone(), gtd0.clone()]
    out_t, out_f, out_g = zero.clone(), f0.clone(), g0.clone()
    phase = torch.zeros(B, dtype=torch.long)  # 0 bracketing, 1 zoom, 2 done
    trial = t.clone()

    def put(state, mask, values):
        for s_, v in zip(state, values):
            s_[mask] = v[mask]

    for k in range(max_evals):
        act = phase < 2
        if not act.any():
            break
        idx = act.nonzero()[:, 0]
        f_a, g_a = _value_and_grad(energy, x[idx] + trial[idx, None] * d[idx], rows[idx])
        f_t, g_t = f0.clone(), g0.clone()
        f_t[idx], g_t[idx] = f_a, g_a
        gtd_t = (g_t * d).sum(1)
        cur = [trial.clone(), f_t, g_t, gtd_t]
        armijo_fail = f_t > f0 + c1 * trial * gtd0
        curvature_ok = gtd_t.abs() <= -c2 * gtd0

        br = act & (phase == 0)
        to_zoom_a = br & (armijo_fail | ((k > 0) & (f_t >= prev[1])))
        accept = br & ~to_zoom_a & curvature_ok
        to_zoom_b = br & ~to_zoom_a & ~accept & (gtd_t >= 0)
        extend = br & ~to_zoom_a & ~accept & ~to_zoom_b
        put(lo, to_zoom_a, prev)
        put(hi, to_zoom_a, cur)
        put(lo, to_zoom_b, cur)
        put(hi, to_zoom_b, prev)

        zm = act & (phase == 1)
        z_hi = zm & (armijo_fail | (f_t >= lo[1]))
        z_ok = zm & ~z_hi
        z_accept = z_ok & curvature_ok
        z_swap = z_ok & ~z_accept & (gtd_t * (hi[0] - lo[0]) >= 0)
        put(hi, z_hi, cur)
        put(hi, z_swap, lo)
        put(lo, z_ok & ~z_accept, cur)

        done = accept | z_accept
        out_t[done], out_f[done], out_g[done] = trial[done], f_t[done], g_t[done]
        phase[done] = 2
        phase[to_zoom_a | to_zoom_b] = 1

        # Next trials: extrapolate while bracketing, interpolate (safeguarded) inside the bracket.
        nxt = _cubic_min(prev[0], prev[1], prev[3], trial, f_t, gtd_t,
                         trial + 0.01 * (trial - prev[0]), trial * 10)
        put(prev, extend, cur)
        trial = torch.where(extend, nxt, trial)
        zoom = phase == 1
        width = (hi[0] - lo[0]).abs()
        tiny = zoom & (width * d_max < tol_change)
        out_t[tiny], out_f[tiny], out_g[tiny] = lo[0][tiny], lo[1][tiny], lo[2][tiny]
        phase[tiny] = 2
        a, b = torch.minimum(lo[0], hi[0]), torch.maximum(lo[0], hi[0])
        inner = _cubic_min(lo[0], lo[1], lo[3], hi[0], hi[1], hi[3], a + 0.1 * width, b - 0.1 * width)
        trial = torch.where(phase == 1, inner, trial)

    # Out of evaluations: the best point known (the bracket's low end, or the last extrapolation if it descended).
    left = phase < 2
    use_lo = left & (phase == 1)
    out_t[use_lo], out_f[use_lo], out_g[use_lo] = lo[0][use_lo], lo[1][use_lo], lo[2][use_lo]
    use_prev = left & (phase == 0) & (prev[1] < f0)
    out_t[use_prev], out_f[use_prev], out_g[use_prev] = prev[0][use_prev], prev[1][use_prev], prev[2][use_prev]
    return out_t, out_f, out_g


@dataclass
class LBFGSMemory:
    """Per-row L-BFGS curvature pairs, carried from one run to the next on the same rows (a warm start).

    S, Y: (m, B, n) steps and gradient changes (newest first); rho: (m, B) 1 / (y . s), 0 in
    empty slots; gamma: (B,) initial inverse-Hessian scale.
    """

    S: torch.Tensor
    Y: torch.Tensor
    rho: torch.Tensor
    gamma: torch.Tensor

    @staticmethod
    def empty(history: int, B: int, n: int, dtype: torch.dtype) -> "LBFGSMemory":
        """No pairs yet: m = ``history`` empty slots for B rows of n variables."""
        return LBFGSMemory(torch.zeros(history, B, n, dtype=dtype), torch.zeros(history, B, n, dtype=dtype),
                           torch.zeros(history, B, dtype=dtype), torch.ones(B, dtype=dtype))

    def rows(self, idx) -> "LBFGSMemory":
        """The memory of some rows (``idx``: anything torch indexing takes on the batch dim)."""
        return LBFGSMemory(self.S[:, idx], self.Y[:, idx], self.rho[:, idx], self.gamma[idx])


@dataclass
class LBFGSResult:
    """Outcome of :func:`batched_lbfgs`.

    x: (B, n) minimisers; energy: (B,) their energies; memory: the rows' curvature pairs.
    """

    x: torch.Tensor
    energy: torch.Tensor
    memory: LBFGSMemory


def batched_lbfgs(energy, x: torch.Tensor, iterations: int, history: int, memory: LBFGSMemory | None = None,
                  tol_grad: float = 1e-7, tol_change: float = 1e-9) -> LBFGSResult:
    """Minimise B independent energies, one L-BFGS (with strong-Wolfe steps) per row.

    energy(x_rows (b, n), rows (b,) long) -> (b,) energies of those rows; x: (B, n) start.
    iterations: L-BFGS iterations (each evaluates the energy a few times in its line search);
    history: m, pairs kept per row. memory: pairs of an earlier run on the same rows (m = history,
    B rows of n variables), or None. A row stops when its gradient's largest component is below
    ``tol_grad`` or its energy or step changes by less than ``tol_change``.
    """
    if x.ndim != 2:
        raise ValueError(f"x: expected shape (B, n), got {tuple(x.shape)}")
    if int(iterations) != iterations or iterations < 0 or int(history) != history or history < 1:
        raise ValueError(f"iterations, history: expected integers >= 0 and >= 1, got {iterations}, {history}")
    B, n = x.shape
    if memory is not None and memory.S.shape != (history, B, n):
        raise ValueError(f"memory: expected pairs of shape {(history, B, n)} (m, B, n), got {tuple(memory.S.shape)}")
    x = x.detach().clone()
    rows = torch.arange(B)
    f, g = _value_and_grad(energy, x, rows)
    mem = LBFGSMemory.empty(history, B, n, x.dtype) if memory is None else memory.rows(slice(None))
    S, Y, rho, gamma = mem.S.clone(), mem.Y.clone(), mem.rho.clone(), mem.gamma.clone()
    active = g.abs().amax(1) > tol_grad
    for _ in range(iterations):
        if not active.any():
            break
        # Two-loop recursion; rows' empty history slots have rho = 0 and drop out.
        q = -g
        alpha = torch.zeros(history, B, dtype=x.dtype)
        for k in range(history):
            alpha[k] = rho[k] * (S[k] * q).sum(1)
            q = q - alpha[k, :, None] * Y[k]
        r = gamma[:, None] * q
        for k in reversed(range(history)):
            beta = rho[k] * (Y[k] * r).sum(1)
            r = r + S[k] * (alpha[k] - beta)[:, None]
        descent = (g * r).sum(1) < 0
        d = torch.where(descent[:, None], r, -g)
        have_pairs = (rho != 0).any(0)
        t0 = torch.where(have_pairs & descent, torch.ones_like(f), (1.0 / g.abs().sum(1)).clamp(max=1.0))

        idx = active.nonzero()[:, 0]
        t, f_new, g_new = _strong_wolfe_rows(energy, x[idx], rows[idx], d[idx], f[idx], g[idx], t0[idx],
                                             tol_change=tol_change)
        s = t[:, None] * d[idx]
        y = g_new - g[idx]
        ys = (y * s).sum(1)
        keep = ys > 1e-10
        sub = idx[keep]
        # Push the new pair onto the rows that have one (the others keep their history as it is).
        S[:, sub], Y[:, sub], rho[:, sub] = S[:, sub].roll(1, 0), Y[:, sub].roll(1, 0), rho[:, sub].roll(1, 0)
        S[0, sub], Y[0, sub], rho[0, sub] = s[keep], y[keep], 1.0 / ys[keep]
        gamma[sub] = ys[keep] / (y[keep] * y[keep]).sum(1)
        change = (f_new - f[idx]).abs()
        x[idx] = x[idx] + s
        f[idx], g[idx] = f_new, g_new
        still = (g_new.abs().amax(1) > tol_grad) & (change > tol_change) & (s.abs().amax(1) > tol_change)
        active[idx] = still
    return LBFGSResult(x=x, energy=f, memory=LBFGSMemory(S, Y, rho, gamma))


def shared_lbfgs(variable: torch.Tensor, energy, iterations: int, history: int) -> None:
    """torch's L-BFGS (strong Wolfe) on one shared variable (a leaf requiring grad), in place.

    energy() -> scalar energy of the current ``variable``; iterations, history as in
    :func:`batched_lbfgs`.
    """
    if not (variable.is_leaf and variable.requires_grad):
        raise ValueError("variable: expected a leaf tensor with requires_grad=True")
    opt = torch.optim.LBFGS([variable], lr=1.0, max_iter=iterations, history_size=history,
                            line_search_fn="strong_wolfe", tolerance_grad=1e-7, tolerance_change=1e-9)

    def closure():
        opt.zero_grad()
        e = energy()
        e.backward()
        return e

    opt.step(closure)


def revert_nonfinite_rows(x_before: torch.Tensor, x_after: torch.Tensor) -> tuple[torch.Tensor, np.ndarray]:
    """Undo the rows of an optimisation step that came out non-finite.

    x_before, x_after: (B, n). Returns x (B, n), ``x_after`` with those rows from ``x_before``, and
    the (B,) bool NumPy mask of the undone rows.
    """
    bad = ~torch.isfinite(x_after).all(1)
    return torch.where(bad[:, None], x_before, x_after), bad.numpy()

