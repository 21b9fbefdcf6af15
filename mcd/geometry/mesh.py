"""Triangle-mesh basics: cleaning, normals, edges, adjacency, k-rings, subdivision.

Arrays are NumPy unless stated; normals also accept torch tensors (differentiable).
Shapes: N vertices, F faces, E edges.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import torch
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from mcd.tolerances import EPS_AREA, EPS_LENGTH, MERGE_DISTANCE

__all__ = [
    "TriMesh",
    "as_points",
    "CleanMeshResult",
    "check_mesh",
    "clean_mesh",
    "face_normals",
    "vertex_normals",
    "edges",
    "boundary_edges",
    "edge_use_counts",
    "is_closed",
    "vertex_adjacency",
    "k_ring",
    "submesh",
    "SubMesh",
    "subdivide",
]


@dataclass
class TriMesh:
    """vertices: (N, 3) float64; faces: (F, 3) int64."""

    vertices: np.ndarray
    faces: np.ndarray


def as_points(points, name: str = "points") -> np.ndarray:
    """Validate (..., 3) finite points (NumPy or torch, detached) and return float64 NumPy."""
    p = np.asarray(points.detach().cpu() if isinstance(points, torch.Tensor) else points, dtype=np.float64)
    if p.ndim < 1 or p.shape[-1] != 3:
        raise ValueError(f"{name}: expected shape (..., 3), got {p.shape}")
    if not np.isfinite(p).all():
        raise ValueError(f"{name}: contain non-finite values")
    return p


def check_mesh(vertices, faces) -> tuple[np.ndarray, np.ndarray]:
    """Validate and return (vertices (N, 3) float64, faces (F, 3) int64) as NumPy."""
    if isinstance(vertices, torch.Tensor):
        vertices = vertices.detach().cpu().numpy()
    if isinstance(faces, torch.Tensor):
        faces = faces.detach().cpu().numpy()
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"vertices: expected shape (N, 3), got {v.shape}")
    if f.ndim != 2 or f.shape[1] != 3:
        raise ValueError(f"faces: expected shape (F, 3), got {f.shape}")
    if f.size and not np.issubdtype(f.dtype, np.integer):
        raise TypeError(f"faces: expected an integer array, got dtype {f.dtype}")
    f = f.astype(np.int64, copy=False)
    if f.size and (f.min() < 0 or f.max() >= len(v)):
        raise ValueError(f"faces: indices must lie in [0, {len(v)}), got range [{f.min()}, {f.max()}]")
    if not np.isfinite(v).all():
        raise ValueError("vertices: contain non-finite values")
    return v, f


# ----------------------------------------------------------------------------- cleaning
@dataclass
class CleanMeshResult:
    """A cleaned mesh and how it maps to the input.

    vertices: (N', 3), faces: (F', 3) of the cleaned mesh.
    vertex_map: (N,) int64, new index of each input vertex (-1 if dropped as unreferenced).
    vertex_source: (N',) int64, the input vertex each new vertex copies.
    face_source: (F',) int64, the input face each kept face comes from.
    n_merged_vertices, n_degenerate_faces, n_duplicate_faces, n_unreferenced_vertices: what was removed.
    """

    vertices: np.ndarray
    faces: np.ndarray
    vertex_map: np.ndarray
    vertex_source: np.ndarray
    face_source: np.ndarray
    n_merged_vertices: int
    n_degenerate_faces: int
    n_duplicate_faces: int
    n_unreferenced_vertices: int

    def to_input_vertices(self, vertices_clean: np.ndarray, vertices_input: np.ndarray) -> np.ndarray:
        """Scatter (N', 3) positions of the cleaned mesh back to the input's (N, 3) vertex order.

        Dropped (unreferenced) input vertices keep their position from ``vertices_input``.
        """
        vertices_clean = np.asarray(vertices_clean)
        if vertices_clean.shape != self.vertices.shape:
            raise ValueError(
                f"vertices_clean: expected shape {self.vertices.shape}, got {vertices_clean.shape}")
        if len(vertices_input) != len(self.vertex_map):
            raise ValueError(
                f"vertices_input: expected {len(self.vertex_map)} rows, got {len(vertices_input)}")
        out = np.array(vertices_input, dtype=np.float64, copy=True)
        keep = self.vertex_map >= 0
        out[keep] = vertices_clean[self.vertex_map[keep]]
        return out


def clean_mesh(
    vertices,
    faces,
    merge_distance: float = MERGE_DISTANCE,
    min_area: float = EPS_AREA,
    drop_unreferenced: bool = True,
    groups=None,
) -> CleanMeshResult:
    """Merge coincident vertices, drop degenerate and duplicated faces (Open3D's ARAP needs this).

    vertices: (N, 3); faces: (F, 3).
    merge_distance: vertices closer than this (m) become one (the lowest index survives).
    min_area: faces with area below this (m^2), or with a repeated vertex after merging, are dropped.
    Duplicated faces (same vertex set, either orientation) keep their first occurrence.
    drop_unreferenced: also remove vertices no face uses.
    groups: optional (N,) int; only vertices of the same group merge (part ids: touching parts of a
    scene stay separate surfaces).
    """
    v, f = check_mesh(vertices, faces)
    n = len(v)
    # Merge: connected components of the "closer than merge_distance" graph, so chains merge too.
    pairs = cKDTree(v).query_pairs(merge_distance, output_type="ndarray") if n else np.zeros((0, 2), int)
    if groups is not None:
        g = np.asarray(groups)
        if g.shape != (n,):
            raise ValueError(f"groups: expected shape ({n},), got {g.shape}")
        pairs = pairs[g[pairs[:, 0]] == g[pairs[:, 1]]]
    graph = sp.coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    _, comp = connected_components(graph, directed=False)
    # Representative of each component: its lowest vertex index.
    rep = np.full(comp.max() + 1 if n else 0, n, dtype=np.int64)
    np.minimum.at(rep, comp, np.arange(n))
    merged_to = rep[comp]
    n_merged = int(n - len(rep))

    f2 = merged_to[f]
    repeated = (f2[:, 0] == f2[:, 1]) | (f2[:, 1] == f2[:, 2]) | (f2[:, 0] == f2[:, 2])
    area = 0.5 * np.linalg.norm(np.cross(v[f2[:, 1]] - v[f2[:, 0]], v[f2[:, 2]] - v[f2[:, 0]]), axis=1)
    degenerate = repeated | (area < min_area)
    kept = np.flatnonzero(~degenerate)
    _, first = np.unique(np.sort(f2[kept], axis=1), axis=0, return_index=True)
    kept_unique = kept[np.sort(first)]
    n_duplicate = int(len(kept) - len(kept_unique))

    used = np.zeros(n, dtype=bool)
    used[f2[kept_unique].ravel()] = True
    survivors = merged_to == np.arange(n)  # component representatives
    keep_vertex = survivors & used if drop_unreferenced else survivors
    new_index = np.full(n, -1, dtype=np.int64)
    new_index[keep_vertex] = np.arange(int(keep_vertex.sum()))
    vertex_map = new_index[merged_to]
    return CleanMeshResult(
        vertices=v[keep_vertex].copy(),
        faces=vertex_map[f2[kept_unique]],
        vertex_map=vertex_map,
        vertex_source=np.flatnonzero(keep_vertex),
        face_source=kept_unique,
        n_merged_vertices=n_merged,
        n_degenerate_faces=int(degenerate.sum()),
        n_duplicate_faces=n_duplicate,
        n_unreferenced_vertices=int((survivors & ~keep_vertex).sum()),
    )


# ----------------------------------------------------------------------------- normals
def face_normals(vertices, faces, normalize: bool = True):
    """Per-face normals (right-hand rule over the face's vertex order).

    vertices: (..., N, 3) NumPy or torch (then differentiable); faces: (F, 3) int.
    Returns (..., F, 3); unit length if ``normalize`` (zero for degenerate faces),
    else with length twice the face area.
    """
    is_torch = isinstance(vertices, torch.Tensor)
    if not is_torch:
        vertices = np.asarray(vertices, dtype=np.float64)
    if vertices.shape[-1] != 3 or vertices.ndim < 2:
        raise ValueError(f"vertices: expected shape (..., N, 3), got {tuple(vertices.shape)}")
    f = torch.as_tensor(faces, dtype=torch.long, device=vertices.device) if is_torch else np.asarray(faces)
    if f.ndim != 2 or f.shape[1] != 3:
        raise ValueError(f"faces: expected shape (F, 3), got {tuple(f.shape)}")
    a, b, c = (vertices[..., f[:, k], :] for k in range(3))
    if is_torch:
        n = torch.linalg.cross(b - a, c - a, dim=-1)
        return n / n.norm(dim=-1, keepdim=True).clamp(min=EPS_LENGTH**2) if normalize else n
    n = np.cross(b - a, c - a)
    if not normalize:
        return n
    return n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), EPS_LENGTH**2)


def vertex_normals(vertices, faces):
    """Area-weighted unit vertex normals.

    vertices: (..., N, 3) NumPy or torch (then differentiable); faces: (F, 3) int.
    Returns (..., N, 3); zero for vertices no face uses.
    """
    if not isinstance(vertices, torch.Tensor):
        vertices = np.asarray(vertices, dtype=np.float64)
    fn = face_normals(vertices, faces, normalize=False)  # length = 2 * area: area weighting for free
    if isinstance(vertices, torch.Tensor):
        f = torch.as_tensor(faces, dtype=torch.long, device=vertices.device)
        vn = torch.zeros_like(vertices)
        for k in range(3):
            vn = vn.index_add(-2, f[:, k], fn)
        return vn / vn.norm(dim=-1, keepdim=True).clamp(min=EPS_LENGTH**2)
    f = np.asarray(faces)
    n = vertices.shape[-2]
    fn_flat = fn.reshape(-1, *fn.shape[-2:])
    vn = np.zeros((fn_flat.shape[0], n, 3))
    for b in range(fn_flat.shape[0]):
        for d in range(3):
            w = np.repeat(fn_flat[b, :, d][None], 3, axis=0).ravel()
            vn[b, :, d] = np.bincount(f.T.ravel(), weights=w, minlength=n)
    vn = vn.reshape(vertices.shape)
    return vn / np.maximum(np.linalg.norm(vn, axis=-1, keepdims=True), EPS_LENGTH**2)


# ----------------------------------------------------------------------------- connectivity
def _faces_np(faces) -> np.ndarray:
    f = np.asarray(faces.detach().cpu() if isinstance(faces, torch.Tensor) else faces)
    if f.ndim != 2 or f.shape[1] != 3:
        raise ValueError(f"faces: expected shape (F, 3), got {f.shape}")
    return f.astype(np.int64, copy=False)


def _half_edges(f: np.ndarray) -> np.ndarray:
    """(3F, 2) directed edges a->b, b->c, c->a."""
    return np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]], axis=0)


def edges(faces) -> np.ndarray:
    """Unique undirected edges (E, 2), each sorted (i < j). faces: (F, 3)."""
    e = np.sort(_half_edges(_faces_np(faces)), axis=1)
    return np.unique(e, axis=0)


def edge_use_counts(faces) -> tuple[np.ndarray, np.ndarray]:
    """Unique undirected edges (E, 2), each sorted, and how many faces (F, 3) use each (E,)."""
    e = np.sort(_half_edges(_faces_np(faces)), axis=1)
    return np.unique(e, axis=0, return_counts=True)


def boundary_edges(faces) -> np.ndarray:
    """Undirected edges (E_b, 2) used by exactly one face. faces: (F, 3)."""
    u, counts = edge_use_counts(faces)
    return u[counts == 1]


def is_closed(faces) -> bool:
    """True when every edge is shared by exactly two faces (watertight, manifold edges)."""
    _, counts = edge_use_counts(faces)
    return bool(len(counts)) and bool((counts == 2).all())


def vertex_adjacency(faces, n_vertices: int) -> sp.csr_matrix:
    """Symmetric (N, N) boolean CSR adjacency of the mesh graph. faces: (F, 3)."""
    f = _faces_np(faces)
    if f.size and f.max() >= n_vertices:
        raise ValueError(f"faces: index {f.max()} out of range for n_vertices={n_vertices}")
    e = _half_edges(f)
    a = sp.coo_matrix((np.ones(len(e), dtype=bool), (e[:, 0], e[:, 1])), shape=(n_vertices, n_vertices))
    a = (a + a.T).tocsr()
    a.data[:] = True
    return a


def k_ring(faces, seed_mask, k: int, adjacency: sp.csr_matrix | None = None) -> np.ndarray:
    """Grow a vertex set by k rings of mesh neighbours.

    faces: (F, 3); seed_mask: (N,) bool; k >= 0.
    adjacency: optional precomputed :func:`vertex_adjacency` (reuse it for large scenes).
    Returns (N,) bool: every vertex within k edges of a seed.
    """
    seed = np.asarray(seed_mask)
    if seed.ndim != 1 or seed.dtype != bool:
        raise ValueError(f"seed_mask: expected a (N,) bool array, got shape {seed.shape} dtype {seed.dtype}")
    if k < 0:
        raise ValueError(f"k: expected >= 0, got {k}")
    adj = vertex_adjacency(faces, len(seed)) if adjacency is None else adjacency
    if adj.shape != (len(seed), len(seed)):
        raise ValueError(f"adjacency: expected shape ({len(seed)}, {len(seed)}), got {adj.shape}")
    mask = seed.copy()
    frontier = seed.copy()
    for _ in range(k):
        if not frontier.any():
            break
        grown = (adj @ frontier.astype(np.float64)) > 0
        frontier = grown & ~mask
        mask |= grown
    return mask


@dataclass
class SubMesh:
    """A face subset re-indexed to its own vertices.

    vertices: (n, 3); faces: (f, 3) into ``vertices``.
    vertex_ids: (n,) int64 index of each sub-mesh vertex in the full mesh.
    face_ids: (f,) int64 index of each sub-mesh face in the full mesh.
    """

    vertices: np.ndarray
    faces: np.ndarray
    vertex_ids: np.ndarray
    face_ids: np.ndarray


def submesh(vertices, faces, face_mask) -> SubMesh:
    """Extract the faces selected by face_mask (F,) bool, with their vertices re-indexed."""
    v, f = check_mesh(vertices, faces)
    face_mask = np.asarray(face_mask, dtype=bool)
    if face_mask.shape != (len(f),):
        raise ValueError(f"face_mask: expected shape ({len(f)},), got {face_mask.shape}")
    face_ids = np.flatnonzero(face_mask)
    vertex_ids, inverse = np.unique(f[face_ids].ravel(), return_inverse=True)
    return SubMesh(v[vertex_ids], inverse.reshape(-1, 3).astype(np.int64), vertex_ids, face_ids)


def subdivide(vertices, faces, iterations: int = 1) -> TriMesh:
    """Midpoint (1-to-4) subdivision; the surface is unchanged, only refined.

    vertices: (N, 3); faces: (F, 3). Original vertices keep their indices, so
    masks on the coarse mesh extend by padding. Used for scaling tests.
    """
    v, f = check_mesh(vertices, faces)
    for _ in range(iterations):
        e = np.sort(_half_edges(f), axis=1)
        uniq, inv = np.unique(e, axis=0, return_inverse=True)
        mid = len(v) + inv.reshape(3, -1).T  # (F, 3) midpoints of edges ab, bc, ca
        v = np.concatenate([v, 0.5 * (v[uniq[:, 0]] + v[uniq[:, 1]])], axis=0)
        a, b, c = f.T
        ab, bc, ca = mid.T
        f = np.concatenate([
            np.stack([a, ab, ca], 1), np.stack([ab, b, bc], 1),
            np.stack([ca, bc, c], 1), np.stack([ab, bc, ca], 1),
        ])
    return TriMesh(v, f)
