"""Movable area and ARAP control vertices of Stage 3 (paper section 3.4.1).

Movable area: the nearest scene vertex of every body vertex near the scene, grown
by k rings of mesh neighbours and restricted to the deformable parts, less the
deformable vertices that rest on the rigid scene (a beanbag's base on the floor).

Control vertices: the nearest scene vertex v_c of each body vertex v_c' that
(1) is in contact, (2) collides — the vector v_c' -> v_c points along v_c's normal,
i.e. v_c' lies behind the scene's tangent plane at v_c — and (3) has a normal
opposite to v_c's (dot < normal_dot_max, reference -0.8). The target of v_c is v_c'.

NumPy throughout. V body vertices, N scene vertices, F scene faces, C controls.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from mcd.geometry.mesh import as_points, k_ring, vertex_adjacency
from mcd.geometry.nearest import PointIndex, SurfaceIndex

__all__ = [
    "MovableArea",
    "movable_area",
    "anchored_movable",
    "supported_vertices",
    "NearestVertices",
    "nearest_vertices",
    "collides",
    "normal_collisions",
    "ControlSelection",
    "select_controls",
]


def _mask(x, n: int, name: str) -> np.ndarray:
    m = np.asarray(x)
    if m.shape != (n,) or m.dtype != bool:
        raise ValueError(f"{name}: expected a ({n},) bool array, got shape {m.shape} dtype {m.dtype}")
    return m


def _points(x, name: str, n: int | None = None) -> np.ndarray:
    p = as_points(x, name)
    if p.ndim != 2 or (n is not None and len(p) != n):
        want = f"({n}, 3)" if n is not None else "(M, 3)"
        raise ValueError(f"{name}: expected shape {want}, got {p.shape}")
    return p


# ----------------------------------------------------------------------------- nearest + collision
@dataclass
class NearestVertices:
    """Nearest scene vertex of each body vertex.

    scene_ids: (V,) int64 (== N where no scene vertex lies within max_distance);
    distances: (V,) metres (inf where none); found: (V,) bool.
    """

    scene_ids: np.ndarray
    distances: np.ndarray
    found: np.ndarray


def nearest_vertices(body_vertices, index: PointIndex, max_distance: float = np.inf) -> NearestVertices:
    """Nearest indexed scene vertex of each body vertex (V, 3) within max_distance (m)."""
    b = _points(body_vertices, "body_vertices")
    if not max_distance > 0:
        raise ValueError(f"max_distance: expected > 0, got {max_distance}")
    res = index.query(b, max_distance=max_distance)
    found = res.indices < index.n_points
    return NearestVertices(scene_ids=res.indices, distances=res.distances, found=found)


def collides(body_points, scene_points, scene_normals, margin: float = 0.0) -> np.ndarray:
    """The normal test of paper Fig. 4a on matched pairs: (Q,) bool.

    body_points: (Q, 3) body vertices v_c'; scene_points, scene_normals: (Q, 3) their nearest scene
    vertices v_c and its outward unit normal. True when (v_c - v_c') . n_c > margin (m): v_c' lies
    more than margin behind the scene's tangent plane at v_c. Needs no closed mesh, so it works on a
    mesh that is being deformed, where no precomputed signed distance holds.
    """
    return np.einsum("ij,ij->i", scene_points - body_points, scene_normals) > margin


def normal_collisions(body_vertices, scene_vertices, scene_normals, nearest: NearestVertices,
                      margin: float = 0.0) -> np.ndarray:
    """(V,) bool, True where a body vertex collides with the scene (:func:`collides`).

    body_vertices: (V, 3); scene_vertices, scene_normals: (N, 3) outward unit normals;
    nearest: each body vertex's nearest scene vertex. Vertices without one never collide.
    """
    b = _points(body_vertices, "body_vertices")
    s = _points(scene_vertices, "scene_vertices")
    n = _points(scene_normals, "scene_normals", len(s))
    ids, found = nearest.scene_ids, nearest.found
    if ids.shape != (len(b),):
        raise ValueError(f"nearest.scene_ids: expected shape ({len(b)},), got {ids.shape}")
    out = np.zeros(len(b), dtype=bool)
    sid = ids[found]
    out[found] = collides(b[found], s[sid], n[sid], margin)
    return out


# ----------------------------------------------------------------------------- movable area
@dataclass
class MovableArea:
    """Scene vertices ARAP may move.

    mask: (N,) bool movable vertices. seeds: (N,) bool nearest scene vertices of the body
    vertices within the radius (before growth and restriction). n_unanchored: deformable
    vertices dropped because their connected piece of the area touches no fixed vertex
    (ARAP would leave them floating: a small soft object fully covered by the body).
    """

    mask: np.ndarray
    seeds: np.ndarray
    n_unanchored: int

    @property
    def n_movable(self) -> int:
        return int(self.mask.sum())


def anchored_movable(mask: np.ndarray, adjacency: sp.csr_matrix) -> np.ndarray:
    """(N,) bool: the movable vertices whose connected piece (within mask) has a fixed neighbour.

    mask: (N,) bool; adjacency: (N, N) symmetric mesh adjacency.
    """
    mask = _mask(mask, adjacency.shape[0], "mask")
    ids = np.flatnonzero(mask)
    if not len(ids):
        return mask.copy()
    sub = adjacency[ids][:, ids]
    _, comp = connected_components(sub, directed=False)
    touches_fixed = (adjacency[ids] @ (~mask).astype(np.float64)) > 0
    anchored = np.zeros(comp.max() + 1, dtype=bool)
    anchored[comp[touches_fixed]] = True
    out = np.zeros_like(mask)
    out[ids[anchored[comp]]] = True
    return out


def supported_vertices(vertices, faces, deformable, distance: float) -> np.ndarray:
    """(N,) bool: the deformable vertices within ``distance`` (m) of the rigid surface.

    vertices: (N, 3) rest scene; faces: (F, 3); deformable: (N,) bool. A rigid face is one with a
    non-deformable corner. A soft object rests on the rigid scene at these vertices (a beanbag on the
    floor, a cushion on its frame), so they hold it when its whole surface is movable; a
    free-standing soft object has no other fixed vertex.
    """
    v = _points(vertices, "vertices")
    deformable = _mask(deformable, len(v), "deformable")
    if not distance >= 0:
        raise ValueError(f"distance: expected >= 0 (m), got {distance}")
    f = np.asarray(faces, dtype=np.int64)
    rigid_faces = f[~deformable[f].all(axis=1)]
    out = np.zeros(len(v), dtype=bool)
    ids = np.flatnonzero(deformable)
    if len(ids) and len(rigid_faces):
        out[ids] = SurfaceIndex(v, rigid_faces).closest(v[ids]).distances <= distance
    return out


def movable_area(body_vertices, index: PointIndex, faces, deformable, k: int = 3, radius: float = 0.1,
                 adjacency: sp.csr_matrix | None = None, supported: np.ndarray | None = None) -> MovableArea:
    """Movable area for one body.

    body_vertices: (V, 3); index: PointIndex over the (N, 3) rest scene vertices; faces: (F, 3);
    deformable: (N,) bool. k: rings of growth (paper 3, reference code 4); radius: only body
    vertices with a scene vertex within this distance (m) seed the area (a hand in the air
    moves nothing). adjacency: optional precomputed :func:`vertex_adjacency` of the scene.
    supported: optional (N,) bool vertices that stay fixed although deformable
    (:func:`supported_vertices`).
    """
    n = index.n_points
    deformable = _mask(deformable, n, "deformable")
    if supported is not None:
        deformable = deformable & ~_mask(supported, n, "supported")
    if k < 0:
        raise ValueError(f"k: expected >= 0 rings, got {k}")
    adj = vertex_adjacency(faces, n) if adjacency is None else adjacency
    near = nearest_vertices(body_vertices, index, radius)
    seeds = np.zeros(n, dtype=bool)
    seeds[near.scene_ids[near.found]] = True
    grown = k_ring(faces, seeds, k, adjacency=adj) & deformable
    mask = anchored_movable(grown, adj)
    return MovableArea(mask=mask, seeds=seeds, n_unanchored=int(grown.sum() - mask.sum()))


# ----------------------------------------------------------------------------- controls
@dataclass
class ControlSelection:
    """ARAP handles chosen from the body, one per distinct scene vertex.

    scene_ids: (C,) int64 ascending distinct control vertices v_c; targets: (C, 3) their target
    positions (the body vertex v_c'); body_ids: (C,) int64 the body vertex giving each target
    (of the body vertices whose nearest scene vertex is v_c, the one nearest to it).
    Per body vertex (V,) bool: in_contact, colliding, opposed (normal test), candidate (all three
    tests pass and v_c is movable).
    """

    scene_ids: np.ndarray
    targets: np.ndarray
    body_ids: np.ndarray
    in_contact: np.ndarray
    colliding: np.ndarray
    opposed: np.ndarray
    candidate: np.ndarray

    @property
    def n_controls(self) -> int:
        return int(len(self.scene_ids))


def select_controls(body_vertices, body_normals, contact, scene_vertices, scene_normals, movable,
                    nearest: NearestVertices, *, normal_dot_max: float, collision_margin: float,
                    target_offset: float, target: str) -> ControlSelection:
    """Pick the control vertices and their targets.

    body_vertices, body_normals: (V, 3) posed body and its unit vertex normals;
    contact: (V,) bool body vertices marked in contact (probability >= threshold);
    scene_vertices, scene_normals: (N, 3) the mesh the collision test runs on (Stage 3 uses the
    rest mesh: every ARAP solve starts from it); movable: (N,) bool; nearest: each body
    vertex's nearest scene vertex (:func:`nearest_vertices`). The tests' settings have no defaults
    here: :class:`mcd.stages.stage3_config.Stage3Config` holds them. normal_dot_max: test (3) passes
    when n_body . n_scene < normal_dot_max. collision_margin: see :func:`normal_collisions`.
    target_offset: each target lies this far (m) beyond its body vertex along the body normal, so
    the body vertex ends strictly outside the deformed scene instead of on its surface, where
    inside tests are ambiguous; 0 puts the target on the body vertex (paper).
    target: "body_vertex" (the paper: v_c moves onto v_c') or "normal" (v_c moves along its own
    normal to the depth of v_c', the projection of v_c' onto v_c's normal line: the same point on
    dense meshes, without the sideways pull that a body vertex off the normal line gives on coarse
    ones).
    """
    b = _points(body_vertices, "body_vertices")
    bn = _points(body_normals, "body_normals", len(b))
    contact = _mask(contact, len(b), "contact")
    s = _points(scene_vertices, "scene_vertices")
    sn = _points(scene_normals, "scene_normals", len(s))
    movable = _mask(movable, len(s), "movable")
    if not -1.0 <= normal_dot_max <= 1.0:
        raise ValueError(f"normal_dot_max: expected a cosine in [-1, 1], got {normal_dot_max}")
    if target not in ("body_vertex", "normal"):
        raise ValueError(f"target: expected 'body_vertex' or 'normal', got {target!r}")
    if not target_offset >= 0:
        raise ValueError(f"target_offset: expected >= 0 (m), got {target_offset}")
    colliding = normal_collisions(b, s, sn, nearest, collision_margin)
    ids, found = nearest.scene_ids, nearest.found
    opposed = np.zeros(len(b), dtype=bool)
    opposed[found] = np.einsum("ij,ij->i", bn[found], sn[ids[found]]) < normal_dot_max
    candidate = contact & colliding & opposed  # colliding implies found
    candidate[candidate] &= movable[ids[candidate]]
    cand = np.flatnonzero(candidate)
    order = np.lexsort((cand, nearest.distances[cand], ids[cand]))  # per scene vertex: nearest body vertex
    cand = cand[order]
    first = np.r_[True, ids[cand][1:] != ids[cand][:-1]] if len(cand) else np.zeros(0, dtype=bool)
    body_ids = cand[first]
    sid = ids[body_ids]
    if target == "normal":
        n_c = sn[sid]
        depth = np.einsum("ij,ij->i", b[body_ids] - s[sid], n_c)
        targets = s[sid] + (depth - target_offset)[:, None] * n_c
    else:
        targets = b[body_ids] + target_offset * bn[body_ids]
    return ControlSelection(scene_ids=sid, targets=targets, body_ids=body_ids,
                            in_contact=contact, colliding=colliding, opposed=opposed, candidate=candidate)
