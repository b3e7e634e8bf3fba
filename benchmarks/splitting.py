"""Time split_gaussians on random Gaussians (default 1M, SH degree 3) on the CPU or a given device.

Usage: python -m benchmarks.splitting [--num 1000000] [--sh-degree 3] [--device cpu] [--repeats 5] [--smoke]
Prints the best and median wall time of the split (the paper: 1M Gaussians in under 1 s) and the children it made.
``--smoke``: the smallest setting (10k Gaussians, 2 repeats).
"""

from __future__ import annotations

import argparse
import statistics

import torch

from benchmarks.common import timed
from gsff_plugin.build.split import split_gaussians
from gsff_plugin.gaussians import Gaussians


def random_gaussians(num: int, sh_degree: int, device: str, seed: int = 0) -> Gaussians:
    generator = torch.Generator().manual_seed(seed)
    return Gaussians(
        means=torch.randn(num, 3, generator=generator),
        quats=torch.randn(num, 4, generator=generator),
        log_scales=torch.randn(num, 3, generator=generator) - 3.0,
        opacity_logits=torch.randn(num, generator=generator),
        sh=torch.randn(num, (sh_degree + 1) ** 2, 3, generator=generator),
    ).to(device)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--num", type=int, default=1_000_000)
    parser.add_argument("--sh-degree", type=int, default=3)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--smoke", action="store_true", help="the smallest setting: --num 10000 --repeats 2")
    args = parser.parse_args()
    if args.smoke:
        args.num, args.repeats = 10_000, 2
    gaussians = random_gaussians(args.num, args.sh_degree, args.device)
    (children, _), times = timed(lambda: split_gaussians(gaussians), args.device, args.repeats, warmup=True)
    print(
        f"split_gaussians: {args.num:,} Gaussians (SH degree {args.sh_degree}) on {args.device}, "
        f"{torch.get_num_threads()} threads: best {min(times):.3f} s, median {statistics.median(times):.3f} s, "
        f"{len(children):,} children"
    )


if __name__ == "__main__":
    main()
