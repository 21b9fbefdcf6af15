"""Seconds per frame of Stage 1 and of the whole ``mcd_full`` method, this code against another checkout.

Each measurement is one fresh process (``--child``) fitting one sequence with ``mcd_full``; the runs of
the two codes alternate (old, new, old, new, ...) on the same sequences, so that a machine whose load
drifts distorts both alike. Reported per code: the medians over runs and sequences of wall-clock and
process-CPU seconds per frame (CPU time is what a shared machine distorts least), of Stage 1 alone and
of the whole method (model loading excluded), and the new / old ratios.

Run (not part of ``make bench``: it needs the other checkout)::

    .venv/bin/python benchmarks/speed_against.py --old-code PATH DATASET SEQ [SEQ ...] [--repeats 2] [--json out.json]

PATH: a checkout of the code to compare with, put first on PYTHONPATH of its runs.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def child(sequence_dir: str) -> dict:
    """Fit one sequence with mcd_full in this process; Stage 1 is timed by wrapping the pipeline's call."""
    import torch

    import mcd.pipeline as pipeline
    from mcd.body import load_body_model
    from mcd.io import read_sequence

    seq = read_sequence(sequence_dir)
    load_body_model("anny", "full")  # model construction is not part of a fit
    stage1 = {}
    fit_stage1 = pipeline.fit_stage1

    def timed_stage1(*args, **kwargs):
        w, c = time.perf_counter(), time.process_time()
        out = fit_stage1(*args, **kwargs)
        stage1["wall"], stage1["cpu"] = time.perf_counter() - w, time.process_time() - c
        return out

    pipeline.fit_stage1 = timed_stage1
    torch.set_num_threads(1)
    w, c = time.perf_counter(), time.process_time()
    pipeline.fit_sequence(seq, "mcd_full")
    wall, cpu = time.perf_counter() - w, time.process_time() - c
    T = len(seq.frames)
    return {"frames": T, "stage1_wall": stage1["wall"] / T, "stage1_cpu": stage1["cpu"] / T,
            "full_wall": wall / T, "full_cpu": cpu / T}


def run_child(code: Path, sequence_dir: Path) -> dict:
    env = dict(os.environ, PYTHONPATH=str(code), OMP_NUM_THREADS="1")
    out = subprocess.run([sys.executable, str(Path(__file__).resolve()), "--child", str(sequence_dir)], env=env,
                         cwd=str(code), capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--child", help=argparse.SUPPRESS)
    ap.add_argument("--old-code", type=Path, help="checkout of the code to compare with")
    ap.add_argument("dataset", type=Path, nargs="?")
    ap.add_argument("sequences", nargs="*")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    if args.child:
        print(json.dumps(child(args.child)))
        return 0
    if args.old_code is None or args.dataset is None or not args.sequences:
        ap.error("expected --old-code PATH DATASET SEQ [SEQ ...]")
    codes = {"old": args.old_code.resolve(), "new": ROOT}
    runs: dict[str, list[dict]] = {"old": [], "new": []}
    for r in range(args.repeats):
        for name in args.sequences:
            for code in ("old", "new"):
                res = run_child(codes[code], args.dataset / name)
                runs[code].append(res)
                print(f"[{r}] {name} {code}: " + " ".join(f"{k} {v:.3f}" for k, v in res.items() if k != "frames"),
                      flush=True)
    keys = ("stage1_wall", "stage1_cpu", "full_wall", "full_cpu")
    table = {code: {k: statistics.median(x[k] for x in runs[code]) for k in keys} for code in runs}
    print(f"\n{'s/frame (median)':<18}{'old':>8}{'new':>8}{'ratio':>8}")
    for k in keys:
        print(f"{k:<18}{table['old'][k]:>8.3f}{table['new'][k]:>8.3f}{table['new'][k] / table['old'][k]:>8.3f}")
    if args.json:
        args.json.write_text(json.dumps({"runs": runs, "median": table}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
