"""Stage 3's deformed-scene state: the cleaned rest scene, the movable areas with their ARAP
solvers and indices, each frame's current deformation, and ray hits carried by their triangles.

Shapes: N clean scene vertices (after :func:`mcd.geometry.mesh.clean_mesh`), Q queries, M hits, C
controls. Clean vertex ids index ``RestScene.vertices``; the input topology is kept alongside.
"""
from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass

import numpy as np
from trimesh.triangles import points_to_barycentric

from mcd.geometry.arap import ArapSolver
from mcd.geometry.mesh import clean_mesh, face_normals, k_ring, submesh, vertex_adjacency, vertex_normals
from mcd.geometry.nearest import PointIndex, ScenePoints, SurfaceIndex
from mcd.io.structures import SceneMesh
from mcd.stages.controls import NearestVertices, nearest_vertices, supported_vertices
from mcd.stages.deformable import DeformableSegmenter, deformable_mask
from mcd.stages.raycast_contacts import FrameHits

__all__ = ["RestScene", "MovableRegion", "FrameScene", "CarriedHits"]


class RestScene:
    """The cleaned rest scene (camera frame) with its fixed structures.

    A clean vertex is deformable only if every input vertex merged into it is, so merging never
    lets a rigid vertex move.
    """

    def __init__(self, scene_cam: SceneMesh, segmenter: DeformableSegmenter | None, support_distance: float):
        soft_in = deformable_mask(scene_cam, segmenter)
        self.input_vertices = np.asarray(scene_cam.vertices, dtype=np.float64)
        self.input_faces = np.asarray(scene_cam.faces, dtype=np.int64)
        clean = clean_mesh(self.input_vertices, self.input_faces)
        self.vertex_map = clean.vertex_map
        self.vertices, self.faces = clean.vertices, clean.faces
        self.n_faces_removed = clean.n_degenerate_faces + clean.n_duplicate_faces
        n = len(self.vertices)
        keep = clean.vertex_map >= 0
        soft = np.ones(n, dtype=bool)
        np.logical_and.at(soft, clean.vertex_map[keep], soft_in[keep])
        self.deformable = soft
        self.supported = supported_vertices(self.vertices, self.faces, soft, support_distance)
        self.adjacency = vertex_adjacency(self.faces, n)
        self.normals = vertex_normals(self.vertices, self.faces)
        self.index = PointIndex(self.vertices)

    @property
    def n_vertices(self) -> int:
        return len(self.vertices)

    def near_vertices(self, verts: np.ndarray, reach: float) -> list[np.ndarray]:
        """Per frame, the ids of the body vertices verts (T, V, 3) within ``reach`` (m) of the surface.

        A KD-tree over the scene vertices discards far vertices cheaply first (a point within r of
        a triangle is within r + longest edge / sqrt(3) of one of its corners); the exact distances
        to the surface are then computed for the rest only.
        """
        edges = np.linalg.norm(self.vertices[self.faces] - self.vertices[np.roll(self.faces, 1, axis=1)], axis=2)
        coarse = reach + float(edges.max()) / np.sqrt(3.0) if len(edges) else reach
        surface = SurfaceIndex(self.vertices, self.faces)
        out = []
        for v in verts:
            ids = np.flatnonzero(nearest_vertices(v, self.index, coarse).found)
            out.append(ids[surface.closest(v[ids]).distances <= reach] if len(ids) else ids)
        return out

    def input_vertices_of(self, frames: list["FrameScene"]) -> np.ndarray:
        """(T, N_in, 3) the T frames' deformed scenes over the input topology (unmoved vertices bitwise
        the input's)."""
        out = np.broadcast_to(self.input_vertices, (len(frames), *self.input_vertices.shape)).copy()
        mapped = np.flatnonzero(self.vertex_map >= 0)
        for t, frame in enumerate(frames):
            if not frame.displaced:
                continue
            slot = frame.region.slot[self.vertex_map[mapped]]
            m = slot >= 0
            ids = mapped[m]
            out[t, ids] += frame.moved[slot[m]] - self.vertices[self.vertex_map[ids]]
        return out


class MovableRegion:
    """A movable area and what frames sharing it share: the local mesh ARAP solves on, spatial
    indices of the parts that never move, and a cache of ARAP factorisations by control set.

    movable: (N,) bool over the clean vertices; nearest_kind: "surface" or "vertices" (Stage 2's
    ``nearest``); arap_min_weight: floor of the cotangent weights; solver_cache: factorisations kept
    (least recently used dropped).
    """

    def __init__(self, scene: RestScene, movable: np.ndarray, nearest_kind: str, arap_min_weight: float,
                 solver_cache: int):
        self.scene = scene
        self.arap_min_weight, self.solver_cache = arap_min_weight, solver_cache
        self.movable = movable
        self.movable_ids = np.flatnonzero(movable)
        n, f = scene.n_vertices, scene.faces
        self.slot = np.full(n, -1, dtype=np.int64)  # clean vertex -> row among movable_ids
        self.slot[self.movable_ids] = np.arange(len(self.movable_ids))
        moving_face = movable[f].any(axis=1)
        self.moving_face_ids = np.flatnonzero(moving_face)
        self.static_ids = np.flatnonzero(~movable)
        # Nearest points on the deformed mesh = the better of the never-moving part and the moved part.
        self.static_index = self.static_surface = None
        if nearest_kind == "vertices":
            self.static_index = PointIndex(scene.vertices[self.static_ids]) if len(self.movable_ids) else scene.index
        elif (~moving_face).any():
            self.static_surface = SurfaceIndex(scene.vertices, f[~moving_face])
        if len(self.movable_ids):
            cells = k_ring(f, movable, 1, adjacency=scene.adjacency)  # vertices whose normals can change
            self.cell_ids = np.flatnonzero(cells)
            self.local = submesh(scene.vertices, f, cells[f].any(axis=1))
            self.local_slot = self.slot[self.local.vertex_ids]  # local vertex -> movable row (-1: fixed)
            self.local_of = np.full(n, -1, dtype=np.int64)
            self.local_of[self.local.vertex_ids] = np.arange(len(self.local.vertex_ids))
            self.moving_sub = submesh(scene.vertices, f, moving_face)
        else:
            self.cell_ids = np.zeros(0, dtype=np.int64)
        self.cell_slot = np.full(n, -1, dtype=np.int64)
        self.cell_slot[self.cell_ids] = np.arange(len(self.cell_ids))
        self._solvers: OrderedDict[bytes, ArapSolver] = OrderedDict()
        self.builds = 0
        self.reuses = 0

    def solver(self, control_ids: np.ndarray) -> ArapSolver:
        """The factorised ARAP problem for these (C,) clean control vertex ids (cached)."""
        key = control_ids.tobytes()
        if key in self._solvers:
            self._solvers.move_to_end(key)
            self.reuses += 1
            return self._solvers[key]
        solver = ArapSolver(self.local.vertices, self.local.faces, self.local_slot >= 0,
                            self.local_of[control_ids], min_weight=self.arap_min_weight)
        self._solvers[key] = solver
        self.builds += 1
        while len(self._solvers) > self.solver_cache:
            self._solvers.popitem(last=False)
        return solver


class FrameScene:
    """One frame's current deformed scene: positions of its movable vertices, the normals of the
    vertices around them, and indices over what moved."""

    def __init__(self, region: MovableRegion, nearest_kind: str):
        self.region = region
        self.nearest_kind = nearest_kind
        self.reset()

    def reset(self) -> None:
        r = self.region
        self.moved = r.scene.vertices[r.movable_ids].copy()
        self.cell_normals = r.scene.normals[r.cell_ids].copy()
        self.displaced = False
        self._index_moved()

    def _index_moved(self) -> None:
        r = self.region
        self.moving_index = self.moving_surface = None
        if not len(r.movable_ids):
            return
        if self.nearest_kind == "vertices":
            self.moving_index = PointIndex(self.moved)
        else:
            self.moving_surface = SurfaceIndex(self.positions(r.moving_sub.vertex_ids), r.moving_sub.faces)

    def set_moved(self, moved: np.ndarray) -> None:
        r = self.region
        self.moved = moved
        self.displaced = True
        local = r.local.vertices.copy()
        rows = r.local_slot >= 0
        local[rows] = moved[r.local_slot[rows]]
        vn = vertex_normals(local, r.local.faces)
        self.cell_normals = vn[r.local_of[r.cell_ids]]
        self._index_moved()

    def n_flipped(self) -> int:
        """Triangles whose normal turned by more than 90 degrees from the rest."""
        if not self.displaced:
            return 0
        r = self.region
        tri = r.scene.faces[r.moving_face_ids]
        rest = face_normals(r.scene.vertices, tri)
        uniq, inv = np.unique(tri.ravel(), return_inverse=True)
        now = face_normals(self.positions(uniq), inv.reshape(-1, 3))
        return int((np.einsum("ij,ij->i", rest, now) <= 0).sum())

    def max_displacement(self) -> float:
        """The largest distance (m) of a vertex from its rest position."""
        if not self.displaced:
            return 0.0
        return float(np.linalg.norm(self.moved - self.region.scene.vertices[self.region.movable_ids], axis=1).max())

    def positions(self, ids: np.ndarray) -> np.ndarray:
        """(Q, 3) current positions of clean vertex ids (Q,)."""
        return _overlay(self.region.scene.vertices, self.region.slot, self.moved, ids)

    def normals(self, ids: np.ndarray) -> np.ndarray:
        """(Q, 3) current unit vertex normals of clean vertex ids (Q,)."""
        return _overlay(self.region.scene.normals, self.region.cell_slot, self.cell_normals, ids)

    def nearest_vertex(self, queries: np.ndarray, max_distance: float = np.inf) -> NearestVertices:
        """Nearest vertex of the deformed mesh: the fixed part's KD-tree against the moved part's."""
        r = self.region
        n = r.scene.n_vertices
        a = r.static_index.query(queries, max_distance=max_distance)
        ids = np.where(a.indices < r.static_index.n_points, r.static_ids[np.minimum(a.indices, len(r.static_ids) - 1)],
                       n) if len(r.movable_ids) else a.indices
        dist = a.distances
        if self.moving_index is not None:
            b = self.moving_index.query(queries, max_distance=max_distance)
            closer = b.distances < dist
            ids = np.where(closer, r.movable_ids[np.minimum(b.indices, len(r.movable_ids) - 1)], ids)
            dist = np.where(closer, b.distances, dist)
        return NearestVertices(scene_ids=ids, distances=dist, found=ids < n)

    def closest(self, queries: np.ndarray, max_distance: float = np.inf) -> "ScenePoints":
        """Nearest points of the deformed mesh to (Q, 3) queries, of Stage 2's ``nearest`` kind:
        "surface" (closest point on the triangles, with the triangle's normal) or "vertices"
        (nearest vertex, with its vertex normal: the paper's choice)."""
        if self.nearest_kind == "vertices":
            near = self.nearest_vertex(queries, max_distance)
            ids = np.where(near.found, near.scene_ids, 0)
            return ScenePoints(points=self.positions(ids), normals=self.normals(ids), distances=near.distances)
        parts = [s.closest(queries) for s in (self.region.static_surface, self.moving_surface) if s is not None]
        points, normals, dist = parts[0].points, parts[0].face_normals, parts[0].distances
        for p in parts[1:]:
            closer = p.distances < dist
            points = np.where(closer[:, None], p.points, points)
            normals = np.where(closer[:, None], p.face_normals, normals)
            dist = np.where(closer, p.distances, dist)
        return ScenePoints(points=points, normals=normals, distances=np.where(dist <= max_distance, dist, np.inf))


# ----------------------------------------------------------------------------- hits on the deformed mesh
@dataclass
class CarriedHits:
    """Ray hits of one frame as points of scene triangles. vertex_ids: (M,) body vertices; rest: (M, 3)
    hit points; corners: (M, 3) clean vertex ids of the hit triangle; weights: (M, 3) barycentric;
    offset: (M, 3) the hit's distance off the triangle's plane (kept, so an unmoved triangle gives the
    hit back)."""

    vertex_ids: np.ndarray
    rest: np.ndarray
    corners: np.ndarray
    weights: np.ndarray
    offset: np.ndarray

    @staticmethod
    def build(hits: FrameHits, scene: RestScene) -> "CarriedHits":
        fid = np.asarray(hits.face_ids, dtype=np.int64)
        p = np.asarray(hits.points, dtype=np.float64).reshape(-1, 3)
        if fid.size and (fid.min() < 0 or fid.max() >= len(scene.input_faces)):
            raise ValueError(f"hits.face_ids: expected indices into the {len(scene.input_faces)} scene faces, "
                             f"got range [{fid.min()}, {fid.max()}]")
        tri_in = scene.input_faces[fid]
        corners = scene.input_vertices[tri_in]  # (M, 3, 3)
        w = points_to_barycentric(corners, p)
        on_plane = np.einsum("mk,mkd->md", w, corners)
        return CarriedHits(np.asarray(hits.vertex_ids, dtype=np.int64), p, scene.vertex_map[tri_in], w, p - on_plane)

    def positions(self, frame: FrameScene) -> np.ndarray:
        """(M, 3) hit points on the frame's deformed mesh."""
        out = self.rest.copy()
        if not frame.displaced or not len(out):
            return out
        r = frame.region
        c = np.maximum(self.corners, 0)
        moves = ((r.slot[c] >= 0) & (self.corners >= 0)).any(axis=1)
        if moves.any():
            cm = c[moves]
            pos = frame.positions(cm.ravel()).reshape(-1, 3, 3)
            # An input vertex dropped by the cleaning (corner -1) keeps its rest position.
            rest = r.scene.vertices[cm.ravel()].reshape(-1, 3, 3)
            pos = np.where((self.corners[moves] >= 0)[..., None], pos, rest)
            out[moves] = np.einsum("mk,mkd->md", self.weights[moves], pos) + self.offset[moves]
        return out


def _overlay(rest: np.ndarray, slot: np.ndarray, current: np.ndarray, ids: np.ndarray) -> np.ndarray:
    """(Q, 3) rows ids (Q,) of rest (N, 3), replaced by current[slot[id]] where slot (N,) is >= 0."""
    out = rest[ids].copy()
    rows = slot[ids]
    m = rows >= 0
    out[m] = current[rows[m]]
    return out
