"""DBSCAN (Ester et al. 1996) on a KD-tree, and the front-cluster selection of Stage 2.

Our own implementation (scikit-learn is not a dependency; Open3D's is
multithreaded with nondeterministic label order). Labels follow scikit-learn:
a point counts itself among its neighbours, -1 marks noise. M points.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from mcd.geometry.mesh import as_points

__all__ = ["dbscan", "ClusterSelection", "select_front_cluster"]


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


@dataclass
class ClusterSelection:
    """kept: (M,) bool points of the selected cluster; labels: (M,) int64 DBSCAN labels;
    cluster: the selected label (-1 when no cluster qualified); n_clusters: clusters found;
    distance: median distance of the kept points to the viewpoint (inf when none)."""

    kept: np.ndarray
    labels: np.ndarray
    cluster: int
    n_clusters: int
    distance: float


def select_front_cluster(points, eps: float, min_points: int, viewpoint=(0.0, 0.0, 0.0),
                         min_cluster_size: int | None = None) -> ClusterSelection:
    """Keep the dense cluster nearest the camera, dropping noise and far or small clusters.

    points: (M, 3) ray hits, same frame as viewpoint (camera frame: the origin).
    min_cluster_size: clusters with fewer points are discarded (default: min_points).
    Nearness is the cluster's median distance to the viewpoint.
    """
    p = as_points(points)
    vp = as_points(viewpoint, "viewpoint")
    if vp.shape != (3,):
        raise ValueError(f"viewpoint: expected shape (3,), got {vp.shape}")
    labels = dbscan(p, eps, min_points)
    min_size = min_points if min_cluster_size is None else min_cluster_size
    n_clusters = int(labels.max()) + 1 if len(labels) else 0
    dist = np.linalg.norm(p - vp, axis=1)
    best, best_d = -1, np.inf
    for c in range(n_clusters):
        members = labels == c
        if members.sum() >= min_size:
            d = float(np.median(dist[members]))
            if d < best_d:
                best, best_d = c, d
    kept = labels == best if best >= 0 else np.zeros(len(p), dtype=bool)
    return ClusterSelection(kept=kept, labels=labels, cluster=best, n_clusters=n_clusters, distance=best_d)
