"""Tetrahedral meshes of a scene's soft parts, keeping the scene's surface vertices.

TetGen (through the ``tetgen`` package, the ``elastic`` extra) fills each closed soft part with
tetrahedra without splitting its surface (``nobisect``): the part's surface vertices come out as
the first nodes, unchanged and in order, so a displacement of the tet nodes is a displacement of
the scene vertices with no interpolation. Interior nodes are added for quality (radius-edge ratio
``MIN_RATIO``) and so that no tet is much larger than a regular one on the median surface edge.

TetGen itself is AGPL-3.0 (its wrapper is MIT); see the README. M tetrahedron nodes, E tetrahedra,
N scene vertices, F faces.
"""
from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mcd.elastic.fem import tet_volumes
from mcd.geometry.mesh import boundary_edges, check_mesh, edges

__all__ = ["PartTetMesh", "TetrahedralisationError", "tetrahedralise", "soft_part_meshes", "MIN_RATIO"]

#: TetGen's bound on a tet's circumradius over its shortest edge (its quality switch ``-q``).
MIN_RATIO = 1.5


class TetrahedralisationError(ValueError):
    """A soft part that cannot be filled with tetrahedra (open or self-intersecting surface)."""


@dataclass
class PartTetMesh:
    """The tetrahedral mesh of one soft part.

    name: what messages call the part (its label and part id). part_id: the scene's part id.
    nodes: (M, 3) m, scene frame; its first ``len(scene_index)`` rows are the part's scene vertices.
    tets: (E, 4) int64, positive volumes. scene_index: (Ns,) int64, the scene vertex of node i < Ns.
    surface_faces: (Fs, 3) int64, the part's scene faces over node indices.
    """

    name: str
    part_id: int
    nodes: np.ndarray
    tets: np.ndarray
    scene_index: np.ndarray
    surface_faces: np.ndarray

    @property
    def n_surface(self) -> int:
        return len(self.scene_index)


def _run_tetgen(v: np.ndarray, f: np.ndarray, options: dict, name: str) -> tuple[np.ndarray, np.ndarray]:
    """TetGen in a child process: on a self-intersecting surface it corrupts its heap and aborts."""
    if importlib.util.find_spec("tetgen") is None:  # pragma: no cover - the elastic extra is in the test install
        raise ImportError("the elastic model needs TetGen: pip install 'mocapdeform[elastic]' "
                          "(the tetgen package; TetGen is AGPL-3.0, see the README)")
    with tempfile.TemporaryDirectory(prefix="mcd-tetgen-") as tmp:
        src, dst = Path(tmp) / "surface.npz", Path(tmp) / "tets.npz"
        np.savez(src, vertices=v, faces=f.astype(np.int32), options=json.dumps(options))
        run = subprocess.run([sys.executable, str(Path(__file__).with_name("_tetgen_worker.py")), str(src), str(dst)],
                             capture_output=True, text=True, cwd=tmp)   # TetGen drops files in its cwd
        if run.returncode != 0:
            why = run.stderr.strip().splitlines()[-1] if run.stderr.strip() else f"exit status {run.returncode}"
            if run.returncode < 0 or run.returncode == 134:
                why = (f"TetGen crashed ({why}); the usual cause is a self-intersecting or degenerate surface")
            raise TetrahedralisationError(f"{name}: TetGen cannot fill the surface: {why}")
        with np.load(dst) as out:
            return out["nodes"], out["tets"]


def tetrahedralise(vertices, faces, name: str = "surface") -> tuple[np.ndarray, np.ndarray]:
    """(nodes (M, 3), tets (E, 4)) filling the closed surface ``vertices`` (Ns, 3) / ``faces`` (F, 3).

    ``nodes[:Ns]`` equals ``vertices`` exactly. Raises TetrahedralisationError naming ``name`` when the
    surface is open or non-manifold, or TetGen refuses it (self-intersections).
    """
    v, f = check_mesh(vertices, faces)
    if not len(f):
        raise TetrahedralisationError(f"{name}: has no faces; expected a closed surface")
    open_edges = boundary_edges(f)
    if len(open_edges):
        raise TetrahedralisationError(f"{name}: the surface is open ({len(open_edges)} boundary edges, first "
                                      f"{open_edges[0].tolist()}); the elastic model needs a closed surface")
    e = edges(f)
    if len(e) * 2 != 3 * len(f):
        raise TetrahedralisationError(f"{name}: the surface has non-manifold edges (shared by more than two "
                                      "faces); the elastic model needs a closed manifold surface")
    used = np.unique(f)
    if len(used) != len(v):
        raise TetrahedralisationError(f"{name}: {len(v) - len(used)} vertices belong to no face")
    h = float(np.median(np.linalg.norm(v[e[:, 0]] - v[e[:, 1]], axis=1)))
    options = dict(nobisect=True, quality=True, minratio=MIN_RATIO, maxvolume=h ** 3 / (6.0 * np.sqrt(2.0)),
                   quiet=True)
    nodes, tets = _run_tetgen(v, f, options, name)
    if len(nodes) < len(v) or not np.array_equal(nodes[:len(v)], v):
        raise TetrahedralisationError(f"{name}: TetGen changed the surface vertices; expected them kept")
    vol = tet_volumes(nodes, tets)
    if not len(tets) or vol.min() <= 0:
        raise TetrahedralisationError(f"{name}: TetGen returned {int((vol <= 0).sum())} inverted tetrahedra")
    return nodes, tets


def soft_part_meshes(vertices, faces, deformable, part_ids, names: dict[int, str] | None = None
                     ) -> list[PartTetMesh]:
    """One PartTetMesh for every scene part with a deformable vertex.

    vertices: (N, 3); faces: (F, 3); deformable: (N,) bool; part_ids: (N,) int, one closed surface
    each (mcd.io.SceneMesh). names: optional part id -> what messages call the part.
    """
    v, f = check_mesh(vertices, faces)
    soft = np.asarray(deformable, dtype=bool)
    pid = np.asarray(part_ids)
    if soft.shape != (len(v),) or pid.shape != (len(v),):
        raise ValueError(f"deformable, part_ids: expected shape ({len(v)},), got {soft.shape}, {pid.shape}")
    out = []
    for p in np.unique(pid[soft]):
        name = (names or {}).get(int(p), f"part {int(p)}")
        ids = np.flatnonzero(pid == p)
        local = np.full(len(v), -1, dtype=np.int64)
        local[ids] = np.arange(len(ids))
        inside = (pid[f] == p)
        if (inside.any(axis=1) & ~inside.all(axis=1)).any():
            raise TetrahedralisationError(f"{name}: some faces join it to another part; expected one "
                                          "closed surface per part id")
        pf = local[f[inside.all(axis=1)]]
        nodes, tets = tetrahedralise(v[ids], pf, name)
        out.append(PartTetMesh(name=name, part_id=int(p), nodes=nodes, tets=tets, scene_index=ids,
                               surface_faces=pf))
    return out
