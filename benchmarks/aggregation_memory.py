"""Peak memory and time of building the weight sets (``aggregate_hits``) from fake per-view hits.

Usage: python -m benchmarks.aggregation_memory [--gaussians 3000000] [--views 300] [--hits-per-view 150000]
       python -m benchmarks.aggregation_memory --smoke   # the smallest setting: 100k Gaussians, 20 views, 10k hits

Each view hits ``--hits-per-view`` distinct random Gaussians (``synthetic.hits.random_view_hits``: weights in [0.1,
1), pixels of a 640x480 view), made on the fly like a rasterizer would. Prints the measured peak resident memory
added by the aggregation (Linux VmHWM, reset before it starts) next to the model of docs/METHOD.md: 24 bytes per
entry + 44 bytes per Gaussian + one view's temporaries.
"""

from __future__ import annotations

import argparse
import time

import torch

from gsff_plugin.build.aggregate import aggregate_hits, aggregation_peak_bytes
from gsff_plugin.memory import reset_peak, resident_kib
from gsff_plugin.synthetic.hits import random_view_hits


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--gaussians", type=int, default=3_000_000)
    parser.add_argument("--views", type=int, default=300)
    parser.add_argument("--hits-per-view", type=int, default=150_000)
    parser.add_argument("--smoke", action="store_true",
                        help="the smallest setting: --gaussians 100000 --views 20 --hits-per-view 10000")
    args = parser.parse_args()
    if args.smoke:
        args.gaussians, args.views, args.hits_per_view = 100_000, 20, 10_000
    torch.set_num_threads(1)
    # Warm up torch's allocator and kernels on a small case, then reset the high-water mark.
    aggregate_hits(1000, random_view_hits(1000, range(3), 100, torch.Generator().manual_seed(0)))
    reset_peak()
    before = resident_kib("VmRSS")
    start = time.perf_counter()
    hits = random_view_hits(args.gaussians, range(args.views), args.hits_per_view, torch.Generator().manual_seed(0))
    sets = aggregate_hits(args.gaussians, hits)
    elapsed = time.perf_counter() - start
    peak = (resident_kib("VmHWM") - before) * 1024
    entries = sets.num_entries
    model = aggregation_peak_bytes(args.gaussians, entries, args.hits_per_view)
    final = sets.num_entries * 12 + len(sets) * 20  # view id, weight, pixel; offsets, counts, psi
    print(
        f"{args.gaussians:,} Gaussians, {args.views} views, {args.hits_per_view:,} hits/view -> {entries:,} entries\n"
        f"  measured peak added: {peak / 2**20:.1f} MiB   model: {model / 2**20:.1f} MiB\n"
        f"  final weight sets:   {final / 2**20:.1f} MiB   time {elapsed:.1f} s (including making the fake hits)"
    )


if __name__ == "__main__":
    main()
