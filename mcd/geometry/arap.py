"""As-rigid-as-possible surface deformation (Sorkine & Alexa 2007), cotangent weights.

Solved only on the movable region: unknowns are the movable vertices that are
not handles; handles sit at their targets; every other vertex stays at rest.
The linear system lives on a sub-mesh (the faces around the movable region and
its one-ring of fixed vertices, whose rotations enter the right-hand side), is
factorised once per (mesh, movable set, handle set) with SuperLU, and reused
over the local-global iterations and over calls with new handle targets.

Cotangent weights w_ij = (cot a + cot b) / 2, negative ones clamped to zero as
Open3D does (keeps the system an M-matrix on obtuse triangulations). Clean the
mesh first (:func:`mcd.geometry.mesh.clean_mesh`): degenerate triangles raise.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from scipy.sparse.csgraph import connected_components

from mcd.geometry.mesh import check_mesh, submesh
from mcd.tolerances import ARAP_ENERGY_RTOL, EPS_AREA

__all__ = ["ArapDiagnostics", "ArapResult", "ArapSolver", "arap_deform", "cotangent_weights"]


def cotangent_weights(vertices: np.ndarray, faces: np.ndarray, min_weight: float = 0.0) -> sp.csr_matrix:
    """Symmetric (N, N) CSR of w_ij = (cot a_ij + cot b_ij) / 2 over mesh edges.

    vertices: (N, 3); faces: (F, 3). Weights below min_weight are raised to it.
    Raises ValueError on degenerate triangles (area below EPS_AREA).
    """
    v, f = check_mesh(vertices, faces)
    rows, cols, vals = [], [], []
    for c, (a, b) in ((0, (1, 2)), (1, (2, 0)), (2, (0, 1))):  # corner c opposite edge (a, b)
        ea = v[f[:, a]] - v[f[:, c]]
        eb = v[f[:, b]] - v[f[:, c]]
        cross = np.linalg.norm(np.cross(ea, eb), axis=1)
        if (0.5 * cross < EPS_AREA).any():
            n_bad = int((0.5 * cross < EPS_AREA).sum())
            raise ValueError(
                f"faces: {n_bad} degenerate triangles (area < {EPS_AREA} m^2); run clean_mesh first")
        cot = np.einsum("ij,ij->i", ea, eb) / cross
        rows += [f[:, a], f[:, b]]
        cols += [f[:, b], f[:, a]]
        vals += [0.5 * cot, 0.5 * cot]
    W = sp.coo_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                      shape=(len(v), len(v))).tocsr()  # sums the two triangles of each edge
    W.data = np.maximum(W.data, min_weight)
    W.eliminate_zeros()
    return W


@dataclass
class ArapDiagnostics:
    """iterations: local-global iterations run; energy_history: (iterations,) ARAP energy
    after each global step (non-increasing); converged: the relative energy change fell
    below tol (or the energy reached round-off level); n_free, n_handles: unknown and constrained movable
    vertices; n_cells: vertices whose rotations are fitted; n_submesh_vertices: size of
    the sub-mesh the solver touches."""

    iterations: int
    energy_history: np.ndarray
    converged: bool
    n_free: int
    n_handles: int
    n_cells: int
    n_submesh_vertices: int


@dataclass
class ArapResult:
    """vertices: (N, 3) deformed mesh over the full topology; diagnostics: ArapDiagnostics."""

    vertices: np.ndarray
    diagnostics: ArapDiagnostics


def _rotations(S: np.ndarray) -> np.ndarray:
    """(C, 3, 3) covariances sum w e0 e1^T -> rotations R with e1 ~ R e0 (det +1)."""
    U, _, Vt = np.linalg.svd(S)
    R = np.swapaxes(Vt, -1, -2) @ np.swapaxes(U, -1, -2)
    flip = np.linalg.det(R) < 0
    if flip.any():  # reflect the axis of the smallest singular value
        Vf = np.swapaxes(Vt[flip], -1, -2).copy()
        Vf[..., :, 2] *= -1
        R[flip] = Vf @ np.swapaxes(U[flip], -1, -2)
    return R


class ArapSolver:
    """A prefactorised ARAP problem; call :meth:`solve` with handle targets.

    vertices: (N, 3) rest mesh; faces: (F, 3) clean triangles.
    movable: (N,) bool, or indices, of the vertices allowed to move.
    handle_ids: (H,) int, distinct, all inside ``movable``.
    """

    def __init__(self, vertices, faces, movable, handle_ids, min_weight: float = 0.0):
        v, f = check_mesh(vertices, faces)
        n = len(v)
        mov = np.asarray(movable)
        if mov.dtype == bool:
            if mov.shape != (n,):
                raise ValueError(f"movable: expected a ({n},) bool mask or indices, got shape {mov.shape}")
        else:
            idx = mov.astype(np.int64).ravel()
            if idx.size and (idx.min() < 0 or idx.max() >= n):
                raise ValueError(f"movable: indices must lie in [0, {n})")
            mov = np.zeros(n, dtype=bool)
            mov[idx] = True
        handles = np.asarray(handle_ids, dtype=np.int64).ravel()
        if len(np.unique(handles)) != len(handles):
            raise ValueError("handle_ids: contain duplicates")
        if handles.size and (handles.min() < 0 or handles.max() >= n):
            raise ValueError(f"handle_ids: indices must lie in [0, {n})")
        if not mov[handles].all():
            raise ValueError(f"handle_ids: {int((~mov[handles]).sum())} handles lie outside the movable set")
        self.rest = v
        self.n_vertices = n
        self.handle_ids = handles

        # Cells whose rotation matters: movable vertices and their fixed one-ring.
        cells = np.zeros(n, dtype=bool)
        cells[f[mov[f].any(axis=1)].ravel()] = True
        cells |= mov
        sub = submesh(v, f, cells[f].any(axis=1))  # complete one-rings of every cell
        self.sub_ids = sub.vertex_ids
        loc = np.full(n, -1, dtype=np.int64)
        loc[sub.vertex_ids] = np.arange(len(sub.vertex_ids))
        W = cotangent_weights(sub.vertices, sub.faces, min_weight).tocoo() if len(sub.faces) else \
            sp.coo_matrix((len(sub.vertex_ids),) * 2)
        m = len(sub.vertex_ids)

        is_handle = np.zeros(m, dtype=bool)
        is_handle[loc[handles]] = True
        is_free = np.zeros(m, dtype=bool)
        is_free[loc[np.flatnonzero(mov)]] = True
        is_free &= ~is_handle
        degree = np.asarray(sp.csr_matrix(W).sum(axis=1)).ravel()
        is_free &= degree > 0  # a movable vertex with no positive weight has nothing to follow: stays
        is_cell = np.zeros(m, dtype=bool)
        is_cell[loc[np.flatnonzero(cells)]] = True

        self.free = np.flatnonzero(is_free)  # local indices
        self.known = np.flatnonzero(~is_free)
        self.handle_loc = loc[handles]
        self.sub_rest = sub.vertices
        self.n_cells = int(is_cell.sum())

        # Cell edges (i in cells, j any neighbour) with rest edge vectors and weights.
        keep = is_cell[W.row]
        self.ei, self.ej, self.w = W.row[keep], W.col[keep], W.data[keep]
        self.e0 = sub.vertices[self.ei] - sub.vertices[self.ej]
        cell_of = np.full(m, -1, dtype=np.int64)
        cell_of[is_cell] = np.arange(self.n_cells)
        self.cell_i = cell_of[self.ei]
        n_e = len(self.ei)
        # S_i = sum_j w_ij e0 e1^T as one sparse product per iteration.
        self.C = sp.csr_matrix((self.w, (cell_of[self.ei], np.arange(n_e))), shape=(self.n_cells, n_e))
        # b_i = sum_j w_ij / 2 (R_i + R_j) e0_ij for free i.
        free_of = np.full(m, -1, dtype=np.int64)
        free_of[self.free] = np.arange(len(self.free))
        fe = np.flatnonzero(is_free[self.ei])
        # Gathers of the right-hand side, precomputed: rotations of both edge ends, rest edges.
        self.rhs_cells = (cell_of[self.ei[fe]], cell_of[self.ej[fe]])
        self.rhs_e0 = self.e0[fe]
        self.B = sp.csr_matrix((0.5 * self.w[fe], (free_of[self.ei[fe]], np.arange(len(fe)))),
                               shape=(len(self.free), len(fe)))

        L = (sp.diags(degree) - sp.csr_matrix(W)).tocsr()
        self.L_fk = L[self.free][:, self.known].tocsr()
        L_ff = L[self.free][:, self.free].tocsc()
        # Each connected part of the free set needs a weighted edge to a known vertex, else the
        # system is singular (round-off can hide that from the factorisation).
        _, comp = connected_components(L_ff, directed=False)
        anchored = np.zeros(comp.max() + 1 if len(comp) else 0, dtype=bool)
        anchored[comp[np.diff(self.L_fk.indptr) > 0]] = True
        if not anchored.all():
            raise ValueError(
                f"ARAP system is singular: {int((~anchored).sum())} connected part(s) of the movable region "
                "touch no fixed or handle vertex")
        # L_ff is symmetric positive definite: a symmetric ordering without pivoting is
        # exact and about 20x faster than SuperLU's default partial pivoting.
        self.lu = spla.splu(L_ff, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                            options={"SymmetricMode": True}) if len(self.free) else None
        # Energy scale of the rest shape: an energy this small relative to it is round-off.
        rest_energy = float(np.sum(self.w * np.einsum("ea,ea->e", self.e0, self.e0)))
        self.energy_floor = np.finfo(np.float64).eps * rest_energy

    def _energy(self, X: np.ndarray, R: np.ndarray) -> float:
        e1 = X[self.ei] - X[self.ej]
        r = e1 - np.einsum("eab,eb->ea", R[self.cell_i], self.e0)
        return float(np.sum(self.w * np.einsum("ea,ea->e", r, r)))

    def solve(self, handle_targets, iterations: int = 10, tol: float = ARAP_ENERGY_RTOL,
              initial=None) -> ArapResult:
        """Deform with handles at handle_targets (H, 3).

        iterations: maximum local-global iterations; tol: stop when the relative energy
        decrease falls below it. initial: optional (N, 3) warm start (e.g. the previous
        deformation); by default the rest mesh, so the first rotations are identities
        as in Open3D. Raises FloatingPointError if the solve produces non-finite values.
        """
        targets = np.asarray(handle_targets, dtype=np.float64)
        if targets.shape != (len(self.handle_ids), 3):
            raise ValueError(
                f"handle_targets: expected shape ({len(self.handle_ids)}, 3), got {targets.shape}")
        if not np.isfinite(targets).all():
            raise ValueError("handle_targets: contain non-finite values")
        if iterations < 1:
            raise ValueError(f"iterations: expected >= 1, got {iterations}")
        X = self.sub_rest.copy()
        if initial is not None:
            init = np.asarray(initial, dtype=np.float64)
            if init.shape != (self.n_vertices, 3):
                raise ValueError(f"initial: expected shape ({self.n_vertices}, 3), got {init.shape}")
            X[self.free] = init[self.sub_ids[self.free]]
            X[self.handle_loc] = targets  # rotations of the first step see the current handles
        known_pos = self.sub_rest[self.known].copy()
        known_pos[np.searchsorted(self.known, self.handle_loc)] = targets
        rhs_known = self.L_fk @ known_pos

        history: list[float] = []
        converged = False
        for it in range(iterations):
            e1 = X[self.ei] - X[self.ej]
            S = (self.C @ (self.e0[:, :, None] * e1[:, None, :]).reshape(-1, 9)).reshape(-1, 3, 3)
            R = _rotations(S)
            X[self.known] = known_pos
            if self.lu is not None:
                ci, cj = self.rhs_cells
                b = self.B @ np.einsum("eab,eb->ea", R[ci] + R[cj], self.rhs_e0)
                X[self.free] = self.lu.solve(b - rhs_known)
            energy = self._energy(X, R)
            if not (np.isfinite(energy) and np.isfinite(X).all()):
                raise FloatingPointError(f"ARAP produced non-finite values at iteration {it + 1}")
            history.append(energy)
            prev = history[-2] if len(history) > 1 else None
            if energy <= self.energy_floor or (prev is not None and abs(prev - energy) <= tol * prev):
                converged = True
                break

        out = self.rest.copy()
        out[self.sub_ids] = X
        return ArapResult(vertices=out, diagnostics=ArapDiagnostics(
            iterations=len(history), energy_history=np.asarray(history), converged=converged,
            n_free=len(self.free), n_handles=len(self.handle_ids), n_cells=self.n_cells,
            n_submesh_vertices=len(self.sub_ids)))


def arap_deform(vertices, faces, movable, handle_ids, handle_targets, iterations: int = 10,
                tol: float = ARAP_ENERGY_RTOL, initial=None) -> ArapResult:
    """One-shot ARAP: build an :class:`ArapSolver` and solve once.

    vertices: (N, 3) rest; faces: (F, 3); movable: (N,) bool or indices; handle_ids: (H,);
    handle_targets: (H, 3). Vertices outside ``movable`` never move.
    """
    return ArapSolver(vertices, faces, movable, handle_ids).solve(handle_targets, iterations, tol, initial)
