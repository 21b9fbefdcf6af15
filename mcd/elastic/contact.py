"""A soft part pressed by a body: linear elasticity with frictionless unilateral contact.

The part's surface nodes must stay outside the body (a Signorini condition). Each solve linearises
the body surface at every candidate node (the tangent plane at its closest body point), and the
contact forces solve the linear complementarity problem

    S lam >= g,  lam >= 0,  lam . (S lam - g) = 0,   S = C K^-1 C^T,

with C the rows ``n_i^T`` of the candidate nodes' normals, K the stiffness with the fixed nodes
removed and g the normal distance each node must move. ``S`` is dense and small (one row per
candidate), solved exactly as a non-negative least-squares problem on its Cholesky factor. The
body surface is re-linearised at the new positions until no node is deeper inside it than
``ELASTIC_CONTACT_TOL``.

K is factorised once per part (SuperLU) and its inverse's columns at the contact nodes are cached
across solves, so a sequence whose body moves little pays for each node once. The stiffness is
assembled at Young's modulus 1 Pa: with the contact prescribed by the body's position the
displacement does not depend on E, and the contact force at modulus E is ``E * force``.
M tetrahedron nodes, E tetrahedra, V body vertices.
"""
from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass

import numpy as np
import scipy.linalg as sla
import scipy.optimize as so
import scipy.sparse.linalg as spla

from mcd.elastic.fem import stiffness_matrix, tet_volumes
from mcd.elastic.tetmesh import PartTetMesh
from scipy.spatial import cKDTree

from mcd.geometry.inside import InsideIndex
from mcd.geometry.mesh import as_points
from mcd.geometry.nearest import SurfaceIndex
from mcd.tolerances import ELASTIC_CONTACT_REACH, ELASTIC_CONTACT_STEP, ELASTIC_CONTACT_TOL, EPS_LENGTH

__all__ = ["ElasticPart", "ContactSolution", "BodySurface"]


class BodySurface:
    """Closest points, outward normals and signed distances (negative inside) of one posed body.

    vertices: (V, 3) m; faces: (F, 3), outward-oriented. An open body mesh is accepted: Open3D's
    signed distance then votes over ``nsamples`` rays per query.
    """

    def __init__(self, vertices, faces):
        self.surface = SurfaceIndex(vertices, faces)
        self.inside = InsideIndex(self.surface.vertices, self.surface.faces, check_closed=False)
        v, f = self.surface.vertices, self.surface.faces
        self.tree = cKDTree(v)
        # A point farther than this from every vertex is farther than `margin` from the surface.
        self.edge = float(np.linalg.norm(v[f] - v[np.roll(f, 1, axis=1)], axis=2).max()) if len(f) else 0.0

    def near(self, points: np.ndarray, margin: float) -> np.ndarray:
        """(Q,) bool: points (Q, 3) that may lie within ``margin`` (m) of the surface, or inside it
        no deeper than ``margin``; the others are farther out (or deep inside, which a body lowered
        onto a part from above never is)."""
        if not len(points):
            return np.zeros(0, dtype=bool)
        d, _ = self.tree.query(points, distance_upper_bound=margin + self.edge)
        return np.isfinite(d)

    def query(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """points (Q, 3) -> (signed distance (Q,), outward unit normal (Q, 3) of the closest body point)."""
        if not len(points):
            return np.zeros(0), np.zeros((0, 3))
        cp = self.surface.closest(points)
        d = self.inside.signed_distance(points)
        offset = points - cp.points
        norm = np.linalg.norm(offset, axis=1, keepdims=True)
        # Away from the surface the direction to the closest point is the normal of the body's
        # distance field (it also holds at edges and corners); on it, the face normal.
        along = np.where(d[:, None] < 0, -offset, offset) / np.maximum(norm, EPS_LENGTH)
        n = np.where(norm > 1e-3, along, cp.face_normals)
        return d, n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), EPS_LENGTH)


@dataclass
class ContactSolution:
    """One part's equilibrium under one body.

    displacement: (M, 3) m of every tet node (the first Ns are the part's scene vertices).
    force: (M, 3) N, the body's push on each node at Young's modulus 1 Pa (multiply by E).
    in_contact: (M,) bool, nodes carrying a contact force.
    max_penetration: deepest node inside the body after the solve (m, 0 when none).
    n_candidates: nodes linearised in the last pass. passes: linearisations used.
    converged: max_penetration <= ELASTIC_CONTACT_TOL. inverted_tets: tets the displacement inverts.
    support_force: the contacts' push on the body along the solve's ``approach`` (N at 1 Pa; 0 without
    an approach). support_stiffness: its growth per metre the body moves against ``approach`` with the
    contacts that hold (N/m at 1 Pa), the first-order model of how deep a weight sinks the body.
    """

    displacement: np.ndarray
    force: np.ndarray
    in_contact: np.ndarray
    max_penetration: float
    n_candidates: int
    passes: int
    converged: bool
    inverted_tets: int
    support_force: float = 0.0
    support_stiffness: float = 0.0


class ElasticPart:
    """One soft part: its stiffness factorised once, contact solves against posed bodies.

    mesh: the part's tetrahedra (mcd.elastic.tetmesh). fixed: (M,) bool nodes held in place (where the
    part rests on the rigid scene); at least one. poisson: Poisson's ratio of the nominal material.
    cache_bytes: memory for cached columns of K^-1 (least recently used ones are dropped).
    """

    def __init__(self, mesh: PartTetMesh, fixed, poisson: float = 0.3, cache_bytes: int = 512 * 2 ** 20):
        self.mesh = mesh
        fixed = np.asarray(fixed, dtype=bool)
        M = len(mesh.nodes)
        if fixed.shape != (M,):
            raise ValueError(f"{mesh.name}: fixed: expected shape ({M},), got {fixed.shape}")
        if not fixed.any():
            raise ValueError(f"{mesh.name}: no fixed node; a free-floating part has no equilibrium under a "
                             "body (expected the nodes where it rests on the rigid scene)")
        self.fixed = fixed
        K = stiffness_matrix(mesh.nodes, mesh.tets, 1.0, poisson)
        self.free_dofs = np.flatnonzero(~np.repeat(fixed, 3))
        self._dof_pos = np.full(3 * M, -1, dtype=np.int64)
        self._dof_pos[self.free_dofs] = np.arange(len(self.free_dofs))
        Kff = K[self.free_dofs][:, self.free_dofs].tocsc()
        # SymmetricMode with no pivoting keeps the factorisation a symmetric one (K is SPD).
        self._lu = spla.splu(Kff, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                             options=dict(SymmetricMode=True))
        self._cache: OrderedDict[int, np.ndarray] = OrderedDict()
        self._cache_cap = max(1, cache_bytes // (3 * len(self.free_dofs) * 8))
        self.candidates = np.flatnonzero(~fixed[:mesh.n_surface])

    def _columns(self, nodes: np.ndarray) -> list[np.ndarray]:
        """The (free dofs, 3) columns of K_ff^-1 at the three dofs of each (free) node."""
        # One node at a time: a column then does not depend on which others were solved with it,
        # so a solve is the same whatever the cache held before.
        for m in nodes:
            m = int(m)
            if m not in self._cache:
                rhs = np.zeros((len(self.free_dofs), 3))
                rhs[self._dof_pos[3 * m:3 * m + 3], np.arange(3)] = 1.0
                self._cache[m] = self._lu.solve(rhs)
            self._cache.move_to_end(m)
        out = [self._cache[int(m)] for m in nodes]
        while len(self._cache) > max(self._cache_cap, len(nodes)):
            self._cache.popitem(last=False)
        return out

    def _displacement(self, u_free: np.ndarray) -> np.ndarray:
        u = np.zeros(3 * len(self.mesh.nodes))
        u[self.free_dofs] = u_free
        return u.reshape(-1, 3)

    def rest(self) -> ContactSolution:
        """The part untouched: zero displacement and force."""
        M = len(self.mesh.nodes)
        return ContactSolution(np.zeros((M, 3)), np.zeros((M, 3)), np.zeros(M, dtype=bool), 0.0, 0, 0, True, 0)

    def solve(self, body: BodySurface, approach=None, step: float = ELASTIC_CONTACT_STEP, max_passes: int = 6,
              reach: float = ELASTIC_CONTACT_REACH, tol: float = ELASTIC_CONTACT_TOL) -> ContactSolution:
        """Equilibrium of the part with its free surface nodes outside ``body``.

        approach: optional (3,) direction the body came from (up, against gravity). A rest surface
        deep inside the body has no good normals (a node 10 cm inside a thigh is closest to its side),
        so the body is then lowered onto the part from ``approach`` in steps of at most ``step`` (m),
        each solve starting from the last one's contacts.
        """
        x = self.mesh.nodes
        offsets = [np.zeros(3)]
        if approach is not None:
            a = as_points(approach, "approach").reshape(3)
            a = a / max(np.linalg.norm(a), EPS_LENGTH)
            d0, _ = body.query(x[self.candidates])
            depth = float(max(0.0, -d0.min())) if len(d0) else 0.0
            k = int(np.ceil(depth / step))
            offsets = [a * depth * (1.0 - i / k) for i in range(1, k + 1)] or offsets
        up = np.zeros(3) if approach is None else a
        # Lowered from above, no node is ever deep inside the body, so far nodes need no exact query.
        margin = reach if approach is not None else np.inf
        u = np.zeros_like(x)
        cand = np.zeros(0, dtype=np.int64)
        sol = self.rest()
        for offset in offsets:
            sol, cand = self._settle(body, offset, u, cand, max_passes, reach, tol, up, margin)
            u = sol.displacement
        sol.inverted_tets = int((tet_volumes(x + u, self.mesh.tets) <= 0).sum())
        return sol

    def _query(self, body: BodySurface, points: np.ndarray, margin: float, cand: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray]:
        """(signed distance, normal) of the candidate nodes at ``points``: exact for those within
        ``margin`` of the body or already candidates (``cand``), +inf for the rest (far outside)."""
        d = np.full(len(points), np.inf)
        n = np.zeros_like(points)
        ask = body.near(points, margin)
        ask[np.searchsorted(self.candidates, cand)] = True
        d[ask], n[ask] = body.query(points[ask])
        return d, n

    def _settle(self, body: BodySurface, offset: np.ndarray, u: np.ndarray, cand: np.ndarray, max_passes: int,
                reach: float, tol: float, up: np.ndarray, margin: float) -> tuple[ContactSolution, np.ndarray]:
        """Re-linearise the body (translated by ``offset``) from displacement ``u`` until no node is inside."""
        x = self.mesh.nodes
        sol = ContactSolution(u, np.zeros_like(x), np.zeros(len(x), dtype=bool), 0.0, len(cand), 0, False, 0)
        last_n, had = np.zeros_like(x), np.zeros(len(x), dtype=bool)
        for p in range(max_passes + 1):
            d, n = self._query(body, x[self.candidates] + u[self.candidates] - offset, margin, cand)
            sol.max_penetration = float(max(0.0, -d.min())) if len(d) else 0.0
            sol.converged = sol.max_penetration <= tol
            if (p > 0 and sol.converged) or p == max_passes:
                break
            # Once a node has been a candidate it stays one: its contact may hold its neighbours out.
            cand = np.union1d(cand, self.candidates[d < reach])
            if not len(cand):
                return self.rest(), cand
            at = np.searchsorted(self.candidates, cand)
            nc = n[at]
            # A node still inside after a pass may sit in a crease of the body (between the fingers, at
            # the groin), where the closest face flips from pass to pass: push it along both normals.
            flip = had[cand] & (d[at] < -tol)
            nc[flip] += last_n[cand[flip]]
            nc /= np.maximum(np.linalg.norm(nc, axis=1, keepdims=True), EPS_LENGTH)
            last_n[cand], had[cand] = nc, True
            g = np.einsum("ij,ij->i", nc, u[cand]) - d[at]        # n . u_new >= g keeps the node outside
            cols = self._columns(cand)                             # Q blocks (free, 3)
            pos = self._dof_pos[(3 * cand[:, None] + np.arange(3)).ravel()]
            G = np.concatenate([c[pos] for c in cols], axis=1).reshape(len(cand), 3, len(cand), 3)
            S = np.einsum("ia,iajb,jb->ij", nc, G, nc)             # compliance along the normals
            lam = _lcp(S, g)
            f = lam[:, None] * nc                                  # (Q, 3) nodal forces at E = 1
            u_free = np.zeros(len(self.free_dofs))
            for c, fk in zip(cols, f):
                u_free += c @ fk
            u = self._displacement(u_free)
            force = np.zeros_like(x)
            force[cand] = f
            # The body pushes node i along n_i; moving the body by -up * ds raises g_i by -(n_i . up) ds.
            c, on = nc @ up, lam > 0
            stiff = float(c[on] @ np.linalg.solve(S[np.ix_(on, on)], c[on])) if on.any() else 0.0
            sol = ContactSolution(u, force, np.linalg.norm(force, axis=1) > 0, 0.0, len(cand), p + 1, False, 0,
                                  support_force=float(-(c @ lam)), support_stiffness=stiff)
        return sol, cand


def _lcp(S: np.ndarray, g: np.ndarray) -> np.ndarray:
    """lam >= 0 minimising 1/2 lam^T S lam - g^T lam (S symmetric positive definite): the LCP's solution."""
    if not (g > 0).any():
        return np.zeros_like(g)
    # A relative ridge keeps the factor defined when two candidates' rows are nearly parallel.
    S = S + np.eye(len(S)) * (1e-10 * np.trace(S) / len(S))
    L = sla.cholesky(S, lower=True)
    lam, _ = so.nnls(L.T, sla.solve_triangular(L, g, lower=True))
    return lam
