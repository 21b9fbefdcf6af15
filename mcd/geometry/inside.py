"""Inside/outside tests and signed distance for closed (watertight) meshes.

Open3D decides inside by counting ray crossings, which is exact for a closed
surface but wrong where closed parts overlap (a point inside two parts counts
an even number of crossings). Scenes made of several touching or overlapping
parts are therefore tested part by part and combined. Q query points.
"""
from __future__ import annotations

import numpy as np
import open3d as o3d

from mcd.geometry.mesh import as_points, check_mesh, is_closed
from mcd.geometry.raycast import build_o3d_scene

__all__ = ["InsideIndex", "inside_mask", "signed_distance"]


def _face_parts(faces: np.ndarray, part_ids, n_vertices: int) -> np.ndarray:
    parts = np.asarray(part_ids)
    if parts.shape != (n_vertices,):
        raise ValueError(f"part_ids: expected shape ({n_vertices},), got {parts.shape}")
    fp = parts[faces]
    if (fp != fp[:, :1]).any():
        raise ValueError(
            "part_ids: a face joins vertices of different parts; parts must be separate surfaces")
    return fp[:, 0]


class InsideIndex:
    """Inside test and signed distance against a closed mesh, or a union of closed parts.

    vertices: (N, 3); faces: (F, 3), outward-oriented.
    part_ids: optional (N,) int, one closed surface per id (e.g. ``SceneMesh.part_ids``);
    a point is inside the scene when it is inside any part.
    check_closed: raise ValueError when a part is not watertight (the test is then meaningless).
    nsamples: rays per query for Open3D's crossing count (majority vote; odd, 3 guards
    against rays grazing edges).
    """

    def __init__(self, vertices, faces, part_ids=None, check_closed: bool = True, nsamples: int = 3):
        v, f = check_mesh(vertices, faces)
        if nsamples < 1 or nsamples % 2 == 0:
            raise ValueError(f"nsamples: expected a positive odd number, got {nsamples}")
        self.nsamples = nsamples
        if part_ids is None:
            groups = [np.arange(len(f))]
        else:
            fp = _face_parts(f, part_ids, len(v))
            groups = [np.flatnonzero(fp == p) for p in np.unique(fp)]
        self.scenes = []
        for g in groups:
            if check_closed and not is_closed(f[g]):
                raise ValueError(
                    f"mesh part with {len(g)} faces is not closed (some edge is not shared by exactly two "
                    "faces); inside tests need watertight surfaces")
            self.scenes.append(build_o3d_scene(v, f[g]))

    def signed_distance(self, queries) -> np.ndarray:
        """queries: (Q, 3) -> (Q,) distance to the surface, negative inside (metres).

        With several parts: the minimum over parts (the union's signed distance
        outside and, inside, the depth within the deepest-containing part).
        """
        q = as_points(queries, "queries")
        if q.ndim != 2:
            raise ValueError(f"queries: expected shape (Q, 3), got {q.shape}")
        qt = o3d.core.Tensor(q.astype(np.float32))
        sd = [s.compute_signed_distance(qt, nsamples=self.nsamples).numpy() for s in self.scenes]
        return np.min(np.stack(sd), axis=0).astype(np.float64)

    def contains(self, queries) -> np.ndarray:
        """queries: (Q, 3) -> (Q,) bool, True strictly inside a closed part."""
        q = as_points(queries, "queries")
        if q.ndim != 2:
            raise ValueError(f"queries: expected shape (Q, 3), got {q.shape}")
        qt = o3d.core.Tensor(q.astype(np.float32))
        inside = np.zeros(len(q), dtype=bool)
        for s in self.scenes:
            inside |= s.compute_occupancy(qt, nsamples=self.nsamples).numpy() > 0.5
        return inside


def inside_mask(vertices, faces, queries, part_ids=None) -> np.ndarray:
    """One-off inside test: (Q,) bool for queries (Q, 3) against a closed mesh (N, 3)/(F, 3)."""
    return InsideIndex(vertices, faces, part_ids=part_ids).contains(queries)


def signed_distance(vertices, faces, queries, part_ids=None) -> np.ndarray:
    """One-off signed distance (Q,), negative inside, of queries (Q, 3) to a closed mesh."""
    return InsideIndex(vertices, faces, part_ids=part_ids).signed_distance(queries)
