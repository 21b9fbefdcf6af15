"""Quick matplotlib preview of a scene mesh (for visual checks and docs, not for datasets)."""
from __future__ import annotations

import os
import tempfile

import numpy as np

from mcd.geometry.mesh import face_normals
from mcd.io.structures import SceneMesh

__all__ = ["save_scene_preview"]

_PALETTE = {
    "floor": (0.82, 0.80, 0.76), "wall": (0.90, 0.90, 0.88), "table": (0.55, 0.40, 0.25),
    "cabinet": (0.45, 0.35, 0.30), "box": (0.70, 0.55, 0.35),
}
_SOFT = (0.80, 0.35, 0.30)
_RIGID = (0.35, 0.38, 0.45)


def save_scene_preview(mesh: SceneMesh, path: str, vertices: np.ndarray | None = None,
                       focus: np.ndarray | None = None, radius: float = 1.4, elev: float = 22.0,
                       azim: float = 60.0, dpi: int = 80, size=(6.0, 4.5)) -> None:
    """Write a shaded PNG of the scene, labels coloured, soft parts in red.

    vertices: (N, 3) optional deformed positions (default: the rest mesh). focus: (3,) point
    the view centres on (default: centre of the deformable vertices). radius: half-size of
    the view box (m). Faces farther than ``radius`` from ``focus`` are skipped.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    v = mesh.vertices if vertices is None else np.asarray(vertices, dtype=np.float64)
    if v.shape != mesh.vertices.shape:
        raise ValueError(f"vertices: expected shape {mesh.vertices.shape}, got {v.shape}")
    if focus is None:
        focus = v[mesh.deformable].mean(axis=0) if mesh.deformable.any() else v.mean(axis=0)
    tri = v[mesh.faces]
    keep = np.all(np.abs(tri - focus) < radius, axis=(1, 2))
    tri, faces = tri[keep], mesh.faces[keep]
    label = mesh.labels[faces[:, 0]]
    soft = mesh.deformable[faces[:, 0]]
    base = np.array([_SOFT if s else _PALETTE.get(mesh.label_names[l], _RIGID) for l, s in zip(label, soft)])
    n = face_normals(v, faces)
    light = np.array([0.4, -0.5, 0.77])
    shade = 0.45 + 0.55 * np.clip(n @ (light / np.linalg.norm(light)), 0, 1)
    colours = np.clip(base * shade[:, None], 0, 1)

    fig = plt.figure(figsize=size, dpi=dpi)
    ax = fig.add_subplot(111, projection="3d")
    ax.add_collection3d(Poly3DCollection(tri, facecolors=colours, edgecolors=colours * 0.85, linewidths=0.1))
    lo, hi = focus - radius, focus + radius
    ax.set_xlim(lo[0], hi[0]), ax.set_ylim(lo[1], hi[1]), ax.set_zlim(lo[2], hi[2])
    ax.set_box_aspect((1, 1, 1))
    ax.view_init(elev=elev, azim=azim)
    ax.set_axis_off()
    fig.tight_layout(pad=0)
    directory = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(suffix=".png", dir=directory)
    os.close(fd)
    try:
        fig.savefig(tmp, dpi=dpi)
        os.chmod(tmp, 0o644)  # mkstemp creates owner-only files
        os.replace(tmp, path)
    finally:
        plt.close(fig)
        if os.path.exists(tmp):
            os.remove(tmp)
