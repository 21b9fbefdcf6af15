"""Forward+backward time of the body model for B in {1, 30} at both resolutions.

Run: .venv/bin/python benchmarks/bench_body.py [--repeats 20]
Prints the median milliseconds of each configuration, measured in one run.
"""
from __future__ import annotations

import argparse
import statistics
import time

import torch

from mcd.body import load_body_model


def time_forward_backward(model, batch: int, repeats: int) -> float:
    p = model.default_params(batch)
    p.pose.normal_(0, 0.1, generator=torch.Generator().manual_seed(0))
    samples = []
    for _ in range(repeats + 2):
        pose = p.pose.clone().requires_grad_(True)
        shape = p.shape.clone().requires_grad_(True)
        start = time.perf_counter()
        out = model(p.replace(pose=pose, shape=shape))
        (out.vertices.square().sum() + out.keypoints.sum()).backward()
        samples.append(time.perf_counter() - start)
    return 1000 * statistics.median(samples[2:])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--repeats", type=int, default=20)
    args = ap.parse_args()
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}")
    print(f"{'resolution':>10} {'V':>6} {'B':>3} {'fwd+bwd ms':>11} {'ms/body':>8}")
    for resolution in ("full", "low"):
        model = load_body_model("anny", resolution)
        for batch in (1, 30):
            ms = time_forward_backward(model, batch, args.repeats)
            print(f"{resolution:>10} {model.num_vertices:>6} {batch:>3} {ms:>11.1f} {ms / batch:>8.2f}")


if __name__ == "__main__":
    main()
