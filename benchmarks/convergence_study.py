"""Resolution study of the ground-truth soft-body simulation: is the shipped physics converged?

For every furniture type and its typical motion (sofa / stool: sit_down, bed / beanbag: lie_down;
the benchmark adult, edge 0.03 m, a few frames, the last one compared), each discretisation axis
is refined in turn from the shipped setting while the others stay shipped:

* ``surface``: node spacing along a soft part's two longest axes;
* ``thickness``: node spacing through its shortest axis;
* ``dof``: trilinear, quadratic (cells of two node spacings, so the same nodes) and full dofs;
* ``timestep`` and ``tolerance`` (constraint solver);
* ``proxies``: spheres of the body's collision proxy (None: one on every body vertex), and
  ``proxy_subdivisions``: spheres on every vertex of the body mesh subdivided once more;
* ``settle_speed``, ``settle_force``: the settling loop's equilibrium tolerances;
* ``sampling`` (not a refinement): another start of the proxy spheres' sampling, whose change is the
  noise floor that a sampled proxy puts on the ground truth (0 by construction at the default
  proxy, which samples nothing; use it with ``--base n_spheres=2000``).

Each level is compared with the next finer level of its axis over the region that the finer one
moves more than 5 mm (``synth.physics.convergence``): mean and p95 change of the deformed surface,
the region's mean displacement, and whether the change is inside the tolerance (5 % of that
displacement and at most 2 mm). Also per level: deepest sink, force / weight, flex dofs, CPU
seconds per simulated frame. A level that fails (MuJoCo out of memory, a frame not certified) is
reported with its reason, the study goes on.

Run: OMP_NUM_THREADS=1 .venv/bin/python benchmarks/convergence_study.py [--types sofa stool bed beanbag]
       [--axes surface thickness dof timestep tolerance proxies] [--frames 4] [--json out.json]
       [--doc docs/ground-truth-convergence.md] [--plot docs/img/convergence.png]

``--render A.json B.json`` prints the tables of earlier runs. ``--levels`` replaces an axis' levels, e.g. ``--levels thickness=0.2,0.1,0.05``; ``--base`` refines from
other settings than the shipped ones, e.g. ``--base mjcf.dof=quadratic``, or
``--base mjcf.grid_pins=contact`` to hold an interpolated flex's grid only where its part's
pinned tet nodes are (the beanbag's floor footprint) instead of on its whole pinned faces
(``synth.physics.config.MjcfOptions``).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_physics import run  # noqa: E402

from mcd.body import load_body_model  # noqa: E402
from synth.physics.certificate import SimulationError  # noqa: E402
from synth.physics.config import SimConfig  # noqa: E402
from synth.physics.convergence import surface_change  # noqa: E402

#: axis -> (config path, levels from the shipped value to finer ones).
AXES = {
    "surface": ("mjcf.node_spacing", [0.05, 0.035, 0.025]),
    "thickness": ("mjcf.thickness_spacing", [0.2, 0.1, 0.05]),
    "dof": ("mjcf.dof", ["trilinear", "quadratic"]),
    "timestep": ("mjcf.timestep", [0.004, 0.002]),
    "tolerance": ("mjcf.tolerance", [1e-6, 1e-8]),
    "proxies": ("n_spheres", [2000, None]),
    "proxy_subdivisions": ("proxy_subdivisions", [None, 1]),
    "settle_speed": ("settle.speed_tol", [0.005, 0.001]),
    "settle_force": ("settle.force_tol", [0.02, 0.005]),
    # Not a refinement: another start of the proxy spheres' sampling, the noise floor of the proxies.
    "sampling": ("sim_seed", [0, 5000]),
}
TYPES = ("stool", "sofa", "bed", "beanbag")
#: What simulate_level returns besides a row's figures: the meshes and the last frame's surfaces.
SIMULATED = ("rest", "soft", "last", "mesh", "body_last")


def with_value(config: SimConfig, path: str, value) -> SimConfig:
    """``config`` with the dotted field ``path`` set to ``value``."""
    head, _, rest = path.partition(".")
    if not rest:
        return dataclasses.replace(config, **{head: value})
    return dataclasses.replace(config, **{head: with_value(getattr(config, head), rest, value)})


def level_setting(base: SimConfig, path: str, value) -> tuple[SimConfig, int]:
    """(SimConfig, proxy sampling seed) of one level: ``base`` refined at ``path``; the seed is the
    ``sim_seed`` axis' own value, 0 on every other axis."""
    return (base, value) if path == "sim_seed" else (with_value(base, path, value), 0)


def simulate_level(furniture_type: str, frames: int, setting: tuple[SimConfig, int], body) -> dict:
    """One simulation of ``setting`` (SimConfig, proxy sampling seed); its last frame and figures,
    or the reason it failed."""
    config, sim_seed = setting
    c0 = time.process_time()
    try:
        build, gt, wall = run(furniture_type, frames, 0.03, body, config=config, sim_seed=sim_seed)
    except (SimulationError, ValueError, RuntimeError) as err:
        return {"error": f"{type(err).__name__}: {err}"}
    cert = gt.certificates[-1]
    return {"rest": build.mesh.vertices, "soft": build.mesh.deformable, "last": gt.scene_vertices[-1],
            "mesh": build.mesh, "body_last": gt.vertices[-1],
            "sink": cert["sink"], "force_ratio": cert["force_ratio"], "n_dof": gt.sim_meta["n_dof"],
            "certified": sum(c["passed"] for c in gt.certificates), "frames": frames,
            "balanced": sum(c["balanced"] for c in gt.certificates), "torque_arm": cert["torque_arm"],
            "com_support_margin": cert["com_support_margin"],
            "cpu_per_frame": (time.process_time() - c0) / frames, "wall": wall,
            "failures": sorted({f for c in gt.certificates for f in c["failures"]})}


def study(types, axes, frames: int, body, base: SimConfig | None = None, log=print, on_rows=None) -> list[dict]:
    """Rows (type, axis, level, figures, change against the next finer level); ``base``: the
    settings every axis is refined from (the shipped ``SimConfig()`` by default); ``on_rows``
    receives the rows so far after every axis (a long study keeps what it measured)."""
    base = base or SimConfig()
    shipped_base = base == SimConfig()
    rows = []
    for ft in types:
        base_run = None  # the base setting is a level of every axis: simulated once per type
        for axis in axes:
            path, levels = AXES[axis]
            is_base = [level_setting(base, path, v) == (base, 0) for v in levels]
            runs = []
            for value, at_base in zip(levels, is_base):
                if at_base and base_run is not None:
                    runs.append(base_run)
                    continue
                log(f"  {ft} {axis}={value} ...")
                runs.append(simulate_level(ft, frames, level_setting(base, path, value), body))
                if at_base:
                    base_run = runs[-1]
            for i, (value, r) in enumerate(zip(levels, runs)):
                row = {"type": ft, "axis": axis, "level": value, "base": is_base[i],
                       "shipped": is_base[i] and shipped_base}
                row.update({k: v for k, v in r.items() if k not in SIMULATED})
                finer = runs[i + 1] if i + 1 < len(runs) else None
                if "error" not in r and finer is not None and "error" not in finer:
                    row["change"] = surface_change(r["rest"], r["last"], finer["last"], r["soft"]).to_dict()
                rows.append(row)
                log("    " + format_row(row))
            if on_rows is not None:
                on_rows(rows)
    return rows


def level_label(row: dict, shipped: str = " (shipped)", base: str = " (base)") -> str:
    """A row's level as the tables print it, tagged when it is the shipped or the base setting."""
    level = {"proxies": "every vertex", "proxy_subdivisions": "auto"}.get(row["axis"]) if row["level"] is None \
        else row["level"]
    return f"{level}{shipped if row['shipped'] else base if row.get('base') else ''}"


def format_row(row: dict) -> str:
    row = dict(row, level=level_label(row))
    if "error" in row:
        return f"| {row['type']} | {row['axis']} | {row['level']} | failed: {row['error'][:120]} | | | | | | |"
    ch = row.get("change")
    change = (f"{1e3 * ch['mean']:.2f} / {1e3 * ch['p95']:.2f} | {1e3 * ch['displacement']:.1f} | "
              f"{100 * ch['relative']:.1f} % {'yes' if ch['within'] else '**no**'}") if ch else "(finest) | | "
    return (f"| {row['type']} | {row['axis']} | {row['level']} | {change} | "
            f"{100 * row['sink']:.2f} | {row['force_ratio']:.3f} | {row['n_dof']} | {row['cpu_per_frame']:.2f} | "
            f"{row['certified']}/{row['frames']} |")


HEADER = ("| type | axis | level | change to next finer, mean / p95 mm | region displacement mm | "
          "relative, within | sink cm | F/W | flex dofs | CPU s/frame | certified |\n"
          "|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|")


def plot(rows: list[dict], path: Path) -> None:
    """One panel per axis: the change of each level against the next finer one, in % of the
    region's displacement (what the tolerance reads; the dashed line is GT_CONVERGENCE_REL)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from mcd.tolerances import GT_CONVERGENCE_REL

    axes = [a for a in dict.fromkeys(r["axis"] for r in rows) if any("change" in r for r in rows if r["axis"] == a)]
    cols = min(4, len(axes))
    nrows = -(-len(axes) // cols)
    fig, ax = plt.subplots(nrows, cols, figsize=(3.4 * cols, 3.0 * nrows), squeeze=False)
    for a, axis in zip(ax.ravel(), axes):
        for ft in dict.fromkeys(r["type"] for r in rows):
            pts = [(level_label(r, shipped="*", base="*"), 100 * r["change"]["relative"])
                   for r in rows if r["axis"] == axis and r["type"] == ft and "change" in r]
            if pts:
                a.plot([p[0] for p in pts], [p[1] for p in pts], "o-", label=ft)
        a.axhline(100 * GT_CONVERGENCE_REL, color="k", lw=0.8, ls="--")
        a.set_title(axis, fontsize=10)
        a.tick_params(labelsize=8)
    for a in ax.ravel()[len(axes):]:
        a.axis("off")
    for a in ax[:, 0]:
        a.set_ylabel("change to next finer, % of displacement", fontsize=8)
    ax.ravel()[0].legend(fontsize=8)
    fig.suptitle("level (* shipped or base) against its next finer level", fontsize=9)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.stem + ".tmp.png")
    fig.savefig(tmp, dpi=110)
    os.replace(tmp, path)


def _parse(text: str, examples: list):
    """A command-line level as the type of the axis' other levels ("None" for None)."""
    if text == "None":
        return None
    kinds = {type(v) for v in examples if v is not None}
    for kind in (int, float, str):
        if kind in kinds:
            return kind(text)
    return int(text) if text.isdigit() else text


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--types", nargs="*", default=list(TYPES), choices=TYPES)
    ap.add_argument("--axes", nargs="*", default=list(AXES), choices=list(AXES))
    ap.add_argument("--levels", nargs="*", default=[], help="axis=v1,v2,... from coarse to fine")
    ap.add_argument("--base", nargs="*", default=[],
                    help="path=value settings refined from, e.g. mjcf.dof=quadratic, mjcf.grid_pins=contact")
    ap.add_argument("--frames", type=int, default=4)
    ap.add_argument("--json", type=Path)
    ap.add_argument("--render", type=Path, nargs="*", help="print the tables of saved --json files, simulate nothing")
    ap.add_argument("--plot", type=Path)
    args = ap.parse_args()
    if args.frames < 1:
        ap.error(f"--frames: expected at least 1, got {args.frames}")
    if args.render:
        rendered = []
        for path in args.render:
            print(f"\n{path.name}\n\n{HEADER}")
            for row in json.loads(path.read_text()):
                print(format_row(row))
                rendered.append(row)
        if args.plot:
            plot(rendered, args.plot)
        return
    for spec in args.levels:
        axis, _, values = spec.partition("=")
        AXES[axis] = (AXES[axis][0], [_parse(v, AXES[axis][1]) for v in values.split(",")])
    base = SimConfig()
    for spec in args.base:
        path, _, value = spec.partition("=")
        head, _, rest = path.partition(".")
        current = getattr(getattr(base, head), rest) if rest else getattr(base, head)
        base = with_value(base, path, _parse(value, [current]))
    body = load_body_model("anny", "full")
    print(f"load average {os.getloadavg()[0]:.1f}, {args.frames} frames per run")
    def save(rows):
        if args.json:
            tmp = args.json.with_name(args.json.name + ".tmp")
            tmp.write_text(json.dumps(rows, indent=1, allow_nan=False))
            os.replace(tmp, args.json)

    rows = study(args.types, args.axes, args.frames, body, base, on_rows=save)
    print("\n" + HEADER)
    for row in rows:
        print(format_row(row))
    if args.plot:
        plot(rows, args.plot)


if __name__ == "__main__":
    main()
