"""Distributed map building: a synthetic outdoor scene (``gsff synth --preset outdoor``) built in this process
and on a local Ray with 1 and 2 workers; then the reduce's time as the number of views grows.

Prints, per run (each in a process of its own): wall seconds, the peak resident memory of the driver and of each
Ray worker process (MB), and the largest difference of its points and tracks from the single-process map's.
Then, for 64..4096 views of synthetic hits (chunks of 32 views), the seconds of ``merge_weight_sets`` and
``merge_descriptor_sums`` over all chunks (what the driver, or the reduce tasks, do). Report ``uptime``'s load
average with the numbers.

    python -m benchmarks.distributed                          # the outdoor preset (400k Gaussians, 100 views)
    python -m benchmarks.distributed --gaussians 1000000      # a 1M scene
    python -m benchmarks.distributed --gaussians 50000 --views 16 --size 320 180   # a loaded 2-core machine
    python -m benchmarks.distributed --smoke                  # the smallest setting (needs ray)

``--smoke``: the tiny room (``--preset tiny``) with 9000 Gaussians, 6 views at 160x120, 1 worker; the reduce at
64 views of 10k Gaussians.
"""

from __future__ import annotations

import argparse
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch


def peak_rss_mb() -> float:
    """This process's peak resident memory (MB; Linux reports ru_maxrss in KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def worker_peaks(ray, num_workers: int) -> dict[int, float]:
    """Peak resident MB of the Ray worker processes, by pid (probed with small tasks on every worker)."""
    probe = ray.remote(lambda: (os.getpid(), peak_rss_mb())).options(num_cpus=1)
    peaks = {}
    for _ in range(4):
        peaks.update(ray.get([probe.remote() for _ in range(4 * num_workers)]))
    return peaks


def build_run(scene_dir: Path, work: Path, workers: int, method: str) -> None:
    """One build (``workers`` 0: no Ray), in a process of its own so that its peak memory is its own; prints its
    row, comparing the map with the single-process one in ``work / "map_0"`` when that exists."""
    from gsff_plugin.adapters.map_io import read_map

    from gsff_plugin.config import BuildConfig, RunSettings
    from gsff_plugin.pipelines.build import build_map

    args = (scene_dir / "sparse", scene_dir / "images", scene_dir / "gaussians.ply", work / f"map_{workers}")
    if workers:
        import ray

        os.environ.setdefault("RAY_memory_monitor_refresh_ms", "0")  # a shared machine: no kills for others' memory
        ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False)
    clock = time.perf_counter()
    built = build_map(*args, config=BuildConfig.preset(method),
                      run=RunSettings(device="cpu", overwrite=True, workers=workers or None))
    seconds = time.perf_counter() - clock
    peaks = worker_peaks(ray, workers) if workers else {}
    same = "-"
    if workers and (work / "map_0").exists():
        reference = read_map(work / "map_0")  # float16 descriptors on disk: compare the points and tracks
        if len(built) != len(reference):
            same = f"{len(built)} points, single process {len(reference)}"
        else:  # refined points and tracks follow registration's sums, added in another order on Ray
            same = (f"{np.abs(built.xyz - reference.xyz).max():.1e} / "
                    f"{np.abs(built.observations.pixels_xy - reference.observations.pixels_xy).max():.1e}")
    print(f"| {f'Ray, {workers} worker(s)' if workers else 'single process (no Ray)'} | {seconds:.1f} | "
          f"{peak_rss_mb():.0f} | {', '.join(f'{mb:.0f}' for mb in sorted(peaks.values(), reverse=True)) or '-'} | "
          f"{same} | {os.getloadavg()[0]:.1f} |", flush=True)


def reduce_times(view_counts: list[int], num_gaussians: int, hits_per_view: int, dim: int = 128) -> None:
    from gsff_plugin.build.aggregate import aggregate_hits, merge_weight_sets
    from gsff_plugin.build.register import DescriptorSums, merge_descriptor_sums
    from gsff_plugin.executors import tree_reduce, view_chunks
    from gsff_plugin.synthetic.hits import random_view_hits

    generator = torch.Generator().manual_seed(0)
    print(f"\n{num_gaussians} Gaussians, {hits_per_view} hits per view, chunks of 32 views, D = {dim}\n")
    print("| views | chunks | merge_weight_sets s | merge_descriptor_sums s | entries |")
    print("|---|---|---|---|---|")
    for num_views in view_counts:
        chunks = view_chunks(num_views, slots=1, chunk_views=32)
        sets, sums = [], []
        for chunk in chunks:
            part = aggregate_hits(num_gaussians, random_view_hits(num_gaussians, chunk, hits_per_view, generator))
            sets.append(part)
            rows = (part.counts > 0).nonzero().squeeze(1)
            sums.append(DescriptorSums(rows=rows, sums=torch.rand(len(rows), dim, generator=generator)))
        clock = time.perf_counter()
        merged = tree_reduce(merge_weight_sets, sets)
        sets_seconds = time.perf_counter() - clock
        clock = time.perf_counter()
        tree_reduce(merge_descriptor_sums, sums)
        sums_seconds = time.perf_counter() - clock
        print(f"| {num_views} | {len(chunks)} | {sets_seconds:.3f} | {sums_seconds:.3f} | {merged.num_entries} |",
              flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scene", default="outdoor", help="the synthetic scene's preset (gsff synth --preset)")
    parser.add_argument("--gaussians", type=int, help="Gaussians of the scene (default: the preset's)")
    parser.add_argument("--views", type=int, help="training views (default: the preset's)")
    parser.add_argument("--size", type=int, nargs=2, metavar=("W", "H"), help="image size (default: the preset's)")
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--preset", default="split", help="the build preset (gsff build --preset)")
    parser.add_argument("--reduce-views", type=int, nargs="+", default=[64, 256, 1024])
    parser.add_argument("--reduce-gaussians", type=int, default=100_000)
    parser.add_argument("--work", type=Path, help="folder for the scene and maps (default: a temporary one)")
    parser.add_argument("--reduce-only", action="store_true", help="only the reduce timings (no scene, no builds)")
    parser.add_argument("--one", type=int, help=argparse.SUPPRESS)  # one build in this process (0: no Ray)
    parser.add_argument("--smoke", action="store_true", help="the smallest setting (see above)")
    args = parser.parse_args()
    if args.smoke:
        args.scene, args.gaussians, args.views, args.size, args.workers = "tiny", 9000, 6, (160, 120), [1]
        args.reduce_views, args.reduce_gaussians = [64], 10_000
    if args.one is not None:
        build_run(args.work / "scene", args.work, args.one, args.preset)
        return
    if args.reduce_only:
        reduce_times(args.reduce_views, args.reduce_gaussians, hits_per_view=args.reduce_gaussians // 10)
        return

    from gsff_plugin.adapters.synthetic_io import write_scene

    from gsff_plugin.synthetic import make_scene

    work = args.work or Path(tempfile.mkdtemp(prefix="gsff-distributed-"))
    scene_dir = work / "scene"
    if not (scene_dir / "gaussians.ply").exists():
        scene = make_scene(args.scene, seed=0, num_train=args.views, num_query=1, size=args.size,
                           num_gaussians=args.gaussians)
        write_scene(scene, scene_dir, overwrite=True)
    from gsff_plugin.adapters import load_views

    num_views = len(load_views(scene_dir / "sparse", scene_dir / "images"))
    print(f"{args.scene} scene: {args.gaussians or 'preset'} Gaussians, {num_views} training views; load average "
          f"{os.getloadavg()[0]:.1f}, {os.cpu_count()} CPUs\n")
    print("| run | wall s | driver peak MB | worker peak MB | largest point (units) / track (px) difference "
          "from the single process | load average |")
    print("|---|---|---|---|---|---|", flush=True)
    for workers in [0, *args.workers]:
        subprocess.run([sys.executable, "-m", "benchmarks.distributed", "--one", str(workers), "--work", str(work),
                        "--preset", args.preset], check=True)
    reduce_times(args.reduce_views, args.reduce_gaussians, hits_per_view=args.reduce_gaussians // 10)
    print(f"\nload average at the end {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
