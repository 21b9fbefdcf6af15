"""``mcd demo``: generate a small sofa sequence, run every method, print the table, write the report."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from mcd.io._files import write_json
from validation.bench import BenchRun, run_bench
from validation.demo_body import DemoBodyFiles, pose_and_write

#: One short sit-down-and-shift on the soft sofa: small enough for a fresh machine in minutes.
DEMO_CONFIG = {
    "generator": {
        "sequences": 1,
        "scene": {"furniture": ["sofa"]},
        "motion": {"kinds": ["seated_shift"], "frames": 8},
        "occlusion": {"probability": 0.0},
    },
}


@dataclass(frozen=True)
class DemoRun:
    """What :func:`run_demo` wrote: the benchmark of :data:`DEMO_CONFIG` and the posed body's files."""

    bench: BenchRun
    body: DemoBodyFiles


def run_demo(out: str | Path, seed: int = 0) -> DemoRun:
    """Write the posed demo body and the quick benchmark of :data:`DEMO_CONFIG` under ``out``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    body = pose_and_write(out / "body")
    config = write_json(out / "demo_config.json", DEMO_CONFIG)
    return DemoRun(bench=run_bench(out, preset="quick", config=config, seed=seed), body=body)
