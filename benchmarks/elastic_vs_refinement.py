"""Does the elastic model agree better with a finer ground truth? Its region ratio per simulation level.

For each furniture type with its typical motion (as ``convergence_study.py``: the benchmark adult,
4 frames, soft-part edge 3 cm), the ground truth is simulated at the shipped resolution and at finer
levels of one axis. At every level the elastic model (``mcd.elastic``, nominal Poisson's ratio 0.3)
is pressed by that level's own settled body of the last frame; the region ratio is its region
deformation error over the rest mesh's. A ratio that falls as the simulation is refined says part
of the elastic model's disagreement is the ground truth's own discretisation error
(docs/ground-truth-convergence.md).

Run: OMP_NUM_THREADS=1 .venv/bin/python benchmarks/elastic_vs_refinement.py --out rows.json
     [--types beanbag sofa] [--axis thickness] [--levels 0.2 0.1 0.05]
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
from convergence_study import AXES, TYPES, level_setting, simulate_level  # noqa: E402

from deformation_ceiling import elastic_parts  # noqa: E402

from mcd.body import load_body_model  # noqa: E402
from mcd.elastic import BodySurface  # noqa: E402
from mcd.io._files import write_json  # noqa: E402
from synth.physics.config import SimConfig  # noqa: E402
from validation.metrics import scene_deformation_error  # noqa: E402


def elastic_ratio(sim: dict, body_vertices: np.ndarray, faces: np.ndarray, poisson: float = 0.3) -> float:
    """Region ratio of the elastic model pressed by ``body_vertices`` (V, 3) on one simulated level."""
    rest, gt = sim["mesh"], sim["last"]
    pred = rest.vertices.copy()
    body = BodySurface(body_vertices, faces)
    for part in elastic_parts(rest, np.asarray(sim["soft"], dtype=bool), poisson):
        sol = part.solve(body, approach=[0.0, 0.0, 1.0])
        pred[part.mesh.scene_index] += sol.displacement[:part.mesh.n_surface]
    before = scene_deformation_error(rest.vertices[None], gt[None], rest.vertices)
    after = scene_deformation_error(pred[None], gt[None], rest.vertices)
    region = before.region_mask
    return float(after.per_vertex_mm[region].sum() / before.per_vertex_mm[region].sum())


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, required=True, help="JSON rows, rewritten after every level")
    ap.add_argument("--types", nargs="+", default=list(TYPES), choices=TYPES)
    ap.add_argument("--axis", default="thickness", choices=sorted(AXES))
    ap.add_argument("--levels", nargs="+", type=float, help="levels of the axis (default: the study's)")
    ap.add_argument("--frames", type=int, default=4)
    args = ap.parse_args()
    path, default_levels = AXES[args.axis]
    levels = args.levels or default_levels
    body = load_body_model("anny", "full")
    faces = body.faces.numpy()
    rows = []
    for kind in args.types:
        for level in levels:
            sim = simulate_level(kind, args.frames, level_setting(SimConfig(), path, level), body)
            row = {"type": kind, "axis": args.axis, "level": level}
            if "error" in sim:
                row["error"] = sim["error"]
            else:
                row.update(region_ratio=elastic_ratio(sim, sim["body_last"], faces), sink=sim["sink"],
                           cpu_per_frame=sim["cpu_per_frame"])
            rows.append(row)
            print(json.dumps(row), flush=True)
            write_json(args.out, rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
