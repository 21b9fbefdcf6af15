"""Assemble docs/benchmark.md from one `mcd bench` folder and the `mcd stress` JSONs.

The bench's report.md gives the tables and figures (copied to docs/img/benchmark/); its metrics.json
and run.json are copied beside the page; each stress_<axis>.json gives a table of PJE / non-collision
per level, and its PNG is copied too. The headline ratios of the page are computed from metrics.json.

Run: .venv/bin/python benchmarks/benchmark_doc.py --bench BENCH_DIR --stress STRESS_DIR [--note TEXT]
     [--docs docs]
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


def build(bench: Path, stress: Path, docs: Path, note: str) -> Path:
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
    ap.add_argument("--docs", type=Path, default=Path("docs"))
    ap.add_argument("--note", default="", help="a sentence on the run (machine, load)")
    args = ap.parse_args()
    print(build(args.bench, args.stress, args.docs, args.note))
    return 0


if __name__ == "__main__":
    sys.exit(main())
