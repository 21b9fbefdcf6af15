"""Nearest-neighbour queries: a KD-tree over points, and closest points on a mesh surface.

Indices are built once (per scene mesh) and queried many times; queries take
NumPy or torch (detached: gather the returned indices from a tensor to keep
gradients). Q query points.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d
from scipy.spatial import cKDTree

from mcd.geometry.mesh import as_points, check_mesh
from mcd.geometry.raycast import build_o3d_scene

__all__ = ["NearestResult", "PointIndex", "ScenePoints", "SurfacePoints", "SurfaceIndex"]


@dataclass
class NearestResult:
    """distances: (..., k) or (...,) for k=1, metres (inf where none within max_distance);
    indices: same shape, int64 into the indexed points (== n_points where none found)."""

    distances: np.ndarray
    indices: np.ndarray


class PointIndex:
    """KD-tree (scipy cKDTree) over a fixed point set, e.g. the scene's vertices.

    points: (N, 3).
    """

    def __init__(self, points):
        self.points = as_points(points, "points")
        if self.points.ndim != 2 or len(self.points) == 0:
            raise ValueError(f"points: expected a non-empty (N, 3) array, got {self.points.shape}")
        self.tree = cKDTree(self.points)

    @property
    def n_points(self) -> int:
        return len(self.points)

    def query(self, queries, k: int = 1, max_distance: float = np.inf, workers: int = 1) -> NearestResult:
        """k nearest indexed points of each query. queries: (..., 3)."""
        q = as_points(queries, "queries")
        if k < 1:
            raise ValueError(f"k: expected >= 1, got {k}")
        d, i = self.tree.query(q, k=k, distance_upper_bound=max_distance, workers=workers)
        return NearestResult(distances=np.asarray(d, dtype=np.float64), indices=np.asarray(i, dtype=np.int64))

    def within(self, queries, radius: float) -> list[list[int]]:
        """Indices of the indexed points within radius of each query. queries: (Q, 3)."""
        q = as_points(queries, "queries")
        return self.tree.query_ball_point(q, radius)


@dataclass
class ScenePoints:
    """Nearest scene points of Q queries, what the fitting stages' scene indices answer.

    points: (Q, 3); normals: (Q, 3) outward unit normals there (the closest face's, or the nearest
    vertex's), or None from an index that holds no normals; distances: (Q,) metres, inf where no
    point lies within the query's max distance (the rows of ``points`` and ``normals`` are then
    meaningless).
    """

    points: np.ndarray
    normals: np.ndarray | None
    distances: np.ndarray

    @property
    def found(self) -> np.ndarray:
        """(Q,) bool, a point was found within the max distance."""
        return np.isfinite(self.distances)


@dataclass
class SurfacePoints:
    """Closest surface points of Q queries.

    points: (Q, 3) on the surface; distances: (Q,) metres; face_ids: (Q,) int64;
    face_normals: (Q, 3) unit normal of the closest face (orientation from the face winding).
    """

    points: np.ndarray
    distances: np.ndarray
    face_ids: np.ndarray
    face_normals: np.ndarray


class SurfaceIndex:
    """Closest points on a triangle mesh surface (Open3D BVH); build once per mesh.

    vertices: (N, 3); faces: (F, 3). Precision is float32 (sub-micrometre at room scale).
    """

    def __init__(self, vertices, faces):
        self.vertices, self.faces = check_mesh(vertices, faces)
        self.scene = build_o3d_scene(self.vertices, self.faces)

    def closest(self, queries) -> SurfacePoints:
        """queries: (Q, 3) -> SurfacePoints."""
        q = as_points(queries, "queries")
        if q.ndim != 2:
            raise ValueError(f"queries: expected shape (Q, 3), got {q.shape}")
        out = self.scene.compute_closest_points(o3d.core.Tensor(q.astype(np.float32)))
        pts = out["points"].numpy().astype(np.float64)
        fid = out["primitive_ids"].numpy().astype(np.int64)
        normals = out["primitive_normals"].numpy().astype(np.float64)
        return SurfacePoints(points=pts, distances=np.linalg.norm(pts - q, axis=1), face_ids=fid,
                             face_normals=normals)
