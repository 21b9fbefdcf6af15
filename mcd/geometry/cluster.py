"""DBSCAN (Ester et al. 1996) on a KD-tree.

Our own implementation (scikit-learn is not a dependency; Open3D's is
multithreaded with nondeterministic label order). Labels follow scikit-learn:
a point counts itself among its neighbours, -1 marks noise. M points.
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from mcd.geometry.mesh import as_points

__all__ = ["dbscan"]


def dbscan(points, eps: float, min_points: int) -> np.ndarray:
    """Density clustering.

    points: (M, 3); eps: neighbourhood radius (m); min_points: neighbours (self
    included) that make a core point. Returns (M,) int64 labels 0..C-1, ordered
    by each cluster's lowest point index (deterministic), -1 for noise. A border
    point joins the cluster of its nearest core point.
    """
    p = as_points(points)
    if p.ndim != 2:
        raise ValueError(f"points: expected shape (M, 3), got {p.shape}")
    if eps <= 0 or min_points < 1:
        raise ValueError(f"eps, min_points: expected > 0 and >= 1, got {eps}, {min_points}")
    m = len(p)
    labels = np.full(m, -1, dtype=np.int64)
    if m == 0:
        return labels
    pairs = cKDTree(p).query_pairs(eps, output_type="ndarray")
    counts = 1 + np.bincount(pairs.ravel(), minlength=m)
    core = counts >= min_points
    if not core.any():
        return labels
    both = core[pairs[:, 0]] & core[pairs[:, 1]]
    cp = pairs[both]
    graph = sp.coo_matrix((np.ones(len(cp)), (cp[:, 0], cp[:, 1])), shape=(m, m))
    _, comp = connected_components(graph, directed=False)
    core_ids = np.flatnonzero(core)
    # Relabel components by their lowest member (core_ids is ascending, so first occurrence).
    uniq, first = np.unique(comp[core_ids], return_index=True)
    rank = np.empty(len(uniq), dtype=np.int64)
    rank[np.argsort(first)] = np.arange(len(uniq))
    labels[core_ids] = rank[np.searchsorted(uniq, comp[core_ids])]
    # Border points: non-core with a core neighbour; both pair orientations.
    a = np.concatenate([pairs[:, 0], pairs[:, 1]])
    b = np.concatenate([pairs[:, 1], pairs[:, 0]])
    sel = ~core[a] & core[b]
    a, b = a[sel], b[sel]
    if len(a):
        d = np.linalg.norm(p[a] - p[b], axis=1)
        order = np.lexsort((b, d, a))  # per border point: nearest core, ties by index
        a, b = a[order], b[order]
        first_of = np.r_[True, a[1:] != a[:-1]]
        labels[a[first_of]] = labels[b[first_of]]
    return labels

