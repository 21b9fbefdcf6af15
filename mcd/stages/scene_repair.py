"""Real-scan scene meshes, repaired once at input for every stage and the evaluator.

Scans come with duplicated vertices (cracks), zero-area and duplicated triangles and non-manifold
edges. The repair keeps the vertex array (its order and N: results and ground truth are written over
the input topology) and changes only the faces and flags. Shapes: N scene vertices, F faces.
"""
from __future__ import annotations

import dataclasses
import warnings
from dataclasses import dataclass

import numpy as np
from scipy.sparse.csgraph import connected_components

from mcd.geometry.mesh import check_mesh, clean_mesh, edge_use_counts, vertex_adjacency
from mcd.io.structures import SceneMesh

__all__ = ["SceneRepair", "SceneRepairWarning", "part_name", "repair_scene"]


class SceneRepairWarning(UserWarning):
    """A scene mesh had defects: it was repaired, or a deformable part of it was made rigid."""


@dataclass(frozen=True)
class SceneRepair:
    """A repaired scene and what was done to it.

    scene: the repaired SceneMesh, the input object itself when nothing was wrong.
    n_merged_vertices: vertices coincident with another of their part; faces now use the survivor
        (the lowest index) and the merged vertex is left unreferenced, so it must follow its survivor
        wherever a deformed scene is written.
    n_degenerate_faces, n_duplicate_faces: triangles dropped (zero area or a repeated corner after
        merging; the same corners as an earlier face, either orientation).
    n_nonmanifold_edges: edges shared by more than two faces, after the repair.
    rigid_parts: the deformable parts with such edges, made rigid (``part_name`` of each).
    open_parts: (sorted) part ids whose surface is not closed (boundary or non-manifold edges); inside
        tests cannot use them.
    part_ids_recomputed: a face joined two parts, so part_ids became the faces' connected components.
    """

    scene: SceneMesh
    n_merged_vertices: int
    n_degenerate_faces: int
    n_duplicate_faces: int
    n_nonmanifold_edges: int
    rigid_parts: tuple[str, ...]
    open_parts: tuple[int, ...]
    part_ids_recomputed: bool

    def counts(self) -> dict:
        """The repair as a JSON-ready dict (diagnostics, result configs)."""
        return {"merged_vertices": self.n_merged_vertices, "degenerate_faces": self.n_degenerate_faces,
                "duplicate_faces": self.n_duplicate_faces, "nonmanifold_edges": self.n_nonmanifold_edges,
                "rigid_parts": list(self.rigid_parts), "part_ids_recomputed": self.part_ids_recomputed}


def part_name(scene: SceneMesh, part_id: int) -> str:
    """What messages call a part: the label of its first vertex and its id, e.g. "sofa_seat (part 3)"."""
    first = int(np.flatnonzero(np.asarray(scene.part_ids) == part_id)[0])
    return f"{scene.label_names[int(scene.labels[first])]} (part {int(part_id)})"


def _components(faces: np.ndarray, survivor: np.ndarray) -> np.ndarray:
    """(N,) int32 connected component of each vertex over faces (F, 3); a vertex no face uses takes
    its survivor's (N,) component."""
    _, comp = connected_components(vertex_adjacency(faces, len(survivor)), directed=False)
    return comp[survivor].astype(np.int32)


def repair_scene(scene: SceneMesh, where: str) -> SceneRepair:
    """Merge coincident vertices within each part, drop degenerate and duplicated faces, and find
    non-manifold edges; a deformable part with any is made rigid, with a SceneRepairWarning naming it
    (``where`` names the scene in messages). A scene without defects comes back as the same object,
    with zero counts and no warning; an open part alone is no defect (``open_parts`` lists it).
    """
    if not isinstance(scene, SceneMesh):
        raise TypeError(f"{where}: expected a SceneMesh, got {type(scene).__name__}")
    v, f = check_mesh(scene.vertices, scene.faces)
    n = len(v)
    for name in ("labels", "deformable", "part_ids"):
        if np.shape(getattr(scene, name)) != (n,):
            raise ValueError(f"{where}: scene.{name}: expected shape ({n},), got {np.shape(getattr(scene, name))}")
    part_ids = np.asarray(scene.part_ids)
    # Coincident vertices of different parts are touching surfaces (a cushion on its frame), not cracks.
    clean = clean_mesh(v, f, groups=part_ids, drop_unreferenced=False)
    faces = clean.vertex_source[clean.faces]  # back to input vertex indices
    face_parts = part_ids[faces]
    recomputed = bool((face_parts != face_parts[:, :1]).any())
    if recomputed:
        part_ids = _components(faces, clean.vertex_source[clean.vertex_map])
    edges, uses = edge_use_counts(faces)  # once for both kinds of bad edge
    bad = edges[uses > 2]
    deformable = np.asarray(scene.deformable, dtype=bool)
    rigid = [int(p) for p in np.unique(part_ids[bad[:, 0]]) if deformable[part_ids == p].any()]
    repaired = scene
    if clean.n_merged_vertices or len(faces) != len(f) or recomputed or rigid:
        repaired = dataclasses.replace(scene, faces=faces, part_ids=part_ids,
                                       deformable=deformable & ~np.isin(part_ids, rigid))
    names = tuple(part_name(repaired, p) for p in rigid)
    open_edges = np.concatenate([edges[uses == 1], bad])
    result = SceneRepair(scene=repaired, n_merged_vertices=clean.n_merged_vertices,
                         n_degenerate_faces=clean.n_degenerate_faces, n_duplicate_faces=clean.n_duplicate_faces,
                         n_nonmanifold_edges=len(bad), rigid_parts=names,
                         open_parts=tuple(int(p) for p in np.unique(part_ids[open_edges[:, 0]])),
                         part_ids_recomputed=recomputed)
    if repaired is not scene:
        warnings.warn(_message(result, where, part_ids[bad[:, 0]], rigid), SceneRepairWarning, stacklevel=2)
    return result


def _message(repair: SceneRepair, where: str, edge_parts: np.ndarray, rigid: list[int]) -> str:
    done = [f"{v} {k}" for k, v in (("duplicated vertices merged", repair.n_merged_vertices),
                                    ("degenerate faces dropped", repair.n_degenerate_faces),
                                    ("duplicate faces dropped", repair.n_duplicate_faces)) if v]
    if repair.part_ids_recomputed:
        done.append("part_ids recomputed as connected components (a face joined two parts)")
    for p, name in zip(rigid, repair.rigid_parts):
        done.append(f"deformable part {name} has {int((edge_parts == p).sum())} non-manifold edges (shared by "
                    "more than two faces) and is treated as rigid")
    return f"{where}: scene mesh repaired: " + "; ".join(done)
