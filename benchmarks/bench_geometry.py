"""Geometry timings versus scene size (a benchmark script, not a test).

Scenes are subdivided ellipsoids of about 10k, 40k, 160k and 640k vertices (--max-level
sets how far). Per scene: index builds (raycaster, KD-tree, surface index), one frame's
queries (1,000 camera rays with all hits, 1,500 nearest-vertex queries, 1,500 closest
surface points), and ARAP on a fixed-size movable patch (build + 10 iterations).
Query and ARAP times should stay nearly flat as the scene grows; builds are one-off.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_geometry.py
"""
from __future__ import annotations

import argparse
import time

import numpy as np
import trimesh

from mcd.geometry import ArapSolver, MeshRaycaster, PointIndex, SurfaceIndex, subdivide


def _best_ms(fn, repeats: int = 3) -> float:
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return 1000.0 * best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--max-level", type=int, default=3, help="subdivision levels above the 10k base")
    args = ap.parse_args()
    base = trimesh.creation.icosphere(subdivisions=5)  # 10,242 vertices
    v0 = np.asarray(base.vertices) * [1.0, 0.6, 0.4] + [0.0, 0.0, 3.0]
    f0 = np.asarray(base.faces, dtype=np.int64)
    rng = np.random.default_rng(0)
    dirs = np.c_[rng.uniform(-0.15, 0.15, (1000, 2)), np.ones(1000)]
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    queries = v0[rng.choice(len(v0), 1500)] + rng.normal(scale=0.01, size=(1500, 3))
    print(f"{'N':>8} {'F':>9} | {'build ms: ray':>13} {'kd':>6} {'surf':>6} | {'query ms: hits':>14} "
          f"{'nn':>6} {'surf':>6} | {'ARAP ms: build':>14} {'solve':>6} {'cells':>6}")
    for level in range(args.max_level + 1):
        s = subdivide(v0, f0, iterations=level)
        v, f = s.vertices, s.faces
        t0 = time.perf_counter()
        rc = MeshRaycaster(v, f)
        rc.first_hit(np.zeros(3), dirs[:1])  # Open3D builds its BVH on the first query
        t_rc = 1000 * (time.perf_counter() - t0)
        t0 = time.perf_counter()
        kd = PointIndex(v)
        t_kd = 1000 * (time.perf_counter() - t0)
        t0 = time.perf_counter()
        si = SurfaceIndex(v, f)
        si.closest(queries[:1])
        t_si = 1000 * (time.perf_counter() - t0)
        q_hits = _best_ms(lambda: rc.all_hits(np.zeros(3), dirs))
        q_nn = _best_ms(lambda: kd.query(queries))
        q_si = _best_ms(lambda: si.closest(queries))
        # A patch of fixed area around the front pole: its vertex count grows with resolution.
        front = np.argmin(v[:, 2])
        movable = np.linalg.norm(v - v[front], axis=1) < 0.35
        handles = np.flatnonzero(np.linalg.norm(v - v[front], axis=1) < 0.12)
        t0 = time.perf_counter()
        solver = ArapSolver(v, f, movable, handles)
        t_ab = 1000 * (time.perf_counter() - t0)
        t_as = _best_ms(lambda: solver.solve(v[handles] + [0.0, 0.0, 0.03], iterations=10, tol=0.0), repeats=1)
        print(f"{len(v):>8} {len(f):>9} | {t_rc:>13.1f} {t_kd:>6.1f} {t_si:>6.1f} | {q_hits:>14.2f} "
              f"{q_nn:>6.2f} {q_si:>6.2f} | {t_ab:>14.1f} {t_as:>6.1f} {solver.n_cells:>6}")


if __name__ == "__main__":
    main()
