"""Peak memory and time of building the weight sets (``aggregate_hits``) from fake per-view hits.

Usage: python benchmarks/aggregation_memory.py [--gaussians 3000000] [--views 300] [--hits-per-view 150000]

Each view hits ``--hits-per-view`` distinct random Gaussians (weights in [0.1, 1), pixels of a 640x480 view),
made on the fly like a rasterizer would. Prints the measured peak resident memory added by the aggregation
(Linux VmHWM, reset before it starts) next to the model of docs/METHOD.md:
24 bytes per entry + 44 bytes per Gaussian + one view's temporaries.
"""

from __future__ import annotations

import argparse
import re
import time
from pathlib import Path
from types import SimpleNamespace

import torch

from gsff_plugin.build.aggregate import aggregate_hits


def resident_kib(field: str) -> int:
    return int(re.search(rf"{field}:\s+(\d+) kB", Path("/proc/self/status").read_text()).group(1))


def fake_hits(num_gaussians: int, num_views: int, hits_per_view: int, seed: int = 0):
    generator = torch.Generator().manual_seed(seed)
    for view_id in range(num_views):
        ids = torch.randperm(num_gaussians, generator=generator)[:hits_per_view]
        weights = torch.rand(hits_per_view, generator=generator) * 0.9 + 0.1
        pixels = torch.randint(0, 640 * 480, (hits_per_view,), generator=generator)
        yield view_id, SimpleNamespace(gaussian_ids=ids, weights=weights, pixels=pixels)


def model_bytes(num_gaussians: int, entries: int, hits_per_view: int) -> int:
    """The peak of docs/METHOD.md: stored hits + CSR arrays + per-Gaussian arrays + one view's temporaries."""
    return 24 * entries + 44 * num_gaussians + 40 * hits_per_view + 4 * num_gaussians


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--gaussians", type=int, default=3_000_000)
    parser.add_argument("--views", type=int, default=300)
    parser.add_argument("--hits-per-view", type=int, default=150_000)
    args = parser.parse_args()
    torch.set_num_threads(1)
    # Warm up torch's allocator and kernels on a small case, then reset the high-water mark.
    aggregate_hits(1000, fake_hits(1000, 3, 100))
    Path("/proc/self/clear_refs").write_text("5")
    before = resident_kib("VmRSS")
    start = time.perf_counter()
    sets = aggregate_hits(args.gaussians, fake_hits(args.gaussians, args.views, args.hits_per_view))
    elapsed = time.perf_counter() - start
    peak = (resident_kib("VmHWM") - before) * 1024
    entries = sets.num_entries
    model = model_bytes(args.gaussians, entries, args.hits_per_view)
    final = sets.num_entries * 12 + len(sets) * 20  # view id, weight, pixel; offsets, counts, psi
    print(
        f"{args.gaussians:,} Gaussians, {args.views} views, {args.hits_per_view:,} hits/view -> {entries:,} entries\n"
        f"  measured peak added: {peak / 2**30:.2f} GiB   model: {model / 2**30:.2f} GiB\n"
        f"  final weight sets:   {final / 2**30:.2f} GiB   time {elapsed:.1f} s (including making the fake hits)"
    )


if __name__ == "__main__":
    main()
