"""Time the rasterizer's view_max_weights on synthetic surface-like scenes, per backend.

Usage: python -m benchmarks.raster [--quick | --smoke] [--sizes 100000 1000000 3000000] [--views 3]
       [--device cpu] [--threads N] [--backends torch triton] [--budget N] [--tau 0.1]
Scene (``gsff_plugin.synthetic.room``): a camera looking into a box-shaped room (back wall, floor, ceiling, side
walls, a few blocks), its surfaces covered by flat Gaussians oriented along them (log-normal sizes, about 3 layers
of overlap), plus 5% floaters. Prints, for 640x480 and 854x480 and each scene size: wall and process CPU seconds per
view (median over --views poses; on a shared machine the CPU time is the steadier number), peak memory above the
scene's (resident set on CPU, sampled; CUDA: max allocated), Inria's radius-box intersections, the kept block pairs,
the Gaussian-pixel elements evaluated and the hits; then the float64 sequential reference
(``gsff_plugin.raster.reference``) against the torch backend on a small scene, as a time ratio.
"""

from __future__ import annotations

import argparse
import os
import time

import torch

from benchmarks.common import time_view
from gsff_plugin.raster import view_max_weights
from gsff_plugin.raster.reference import oracle_rasterize
from gsff_plugin.raster.weights import DEFAULT_BUDGET, triton_available
from gsff_plugin.synthetic.room import room_view, surface_scene


def oracle_ratio(device, budget, tau, num=20000, width=80, height=60):
    """The float64 sequential reference against the torch backend on ``num`` Gaussians at ``width`` x ``height``
    (the first camera): both times, the hit counts and the largest weight difference over the same hits."""
    gaussians = surface_scene(num, seed=3)
    K, pose = room_view(0, width, height)
    start = time.perf_counter()
    expected = oracle_rasterize(gaussians, K, pose, width, height, tau=tau)["hits"]
    oracle_s = time.perf_counter() - start
    torch_s, _, _, _ = time_view(gaussians.to(device), width, height, "torch", budget, tau, 3, device)
    hits = view_max_weights(gaussians.to(device), K, pose, width, height, tau=tau, backend="torch", budget=budget)
    got = dict(zip(hits.gaussian_ids.tolist(), hits.weights.tolist(), strict=True))
    same = set(got) == set(expected)
    difference = max((abs(got[i] - expected[i][0]) for i in got), default=0.0) if same else float("nan")
    print(f"\noracle (float64 sequential loop) on {len(gaussians)} Gaussians at {width}x{height}: "
          f"{oracle_s:.2f} s; torch backend {torch_s * 1e3:.1f} ms ({oracle_s / torch_s:.0f}x faster); "
          f"{len(got)} hits, oracle {len(expected)}, same Gaussians: {'yes' if same else 'no'}, "
          f"largest weight difference {difference:.1e}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="small scenes (10k, 100k) and 2 views")
    parser.add_argument("--smoke", action="store_true",
                        help="the smallest setting: 10k Gaussians, 320x240, 1 view; the reference on 2000")
    parser.add_argument("--sizes", type=int, nargs="+", default=[100_000, 1_000_000, 3_000_000])
    parser.add_argument("--resolutions", nargs="+", default=["640x480", "854x480"])
    parser.add_argument("--views", type=int, default=3)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's choice)")
    parser.add_argument("--backends", nargs="+", default=None, help="default: torch, and triton on CUDA")
    parser.add_argument("--budget", type=int, default=DEFAULT_BUDGET)
    parser.add_argument("--tau", type=float, default=0.1)
    args = parser.parse_args()
    if args.quick:
        args.sizes, args.views = [10_000, 100_000], 2
    if args.smoke:
        args.sizes, args.views, args.resolutions = [10_000], 1, ["320x240"]
    device = torch.device(args.device)
    if args.threads:
        torch.set_num_threads(args.threads)
    backends = args.backends or (["torch", "triton"] if device.type == "cuda" and triton_available() else ["torch"])
    print(f"device {device}, torch threads {torch.get_num_threads()}, budget {args.budget}, tau {args.tau}, "
          f"load average {os.getloadavg()[0]:.1f}")
    print(f"{'backend':>7} {'size':>9} {'N':>9} {'wall s':>7} {'cpu s':>7} {'peak MB':>8} {'box pairs':>10} "
          f"{'pairs':>10} {'elements':>12} {'hits':>8}")
    for num in args.sizes:
        gaussians = surface_scene(num).to(device)
        for resolution in args.resolutions:
            width, height = (int(v) for v in resolution.split("x"))
            for backend in backends:
                view_max_weights(gaussians, *room_view(99, width, height), width, height, tau=args.tau,
                                 backend=backend, budget=args.budget)  # warm-up (Triton compiles here)
                seconds, cpu, peak, hits = time_view(gaussians, width, height, backend, args.budget, args.tau,
                                                     args.views, device)
                elements = hits.stats["elements"]
                print(f"{backend:>7} {resolution:>9} {num:>9} {seconds:7.3f} {cpu:7.3f} {peak / 2**20:8.0f} "
                      f"{hits.stats['box_pairs']:>10} {hits.stats['pairs']:>10} "
                      f"{'-' if elements is None else elements:>12} {len(hits):>8}")
        del gaussians
    oracle_ratio(device, args.budget, args.tau, *((2000, 40, 30) if args.smoke else ()))


if __name__ == "__main__":
    main()
