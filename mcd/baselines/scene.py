"""The static scene the PROX and POSA baselines fit against: its signed distance and an index of
its exposed surface. Shapes: N scene vertices, F faces, Q queries.
"""
from __future__ import annotations

import time

import numpy as np

from mcd.baselines.config import BaselineConfig
from mcd.geometry import PointIndex, SurfaceIndex, check_mesh, face_normals, vertex_normals
from mcd.geometry.nearest import ScenePoints
from mcd.geometry.sdf import SceneSDF, exposed_points, sdf_from_scene
from mcd.io.structures import SceneMesh

__all__ = ["BaselineScene"]


class BaselineScene:
    """What the baselines need of one static camera-frame scene, built once and reusable.

    sdf: the signed-distance grid (:class:`SceneSDF`). ``nearest`` answers E_contact's queries:
    "surface" (closest point on the triangles, the face's normal) or "vertices" (nearest vertex,
    its area-weighted vertex normal). Only the scene's outside counts: faces (vertices) buried in
    another closed part, such as a cushion's underside on its frame, are left out of the index
    (:func:`mcd.geometry.sdf.exposed_points`), else contacts would be pulled into the furniture.
    part_ids: (N,) or None, one closed surface per id. build_seconds: SDF sampling plus indexing.
    """

    def __init__(self, sdf: SceneSDF, vertices, faces, part_ids=None, nearest: str = "surface"):
        if not isinstance(sdf, SceneSDF):
            raise TypeError(f"sdf: expected a SceneSDF, got {type(sdf).__name__}")
        if nearest not in ("surface", "vertices"):
            raise ValueError(f"nearest: expected 'surface' or 'vertices', got {nearest!r}")
        start = time.perf_counter()
        v, f = check_mesh(vertices, faces)
        self.sdf = sdf
        self.nearest_kind = nearest
        if nearest == "surface":
            centroids = v[f].mean(1)
            keep = exposed_points(v, f, part_ids, centroids, face_normals(v, f))
            if not keep.any():
                raise ValueError("scene: every face is buried inside another closed part; nothing to touch")
            self._surface = SurfaceIndex(v, f[keep])
        else:
            normals = vertex_normals(v, f)
            keep = exposed_points(v, f, part_ids, v, normals) & np.isin(np.arange(len(v)), f)
            if not keep.any():
                raise ValueError("scene: every vertex is buried inside another closed part; nothing to touch")
            self._points = PointIndex(v[keep])
            self._normals = normals[keep]
        self.build_seconds = sdf.build_seconds + time.perf_counter() - start

    @classmethod
    def from_scene(cls, scene_cam: SceneMesh, bounds=None, config: BaselineConfig | None = None) -> "BaselineScene":
        """Sample the SDF of a camera-frame SceneMesh over ``bounds`` ((2, 3) box; None = the whole
        scene) with ``config``'s grid settings, and index the scene for nearest points."""
        if not isinstance(scene_cam, SceneMesh):
            raise TypeError(f"scene_cam: expected a SceneMesh (camera frame), got {type(scene_cam).__name__}")
        cfg = BaselineConfig() if config is None else config
        sdf = sdf_from_scene(scene_cam.vertices, scene_cam.faces, scene_cam.part_ids, bounds=bounds,
                             voxel_size=cfg.sdf_voxel_m, truncation=cfg.sdf_truncation_m,
                             max_points=cfg.sdf_max_points)
        return cls(sdf, scene_cam.vertices, scene_cam.faces, scene_cam.part_ids, nearest=cfg.nearest)

    def nearest(self, queries) -> ScenePoints:
        """Nearest scene points of (Q, 3) queries."""
        q = np.ascontiguousarray(queries, dtype=np.float64)
        if q.ndim != 2 or q.shape[1] != 3:
            raise ValueError(f"queries: expected shape (Q, 3), got {q.shape}")
        if len(q) == 0:
            return ScenePoints(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0))
        if self.nearest_kind == "surface":
            c = self._surface.closest(q)
            return ScenePoints(c.points, c.face_normals, c.distances)
        res = self._points.query(q)
        return ScenePoints(self._points.points[res.indices], self._normals[res.indices], res.distances)
