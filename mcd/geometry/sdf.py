"""A signed-distance grid of a static scene, sampled once and queried differentiably in torch.

PROX precomputes the scene's signed distance on a voxel grid and reads it by
trilinear interpolation inside the optimiser; this module does the same. The
grid stores the union signed distance of the scene's parts (negative inside),
truncated at ``truncation`` above: only distances near a surface matter to a
penetration term, and each part is evaluated only at the grid points within
``truncation`` of its bounding box, which keeps the one-off build cheap on
room-sized scenes.

A closed part gets the exact inside test of :class:`mcd.geometry.InsideIndex`;
an open part (a real scan's fragment) gets the sign of the offset from its
closest surface point along that face's normal, which is approximate near
edges and holes. Q query points, N scene vertices, F faces, (X, Y, Z) grid size.
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import torch

from mcd.geometry.inside import InsideIndex
from mcd.geometry.mesh import check_mesh, is_closed
from mcd.geometry.nearest import SurfaceIndex

__all__ = ["SceneSDF", "sdf_from_scene", "grid_bounds_around", "exposed_points"]


@dataclass
class SceneSDF:
    """Signed distance (m, negative inside) of a scene on a regular grid.

    values: (X, Y, Z) float32 tensor, the value at grid point (i, j, k) located at
        ``origin + voxel_size * (i, j, k)``; values are at most ``truncation``.
    origin: (3,) float64 tensor, position of grid point (0, 0, 0) (scene frame, m).
    voxel_size: grid spacing (m). truncation: the cap on positive distances (m).
    scene_box: (2, 3) float64 tensor, the scene's bounding box grown by ``truncation``; beyond it
        every signed distance exceeds the cap, so the grid need not reach there.
    build_seconds: time the sampling took.
    """

    values: torch.Tensor
    origin: torch.Tensor
    voxel_size: float
    truncation: float
    scene_box: torch.Tensor
    build_seconds: float = 0.0

    @property
    def shape(self) -> tuple[int, int, int]:
        return tuple(int(s) for s in self.values.shape)

    @property
    def upper(self) -> torch.Tensor:
        """(3,) position of the last grid point."""
        return self.origin + self.voxel_size * (torch.as_tensor(self.shape, dtype=torch.float64) - 1)

    def covers(self, points: torch.Tensor) -> torch.Tensor:
        """(...,) bool, True where the grid answers (..., 3) points correctly: inside the grid's box,
        or outside ``scene_box`` (where the true value is above the cap anyway)."""
        p = points.detach().to(torch.float64)
        in_grid = ((p >= self.origin) & (p <= self.upper)).all(-1)
        in_scene = ((p >= self.scene_box[0]) & (p <= self.scene_box[1])).all(-1)
        return in_grid | ~in_scene

    def query(self, points: torch.Tensor) -> torch.Tensor:
        """Trilinearly interpolated signed distance of (..., 3) points -> (...), differentiable in points.

        Outside the grid's box the value at the nearest box point plus the distance to the box
        is returned: a positive continuation, right where the grid box was cut to ``scene_box``;
        :meth:`covers` tells where it may be wrong (points outside the requested bounds).
        """
        if not isinstance(points, torch.Tensor):
            raise TypeError(f"points: expected a torch tensor (..., 3), got {type(points).__name__}")
        if points.ndim < 1 or points.shape[-1] != 3:
            raise ValueError(f"points: expected shape (..., 3), got {tuple(points.shape)}")
        dt = points.dtype
        origin = self.origin.to(dt)
        upper = self.upper.to(dt)
        clamped = torch.maximum(torch.minimum(points, upper), origin)
        outside = (points - clamped).norm(dim=-1)
        g = (clamped - origin) / self.voxel_size
        size = torch.as_tensor(self.shape, device=points.device)
        # The cell's lower corner; the last grid point belongs to the cell below it (frac = 1).
        i0 = torch.minimum(g.detach().floor().long(), (size - 2).clamp(min=0))
        frac = g - i0.to(dt)
        vals = self.values.to(dt)
        X, Y, Z = self.shape
        flat = vals.reshape(-1)
        out = torch.zeros(points.shape[:-1], dtype=dt, device=points.device)
        for corner in range(8):
            offset = torch.tensor([(corner >> 2) & 1, (corner >> 1) & 1, corner & 1], device=points.device)
            idx = torch.minimum(i0 + offset, size - 1)
            w = torch.where(offset.bool(), frac, 1.0 - frac).prod(-1)
            out = out + w * flat[(idx[..., 0] * Y + idx[..., 1]) * Z + idx[..., 2]]
        return out + outside


def grid_bounds_around(points, margin: float) -> np.ndarray:
    """(2, 3) axis-aligned box [lower, upper] of (..., 3) points grown by ``margin`` (m) on each side."""
    p = np.asarray(points.detach().cpu() if isinstance(points, torch.Tensor) else points, dtype=np.float64)
    if p.ndim < 2 or p.shape[-1] != 3 or p.size == 0:
        raise ValueError(f"points: expected a non-empty (..., 3) array, got shape {p.shape}")
    if not np.isfinite(p).all():
        raise ValueError("points: contain non-finite values")
    if not margin >= 0:
        raise ValueError(f"margin: expected >= 0 (m), got {margin}")
    p = p.reshape(-1, 3)
    return np.stack([p.min(0) - margin, p.max(0) + margin])


def _part_groups(faces: np.ndarray, part_ids, n_vertices: int) -> list[np.ndarray]:
    """Face indices of each part (one group when part_ids is None)."""
    if part_ids is None:
        return [np.arange(len(faces))]
    parts = np.asarray(part_ids)
    if parts.shape != (n_vertices,):
        raise ValueError(f"part_ids: expected shape ({n_vertices},), got {parts.shape}")
    face_parts = parts[faces[:, 0]]
    return [np.flatnonzero(face_parts == p) for p in np.unique(face_parts)]


def _part_signed_distance(vertices: np.ndarray, faces: np.ndarray, queries: np.ndarray) -> np.ndarray:
    """(Q,) signed distance of queries to one part: exact inside test when closed, normal sign when open."""
    if is_closed(faces):
        return InsideIndex(vertices, faces).signed_distance(queries)
    closest = SurfaceIndex(vertices, faces).closest(queries)
    side = np.einsum("ij,ij->i", queries - closest.points, closest.face_normals)
    return np.where(side < 0, -closest.distances, closest.distances)


def exposed_points(vertices, faces, part_ids, points, normals, offset: float = 1e-3) -> np.ndarray:
    """(Q,) bool: True where a surface point of the scene lies on the outside of the union of parts.

    vertices: (N, 3), faces: (F, 3), part_ids: (N,) or None as in :func:`sdf_from_scene`.
    points: (Q, 3) points on the scene surface (face centroids, vertices); normals: (Q, 3) their
    outward unit normals. A point is buried when, nudged ``offset`` (m) outward, it lies inside a
    closed part (a cushion's underside on the frame it rests on); open parts bury nothing.
    """
    v, f = check_mesh(vertices, faces)
    p = np.asarray(points, dtype=np.float64)
    n = np.asarray(normals, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or n.shape != p.shape:
        raise ValueError(f"points, normals: expected two (Q, 3) arrays, got {p.shape} and {n.shape}")
    q = p + offset * n
    exposed = np.ones(len(q), dtype=bool)
    for group in _part_groups(f, part_ids, len(v)):
        part_faces = f[group]
        if not is_closed(part_faces):
            continue
        pv = v[np.unique(part_faces)]
        near = np.flatnonzero(np.all((q >= pv.min(0)) & (q <= pv.max(0)), axis=1))
        if len(near):
            exposed[near[InsideIndex(v, part_faces).contains(q[near])]] = False
    return exposed


def sdf_from_scene(
    vertices,
    faces,
    part_ids=None,
    bounds=None,
    voxel_size: float = 0.02,
    truncation: float = 0.2,
    max_points: int = 4_000_000,
) -> SceneSDF:
    """Sample the scene's signed distance on a regular grid (computed once per scene).

    vertices: (N, 3) scene vertices (any frame; queries must use the same); faces: (F, 3),
    outward-oriented. part_ids: optional (N,) int, one surface per id (``SceneMesh.part_ids``);
    a point is inside the scene when it is inside any part. bounds: (2, 3) [lower, upper]
    box to cover (e.g. :func:`grid_bounds_around` the bodies); None = the mesh's box.
    The box is cut to the mesh's box grown by ``truncation`` (beyond it every value would
    be the cap). voxel_size: grid spacing (m); when the box would need more than
    ``max_points`` grid points the spacing grows until it fits (``SceneSDF.voxel_size``
    says what was used). truncation: cap on positive distances (m).
    """
    start = time.perf_counter()
    v, f = check_mesh(vertices, faces)
    if len(f) == 0:
        raise ValueError("faces: the scene mesh has no faces")
    if not voxel_size > 0:
        raise ValueError(f"voxel_size: expected > 0 (m), got {voxel_size}")
    if not truncation > 0:
        raise ValueError(f"truncation: expected > 0 (m), got {truncation}")
    if int(max_points) != max_points or max_points < 8:
        raise ValueError(f"max_points: expected an integer >= 8, got {max_points}")
    used = v[np.unique(f)]
    scene_box = np.stack([used.min(0) - truncation, used.max(0) + truncation])
    if bounds is None:
        box = scene_box
    else:
        b = np.asarray(bounds, dtype=np.float64)
        if b.shape != (2, 3) or not np.isfinite(b).all() or (b[1] < b[0]).any():
            raise ValueError(
                f"bounds: expected a finite (2, 3) [lower, upper] box with lower <= upper, got {b.tolist()}")
        box = np.stack([np.maximum(b[0], scene_box[0]), np.minimum(b[1], scene_box[1])])
        if (box[1] < box[0]).any():
            # The region lies wholly beyond the truncation band: one cell of capped values covers it.
            box = np.stack([b[0], b[0] + voxel_size])
    extent = box[1] - box[0]
    h = float(voxel_size)
    while np.prod(np.floor(extent / h).astype(np.int64) + 2) > max_points:
        h *= 1.25
    n = np.floor(extent / h).astype(np.int64) + 2  # grid points, covering the box's far side
    axes = [box[0, d] + h * np.arange(n[d]) for d in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    values = np.full(len(grid), truncation)
    for group in _part_groups(f, part_ids, len(v)):
        part_faces = f[group]
        pv = v[np.unique(part_faces)]
        near = np.all((grid >= pv.min(0) - truncation) & (grid <= pv.max(0) + truncation), axis=1)
        if near.any():
            values[near] = np.minimum(values[near], _part_signed_distance(v, part_faces, grid[near]))
    values = np.minimum(values, truncation).reshape(tuple(n))
    return SceneSDF(values=torch.as_tensor(values, dtype=torch.float32), origin=torch.as_tensor(box[0]),
                    voxel_size=h, truncation=float(truncation), scene_box=torch.as_tensor(scene_box),
                    build_seconds=time.perf_counter() - start)

