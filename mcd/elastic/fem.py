"""Linear elasticity on linear tetrahedra (P1): volumes, shape-function gradients, stiffness.

Small-strain isotropic elasticity, the textbook P1 element: the displacement is linear in each
tetrahedron, so its strain is constant there and the element stiffness is
``K_e = vol_e * B_e^T D B_e`` in closed form. Global dofs are interleaved by node (dof ``3 m + c``
is component c of node m), as in scikit-fem's vector bases, so the tests compare the assembly with
scikit-fem entry by entry. M tetrahedron nodes, E tetrahedra.
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from mcd.tolerances import EPS_VOLUME

__all__ = ["lame_parameters", "tet_volumes", "tet_gradients", "stiffness_matrix", "strain"]


def lame_parameters(young: float, poisson: float) -> tuple[float, float]:
    """(lambda, mu) in Pa of Young's modulus ``young`` (Pa, > 0) and Poisson's ratio in (-1, 0.5)."""
    if not young > 0:
        raise ValueError(f"young: expected a Young's modulus > 0 (Pa), got {young!r}")
    if not -1.0 < poisson < 0.5:
        raise ValueError(f"poisson: expected a Poisson's ratio in (-1, 0.5), got {poisson!r}")
    lam = young * poisson / ((1.0 + poisson) * (1.0 - 2.0 * poisson))
    return lam, young / (2.0 * (1.0 + poisson))


def _check(nodes, tets) -> tuple[np.ndarray, np.ndarray]:
    x = np.asarray(nodes, dtype=np.float64)
    t = np.asarray(tets)
    if x.ndim != 2 or x.shape[1] != 3:
        raise ValueError(f"nodes: expected shape (M, 3), got {x.shape}")
    if t.ndim != 2 or t.shape[1] != 4 or not np.issubdtype(t.dtype, np.integer):
        raise ValueError(f"tets: expected an integer array of shape (E, 4), got {t.dtype} {t.shape}")
    if t.size and (t.min() < 0 or t.max() >= len(x)):
        raise ValueError(f"tets: node indices must lie in [0, {len(x)}), got [{t.min()}, {t.max()}]")
    return x, t.astype(np.int64, copy=False)


def _edge_matrices(x: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(E, 3, 3): columns x1 - x0, x2 - x0, x3 - x0 of every tetrahedron."""
    return np.stack([x[t[:, k]] - x[t[:, 0]] for k in (1, 2, 3)], axis=-1)


def tet_volumes(nodes, tets) -> np.ndarray:
    """(E,) signed volumes (m^3) of tets (E, 4) over nodes (M, 3); positive for right-handed order."""
    x, t = _check(nodes, tets)
    return np.linalg.det(_edge_matrices(x, t)) / 6.0


def tet_gradients(nodes, tets) -> tuple[np.ndarray, np.ndarray]:
    """(gradients (E, 4, 3) of the four shape functions, volumes (E,)) of positively oriented tets.

    Raises ValueError on a degenerate or inverted tetrahedron: its gradients do not exist.
    """
    x, t = _check(nodes, tets)
    Dm = _edge_matrices(x, t)
    vol = np.linalg.det(Dm) / 6.0
    bad = np.flatnonzero(~(vol > EPS_VOLUME))
    if len(bad):
        raise ValueError(f"tets: {len(bad)} tetrahedra are degenerate or inverted (first: tet {bad[0]}, "
                         f"volume {vol[bad[0]]:.3g} m^3); expected positive volumes")
    g = np.empty((len(t), 4, 3))
    g[:, 1:] = np.linalg.inv(Dm)            # row k of Dm^-1 is the gradient of the shape function of node k
    g[:, 0] = -g[:, 1:].sum(axis=1)
    return g, vol


def stiffness_matrix(nodes, tets, young: float, poisson: float) -> sp.csr_matrix:
    """(3M, 3M) symmetric stiffness (N/m) of linear elasticity on P1 tets, dofs interleaved by node.

    nodes: (M, 3) m; tets: (E, 4) positively oriented. The entry of nodes a, b of one tet,
    components i, j is ``vol (lambda g_ai g_bj + mu g_aj g_bi + mu delta_ij g_a . g_b)``.
    """
    x, t = _check(nodes, tets)
    lam, mu = lame_parameters(young, poisson)
    g, vol = tet_gradients(x, t)
    ke = (lam * np.einsum("eai,ebj->eaibj", g, g) + mu * np.einsum("eaj,ebi->eaibj", g, g)
          + mu * np.einsum("eak,ebk,ij->eaibj", g, g, np.eye(3)))
    ke *= vol[:, None, None, None, None]
    dof = (3 * t[:, :, None] + np.arange(3)).reshape(len(t), 12)        # (E, 12)
    rows = np.broadcast_to(dof[:, :, None], (len(t), 12, 12))
    cols = np.broadcast_to(dof[:, None, :], (len(t), 12, 12))
    n = 3 * len(x)
    K = sp.coo_matrix((ke.reshape(len(t), 12, 12).ravel(), (rows.ravel(), cols.ravel())), shape=(n, n)).tocsr()
    K.sum_duplicates()
    return K


def strain(nodes, tets, displacement) -> np.ndarray:
    """(E, 3, 3) small-strain tensor of each tet under a displacement (M, 3) of its nodes (m)."""
    g, _ = tet_gradients(nodes, tets)
    u = np.asarray(displacement, dtype=np.float64)
    t = np.asarray(tets, dtype=np.int64)
    grad = np.einsum("eai,eaj->eij", u[t], g)              # du_i / dx_j
    return 0.5 * (grad + grad.transpose(0, 2, 1))
