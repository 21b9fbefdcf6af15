"""Forward+backward time of the body model for B in {1, 30} at both resolutions and three kinds of shape.

Shape kinds: "shared", one (S,) shape expanded over the batch and optimised (a sequence's shape in
Stages 1-3); "fixed", one shape for every row and no gradient to it (poses optimised, shape held);
"per_row", a shape per row, each with its own gradient. Anny computes the rest geometry (blend
shapes, rest skeleton) once per distinct shape in the first two (mcd/body/anny_body.py).

Run: .venv/bin/python benchmarks/bench_body.py [--repeats 20]
(``PYTHONPATH=<other checkout>`` times another version of ``mcd`` with this script.)
Prints the median milliseconds of each configuration, measured in one run.
"""
from __future__ import annotations

import argparse
import statistics
import time

import torch

from mcd.body import load_body_model

SHAPE_KINDS = ("shared", "fixed", "per_row")


def time_forward_backward(model, batch: int, kind: str, repeats: int) -> float:
    p = model.default_params(batch)
    p.pose.normal_(0, 0.1, generator=torch.Generator().manual_seed(0))
    samples = []
    for _ in range(repeats + 2):
        pose = p.pose.clone().requires_grad_(True)
        if kind == "shared":
            shape = p.shape[0].clone().requires_grad_(True).expand(batch, -1)
        else:
            shape = p.shape.clone().requires_grad_(kind == "per_row")
        start = time.perf_counter()
        out = model(p.replace(pose=pose, shape=shape))
        (out.vertices.square().sum() + out.keypoints.sum()).backward()
        samples.append(time.perf_counter() - start)
    return 1000 * statistics.median(samples[2:])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=20)
    args = ap.parse_args()
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}")
    print(f"{'resolution':>10} {'V':>6} {'B':>3} {'shape':>8} {'fwd+bwd ms':>11} {'ms/body':>8}")
    for resolution in ("full", "low"):
        model = load_body_model("anny", resolution)
        for batch in (1, 30):
            for kind in SHAPE_KINDS if batch > 1 else SHAPE_KINDS[-1:]:
                ms = time_forward_backward(model, batch, kind, args.repeats)
                print(f"{resolution:>10} {model.num_vertices:>6} {batch:>3} {kind:>8} {ms:>11.1f} {ms / batch:>8.2f}")


if __name__ == "__main__":
    main()
