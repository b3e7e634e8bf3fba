"""Time the anchor sampling (exact kNN groups + first-free-best greedy) on surface-like random centres.

Usage: python -m benchmarks.sampling [--num 1000000] [--anchors 32768] [--k 32] [--device cpu] [--brute] [--smoke]
The centres lie on a noisy 20 m sphere (a 3DGS scene's surfaces); scores are uniform random. ``--brute`` also
times the brute-force kNN (``torch.cdist`` + ``topk`` over every centre, in 64 MiB blocks) that the project's one
kNN (``build.select.knn_indices``, Morton-pruned, exact) replaces, and checks that both find the same distances.
``--smoke``: the smallest setting (20k centres, 1024 anchors, with ``--brute``).
"""

from __future__ import annotations

import argparse

import torch

from benchmarks.common import timed
from gsff_plugin.build.select import first_free_best, knn_indices


def surface_points(num: int, generator: torch.Generator) -> torch.Tensor:
    direction = torch.nn.functional.normalize(torch.randn(num, 3, generator=generator), dim=1)
    return direction * (20 + 0.05 * torch.randn(num, 1, generator=generator))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--num", type=int, default=1_000_000)
    parser.add_argument("--anchors", type=int, default=32768)
    parser.add_argument("--k", type=int, default=32)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--brute", action="store_true", help="also time the brute-force kNN")
    parser.add_argument("--smoke", action="store_true", help="the smallest setting: --num 20000 --anchors 1024 --brute")
    args = parser.parse_args()
    if args.smoke:
        args.num, args.anchors, args.brute = 20_000, 1024, True
    generator = torch.Generator().manual_seed(0)
    centers = surface_points(args.num, generator).to(args.device)
    scores = torch.rand(args.num, generator=generator).to(args.device)
    anchors = torch.randperm(args.num, generator=generator)[: args.anchors].to(args.device)

    groups, (knn_seconds,) = timed(lambda: knn_indices(centers[anchors], centers, args.k), args.device)
    chosen, (greedy_seconds,) = timed(lambda: first_free_best(groups, scores), args.device)
    print(
        f"{args.num:,} centres, {len(anchors):,} anchors, k = {args.k}, {args.device}, "
        f"{torch.get_num_threads()} threads: kNN {knn_seconds:.2f} s, greedy {greedy_seconds:.2f} s, "
        f"kept {int((chosen >= 0).sum()):,}"
    )
    if args.brute:
        brute, (brute_seconds,) = timed(lambda: brute_force_knn(centers[anchors], centers, args.k), args.device)
        found = (centers[groups] - centers[anchors][:, None]).norm(dim=-1).sort(dim=1).values
        expected = (centers[brute] - centers[anchors][:, None]).norm(dim=-1).sort(dim=1).values
        print(f"brute-force kNN {brute_seconds:.2f} s ({brute_seconds / knn_seconds:.1f}x the pruned search); "
              f"largest distance difference {float((found - expected).abs().max()):.1e}")


def brute_force_knn(queries: torch.Tensor, points: torch.Tensor, k: int) -> torch.Tensor:
    """(Q,k) indices of the k nearest points by exact distances to every point, in blocks of 2^24 distances."""
    chunk = max(1, (1 << 24) // len(points))
    return torch.cat([torch.cdist(queries[start : start + chunk], points, compute_mode="donot_use_mm_for_euclid_dist")
                      .topk(k, dim=1, largest=False).indices for start in range(0, len(queries), chunk)])


if __name__ == "__main__":
    main()
