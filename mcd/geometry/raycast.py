"""Ray casting against a triangle mesh, keeping every hit along each ray.

Built on ``open3d.t.geometry.RaycastingScene`` (float32 internally; returned
positions are recomputed in float64 from the ray parameters). R rays, M hits.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d
import torch

from mcd.geometry.mesh import check_mesh

__all__ = ["RayHits", "FirstHits", "MeshRaycaster", "first_hit", "build_o3d_scene"]


def build_o3d_scene(vertices: np.ndarray, faces: np.ndarray) -> o3d.t.geometry.RaycastingScene:
    """An Open3D raycasting scene holding one mesh (vertices (N, 3), faces (F, 3))."""
    v, f = check_mesh(vertices, faces)
    if len(f) == 0:
        raise ValueError("faces: the mesh has no faces")
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(v.astype(np.float32)), o3d.core.Tensor(f.astype(np.uint32)))
    return scene


def _rays(origins, directions) -> tuple[np.ndarray, np.ndarray]:
    o = np.asarray(origins.detach().cpu() if isinstance(origins, torch.Tensor) else origins, dtype=np.float64)
    d = np.asarray(directions.detach().cpu() if isinstance(directions, torch.Tensor) else directions,
                   dtype=np.float64)
    if d.ndim != 2 or d.shape[1] != 3:
        raise ValueError(f"directions: expected shape (R, 3), got {d.shape}")
    if o.shape == (3,):
        o = np.broadcast_to(o, d.shape)
    if o.shape != d.shape:
        raise ValueError(f"origins: expected shape (3,) or {d.shape}, got {o.shape}")
    if not (np.isfinite(o).all() and np.isfinite(d).all()):
        raise ValueError("origins/directions: contain non-finite values")
    if (np.linalg.norm(d, axis=1) == 0).any():
        raise ValueError("directions: contain zero vectors")
    return o, d


@dataclass
class RayHits:
    """Every intersection of R rays with the mesh, grouped by ray and sorted by depth.

    ray_ids: (M,) int64 ray of each hit; t: (M,) ray parameter (distance when the
    direction is a unit vector); points: (M, 3) float64 hit positions;
    face_ids: (M,) int64 hit triangle; ray_splits: (R+1,) int64, hits of ray r are
    ``[ray_splits[r], ray_splits[r+1])``; n_rays: R.
    """

    ray_ids: np.ndarray
    t: np.ndarray
    points: np.ndarray
    face_ids: np.ndarray
    ray_splits: np.ndarray
    n_rays: int

    @property
    def counts(self) -> np.ndarray:
        """(R,) number of hits per ray."""
        return np.diff(self.ray_splits)


@dataclass
class FirstHits:
    """Front-most hit per ray. hit: (R,) bool; t: (R,) (inf where no hit);
    points: (R, 3) (zero where no hit: mask with ``hit``); face_ids: (R,) (-1 where no hit)."""

    hit: np.ndarray
    t: np.ndarray
    points: np.ndarray
    face_ids: np.ndarray


def first_hit(hits: RayHits) -> FirstHits:
    """Reduce all hits to the front-most one of each ray."""
    counts = hits.counts
    hit = counts > 0
    t = np.full(hits.n_rays, np.inf)
    pts = np.zeros((hits.n_rays, 3))
    fid = np.full(hits.n_rays, -1, dtype=np.int64)
    first = hits.ray_splits[:-1][hit]  # hits are sorted by depth within each ray
    t[hit], pts[hit], fid[hit] = hits.t[first], hits.points[first], hits.face_ids[first]
    return FirstHits(hit=hit, t=t, points=pts, face_ids=fid)


class MeshRaycaster:
    """Ray queries against one mesh; build once per mesh, query many times.

    vertices: (N, 3); faces: (F, 3).
    """

    def __init__(self, vertices, faces):
        self.vertices, self.faces = check_mesh(vertices, faces)
        self.scene = build_o3d_scene(self.vertices, self.faces)

    def all_hits(self, origins, directions, t_max: float = np.inf) -> RayHits:
        """Every hit with 0 < t <= t_max of the rays origins + t * directions.

        origins: (R, 3) or (3,) shared; directions: (R, 3), need not be unit length.
        """
        o, d = _rays(origins, directions)
        rays = o3d.core.Tensor(np.concatenate([o, d], axis=1).astype(np.float32))
        out = self.scene.list_intersections(rays)
        ray_ids = out["ray_ids"].numpy().astype(np.int64)
        t = out["t_hit"].numpy().astype(np.float64)
        face_ids = out["primitive_ids"].numpy().astype(np.int64)
        keep = (t > 0) & (t <= t_max)
        ray_ids, t, face_ids = ray_ids[keep], t[keep], face_ids[keep]
        order = np.lexsort((t, ray_ids))
        ray_ids, t, face_ids = ray_ids[order], t[order], face_ids[order]
        splits = np.searchsorted(ray_ids, np.arange(len(d) + 1)).astype(np.int64)
        return RayHits(ray_ids=ray_ids, t=t, points=o[ray_ids] + t[:, None] * d[ray_ids],
                       face_ids=face_ids, ray_splits=splits, n_rays=len(d))

    def first_hit(self, origins, directions) -> FirstHits:
        """Front-most hit of each ray (Open3D ``cast_rays``; faster than ``all_hits``)."""
        o, d = _rays(origins, directions)
        rays = o3d.core.Tensor(np.concatenate([o, d], axis=1).astype(np.float32))
        out = self.scene.cast_rays(rays)
        t = out["t_hit"].numpy().astype(np.float64)
        hit = np.isfinite(t)
        pts = np.zeros((len(d), 3))
        pts[hit] = o[hit] + t[hit, None] * d[hit]
        fid = np.where(hit, out["primitive_ids"].numpy().astype(np.int64), -1)
        return FirstHits(hit=hit, t=np.where(hit, t, np.inf), points=pts, face_ids=fid)
