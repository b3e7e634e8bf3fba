"""Time the anchor sampling (exact kNN groups + first-free-best greedy) on surface-like random centres.

Usage: python benchmarks/sampling.py [--num 1000000] [--anchors 32768] [--k 32] [--device cpu]
The centres lie on a noisy 20 m sphere (a 3DGS scene's surfaces); scores are uniform random.
"""

from __future__ import annotations

import argparse
import time

import torch

from gsff_plugin.sampling import first_free_best, knn_indices


def surface_points(num: int, generator: torch.Generator) -> torch.Tensor:
    direction = torch.nn.functional.normalize(torch.randn(num, 3, generator=generator), dim=1)
    return direction * (20 + 0.05 * torch.randn(num, 1, generator=generator))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--num", type=int, default=1_000_000)
    parser.add_argument("--anchors", type=int, default=32768)
    parser.add_argument("--k", type=int, default=32)
    parser.add_argument("--device", default="cpu")
    args = parser.parse_args()
    generator = torch.Generator().manual_seed(0)
    centers = surface_points(args.num, generator).to(args.device)
    scores = torch.rand(args.num, generator=generator).to(args.device)
    anchors = torch.randperm(args.num, generator=generator)[: args.anchors].to(args.device)

    def timed(fn):
        if args.device.startswith("cuda"):
            torch.cuda.synchronize()
        start = time.perf_counter()
        result = fn()
        if args.device.startswith("cuda"):
            torch.cuda.synchronize()
        return result, time.perf_counter() - start

    groups, knn_seconds = timed(lambda: knn_indices(centers[anchors], centers, args.k))
    chosen, greedy_seconds = timed(lambda: first_free_best(groups, scores))
    print(
        f"{args.num:,} centres, {len(anchors):,} anchors, k = {args.k}, {args.device}, "
        f"{torch.get_num_threads()} threads: kNN {knn_seconds:.2f} s, greedy {greedy_seconds:.2f} s, "
        f"kept {int((chosen >= 0).sum()):,}"
    )


if __name__ == "__main__":
    main()
