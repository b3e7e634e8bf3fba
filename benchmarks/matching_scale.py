"""Matching 2048 query descriptors against synthetic maps of 100k, 1M and 4M points: the exact matcher and the
inverted-file index (adapters.inverted_index) at several nprobe, with recall of the exact nearest neighbours.

The maps hold clustered random 128-D unit descriptors (DISK's width): a centre per 50 points, each point its
centre plus Gaussian noise (0.6 per component, before normalising); the queries are noisy copies of random map
points (0.05 per component, a cosine of about 0.87 to their source). Per map size: the coarse quantizer's training
time (done at build or ``gsff compress --ivf-lists``), the index's load time from the stored lists and the process's
resident memory after it; per matcher: the median matching time of ``--repeats`` runs and the share of queries
whose match is the exact matcher's. ``--smoke``: one map of 20k points, 256 queries.

    python -m benchmarks.matching_scale [--sizes 100000 1000000 4000000] [--nprobe 4 8 16 32]
"""

from __future__ import annotations

import argparse
import time
from functools import partial

import numpy as np
import torch
from gsff_plugin.adapters.inverted_index import build_index, default_lists, match_ivf, train_coarse

from benchmarks.common import markdown_table, rss
from gsff_plugin.query.match import match_descriptors, prepare_map

DIM = 128
POINTS_PER_CENTRE = 50


def clustered(num: int, queries: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """``(map (num, DIM), queries (queries, DIM))`` float32 unit rows (module docstring)."""
    rng = np.random.default_rng(seed)
    centres = rng.standard_normal((max(1, num // POINTS_PER_CENTRE), DIM), dtype=np.float32)
    rows = centres[rng.integers(0, len(centres), num)]
    rows += 0.6 * rng.standard_normal((num, DIM), dtype=np.float32)
    rows /= np.linalg.norm(rows, axis=1, keepdims=True)
    query = rows[rng.integers(0, num, queries)] + 0.05 * rng.standard_normal((queries, DIM), dtype=np.float32)
    return rows, query / np.linalg.norm(query, axis=1, keepdims=True)


def median_seconds(fn, repeats: int) -> tuple[float, object]:
    """Median wall seconds of ``repeats`` calls of ``fn`` after one warm-up call, and the last result."""
    result = fn()
    seconds = []
    for _ in range(repeats):
        start = time.perf_counter()
        result = fn()
        seconds.append(time.perf_counter() - start)
    return float(np.median(seconds)), result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[100_000, 1_000_000, 4_000_000])
    parser.add_argument("--queries", type=int, default=2048)
    parser.add_argument("--nprobe", type=int, nargs="+", default=[4, 8, 16, 32])
    parser.add_argument("--lists", type=int, help="inverted lists (default: 4 sqrt(M) as a power of two)")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--smoke", action="store_true", help="one map of 20k points, 256 queries, nprobe 2 and 8")
    args = parser.parse_args()
    if args.smoke:
        args.sizes, args.queries, args.nprobe, args.repeats = [20_000], 256, [2, 8], 1
    print(f"torch threads {torch.get_num_threads()}; {args.queries} queries of {DIM}-D; median of {args.repeats}")
    rows = []
    for size in args.sizes:
        descriptors, query = clustered(size, args.queries, args.seed)
        query_t = torch.from_numpy(query)
        prepared = prepare_map(torch.from_numpy(descriptors))
        exact_s, exact = median_seconds(partial(match_descriptors, query_t, prepared, threshold=-1.0), args.repeats)
        nearest = exact.map_idx.numpy()
        lists = args.lists or default_lists(size)
        start = time.perf_counter()
        coarse = train_coarse(descriptors, lists, args.seed)
        train_s = time.perf_counter() - start
        start = time.perf_counter()
        held = build_index(descriptors, coarse)
        load_s = time.perf_counter() - start
        resident = rss() / 2**20
        rows.append([f"{size:,}", "exact", "-", f"{1e3 * exact_s:.1f}", "100.0", "-", "-", f"{resident:,.0f}"])
        for nprobe in args.nprobe:
            seconds, found = median_seconds(partial(match_ivf, query_t, held, -1.0, nprobe), args.repeats)
            recall = 100 * float(np.mean(found.map_idx.numpy() == nearest))
            rows.append([f"{size:,}", f"ivf {lists}", nprobe, f"{1e3 * seconds:.1f}", f"{recall:.1f}",
                         f"{train_s:.1f}", f"{load_s:.2f}", f"{resident:,.0f}"])
        del held, prepared, descriptors
    print(markdown_table(["points", "matcher", "nprobe", "match ms", "recall %", "train s", "load s", "RSS MiB"],
                         rows))


if __name__ == "__main__":
    main()
