"""Assemble docs/benchmark.md from one `mcd bench` folder and the `mcd stress` JSONs.

The bench's report.md gives the tables and figures (copied to docs/img/benchmark/); its metrics.json
and run.json are copied beside the page; each stress_<axis>.json gives a table of PJE / non-collision
per level, and its PNG is copied too. The headline ratios of the page are computed from metrics.json.
An optional JSON of ``benchmarks/deformation_ceiling.py`` gives the section on what Stage 3 recovers
from the true bodies.

Run: .venv/bin/python benchmarks/benchmark_doc.py --bench BENCH_DIR --stress STRESS_DIR [--note TEXT]
     [--ceiling CEILING_JSON] [--docs docs]
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
from pathlib import Path

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from validation.report import FIGURES, display_name, ordered_methods  # noqa: E402
from validation.stress import AXES  # noqa: E402


def _level(x: float) -> str:
    return f"{x:g}"


def stress_section(path: Path, img: str) -> list[str]:
    """Markdown of one stress JSON: title, PJE / non-collision table, targets, plot link."""
    d = json.loads(path.read_text())
    axis, levels = d["axis"], d["levels"]
    lines = [f"### `{axis}` ({AXES[axis].unit})", "",
             "| method | " + " | ".join(_level(x) for x in levels) + " |",
             "|---|" + "---:|" * len(levels)]
    for m in ordered_methods(d["results"]):
        cells = []
        for row in d["results"][m]:
            pje, nc = row.get("pje_mm"), row.get("non_collision_pct")
            cells.append("–" if pje is None or nc is None else f"{pje:.1f} / {nc:.1f}")
        lines.append(f"| {display_name(m)} | " + " | ".join(cells) + " |")
    missed = [t for t in d["targets"] if not t["holds"]]
    if missed:
        held = "Targets missed: " + "; ".join(f"{t['target']} at {_level(t['level'])}" for t in missed)
    else:
        held = "All targets hold at every level"
    lines += ["", f"{held}; failures recorded: {int(d['failures'])}.", "",
              f"![PJE and non-collision against {axis}.]({img})", ""]
    return lines


def headline(metrics: dict) -> str:
    m = metrics["methods"]
    full, s12 = m["mcd_full"]["pje_mm"], m["mcd_s1s2"]["pje_mm"]
    ratios = ", ".join(f"/ `{b}` {full / m[b]['pje_mm']:.3f}" for b in ("prox", "posa") if b in m)
    region = m["mcd_full"]["deform_err_region_mm"] / metrics["undeformed"]["deform_err_region_mm"]
    return (f"Headline ratios (PJE): `mcd_s1s2` / `smplifyx` {s12 / m['smplifyx']['pje_mm']:.3f}; `mcd_full` / "
            f"`smplifyx` {full / m['smplifyx']['pje_mm']:.3f}, {ratios}. Region deformation error of `mcd_full` "
            f"against the undeformed rest mesh: {region:.3f}.")


def ceiling_section(path: Path) -> list[str]:
    """Markdown of one deformation_ceiling.py JSON: region ratio per sequence and variant, pooled."""
    d = json.loads(path.read_text())
    names = list(d["variants"])
    lines = ["## Deformation recovery from the true bodies", "",
             "[`benchmark_ceiling.json`](benchmark_ceiling.json), written by "
             f"`benchmarks/deformation_ceiling.py`: Stage 3 run from the ground-truth bodies and body contacts on "
             f"every {d['every']}th frame; region deformation error over the undeformed rest mesh's (lower is "
             "better), and in brackets the share of the rest mesh's region error outside the vertices Stage 3 "
             "moved, which no deformation of the moved area recovers. Variants: "
             + "; ".join(f"`{n}` {json.dumps(d['variants'][n]) if d['variants'][n] else '(defaults)'}"
                         for n in names) + ".", "",
             "| sequence | " + " | ".join(f"`{n}`" for n in names) + " |", "|---|" + "---:|" * len(names)]

    def cell(r):
        if not r["rest_sum_mm"]:
            return "–"
        return f"{r['pred_sum_mm'] / r['rest_sum_mm']:.3f} ({r['rest_sum_outside_moved_mm'] / r['rest_sum_mm']:.2f})"

    for seq, per in d["sequences"].items():
        lines.append(f"| {seq} | " + " | ".join(cell(per[n]) for n in names) + " |")
    pooled = d["pooled"]
    for kind in sorted({k for by in d.get("pooled_by_type", {}).values() for k in by}):
        by = {n: d["pooled_by_type"].get(n, {}).get(kind) for n in names}
        lines.append(f"| pooled, {kind} | " + " | ".join(
            f"{p['region_ratio']:.3f} ({p['rest_share_outside_moved']:.2f})" if p else "–" for p in by.values()) + " |")
    lines.append("| **pooled** | " + " | ".join(
        f"**{pooled[n]['region_ratio']:.3f}** ({pooled[n]['rest_share_outside_moved']:.2f})" if n in pooled else "–"
        for n in names) + " |")
    return lines


def build(bench: Path, stress: Path, docs: Path, note: str, ceiling: Path | None = None) -> Path:
    img = docs / "img" / "benchmark"
    img.mkdir(parents=True, exist_ok=True)
    report = (bench / "report.md").read_text().splitlines()
    metrics = json.loads((bench / "metrics.json").read_text())
    run = json.loads((bench / "run.json").read_text())
    for name in FIGURES:
        if (bench / f"{name}.png").is_file():
            shutil.copyfile(bench / f"{name}.png", img / f"{name}.png")
    shutil.copyfile(bench / "metrics.json", docs / "benchmark_metrics.json")
    shutil.copyfile(bench / "run.json", docs / "benchmark_run.json")
    first_table = next(i for i, line in enumerate(report) if line.startswith("## "))
    frames = sum(len(v) for v in metrics["methods"]["smplifyx"]["per_frame_pje_mm"].values())
    lines = [f"# MoCapDeform benchmark — `{run.get('preset') or 'standard'}` preset", "",
             f"{len(metrics['methods']['smplifyx']['per_frame_pje_mm'])} sequences, {frames} frames; seed "
             f"`{run.get('seed')}`.", "",
             "Produced by `mcd bench --preset standard --data DATA --out DIR` and `benchmarks/benchmark_doc.py`; the "
             "resolved configuration, seed and package versions are in [`benchmark_run.json`](benchmark_run.json), "
             "the metrics in [`benchmark_metrics.json`](benchmark_metrics.json). " + note, "",
             headline(metrics), ""]
    for line in report[first_table:]:
        for name in FIGURES:
            line = line.replace(f"]({name}.png)", f"](img/benchmark/{name}.png)")
        lines.append(line)
    if ceiling is not None:
        shutil.copyfile(ceiling, docs / "benchmark_ceiling.json")
        lines += [""] + ceiling_section(ceiling)
    lines += ["", "## Stress tests", "",
              "`mcd stress --axis AXIS --out DIR` on the `quick` preset (2 sequences of 6 frames per level; "
              "`occlusion` regenerates the data per level with occluders hiding the requested fraction of the "
              "contact regions, the other axes perturb the inputs, the Stage-1 start or the contact labels). "
              "PJE (mm) / non-collision (%) per level.", ""]
    for axis in AXES:
        path = stress / f"stress_{axis}.json"
        if path.is_file():
            shutil.copyfile(stress / f"stress_{axis}.png", img / f"stress_{axis}.png")
            lines += stress_section(path, f"img/benchmark/stress_{axis}.png")
    out = docs / "benchmark.md"
    tmp = out.with_suffix(".md.tmp")
    tmp.write_text("\n".join(lines).rstrip() + "\n")
    tmp.replace(out)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bench", type=Path, required=True, help="folder written by mcd bench")
    ap.add_argument("--stress", type=Path, required=True, help="folder holding stress_<axis>.json / .png")
    ap.add_argument("--ceiling", type=Path, default=None, help="JSON written by deformation_ceiling.py")
    ap.add_argument("--docs", type=Path, default=Path("docs"))
    ap.add_argument("--note", default="", help="a sentence on the run (machine, load)")
    args = ap.parse_args()
    print(build(args.bench, args.stress, args.docs, args.note, args.ceiling))
    return 0


if __name__ == "__main__":
    sys.exit(main())
