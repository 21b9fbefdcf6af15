"""Pose a default body in a seated pose; write a PLY mesh and a PNG picture of it."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch


@dataclass
class DemoBodyFiles:
    ply: Path
    png: Path


SEATED = {"upperleg01.L": (-1.45, 0, 0), "upperleg01.R": (-1.45, 0, 0),
          "lowerleg01.L": (1.5, 0, 0), "lowerleg01.R": (1.5, 0, 0),
          "upperarm01.L": (0, 0.9, 0), "upperarm01.R": (0, -0.9, 0)}


def seated_params(model):
    p = model.default_params(1)
    for bone, rotvec in SEATED.items():
        p.pose[0, model.pose_index([bone])[0]] = torch.tensor(rotvec)
    return p


def pose_and_write(out_dir: Path) -> DemoBodyFiles:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import trimesh

    from mcd.body import PART_NAMES, load_body_model

    out_dir.mkdir(parents=True, exist_ok=True)
    model = load_body_model("anny", "full")
    with torch.no_grad():
        vertices = model(seated_params(model)).vertices[0].numpy()
    faces = model.faces.numpy()
    ply = out_dir / "body.ply"
    trimesh.Trimesh(vertices, faces, process=False).export(ply.with_suffix(".tmp.ply"))
    ply.with_suffix(".tmp.ply").replace(ply)

    labels = model.part_labels.numpy()
    colours = plt.get_cmap("tab20")(labels[faces[:, 0]] / max(len(PART_NAMES) - 1, 1))
    fig = plt.figure(figsize=(8, 5))
    for k, (elev, azim) in enumerate(((10, -60), (10, 30))):
        ax = fig.add_subplot(1, 2, k + 1, projection="3d")
        tri = ax.plot_trisurf(vertices[:, 0], vertices[:, 1], vertices[:, 2], triangles=faces, linewidth=0)
        tri.set_facecolors(colours)
        ax.view_init(elev=elev, azim=azim)
        ax.set_box_aspect(np.ptp(vertices, axis=0))
        ax.set_axis_off()
    fig.suptitle("Anny body, seated pose, coloured by body part")
    png = out_dir / "body.png"
    fig.savefig(png.with_suffix(".tmp.png"), dpi=90, format="png")
    plt.close(fig)
    png.with_suffix(".tmp.png").replace(png)
    return DemoBodyFiles(ply=ply, png=png)
