"""Time the rasterizer's view_max_weights on synthetic surface-like scenes, per backend.

Usage: python benchmarks/raster.py [--quick] [--sizes 100000 1000000 3000000] [--views 3] [--device cpu]
       [--threads N] [--backends torch triton] [--budget N] [--tau 0.1]
Scene: a camera looking into a box-shaped room (back wall, floor, ceiling, side walls, a few blocks), its
surfaces covered by flat Gaussians oriented along them (log-normal sizes, about 3 layers of overlap), plus 5%
floaters. Prints, for 640x480 and 854x480 and each scene size: wall and process CPU seconds per view (median
over --views poses; on a shared machine the CPU time is the steadier number), peak memory above the scene's
(resident set on CPU, sampled; CUDA: max allocated), Inria's radius-box intersections, the kept block pairs,
the Gaussian-pixel elements evaluated and the hits; then the float64 sequential oracle
(tests/raster_oracle.py) against the torch backend on a small scene, as a time ratio.
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import sys
import threading
import time
from pathlib import Path

import numpy as np
import torch

from gsff_plugin.gaussians import Gaussians, matrix_to_quaternion
from gsff_plugin.raster import view_max_weights
from gsff_plugin.raster.weights import DEFAULT_BUDGET, triton_available

ROOM = (-4.0, -2.5, 1.0, 4.0, 2.5, 12.0)  # x0, y0, z0, x1, y1, z1 (y down, camera near z = 0)


def surface_scene(num: int, seed: int = 0) -> Gaussians:
    """``num`` Gaussians on the inside surfaces of ROOM and on 6 blocks, 5% floaters; SH degree 0."""
    rng = np.random.default_rng(seed)
    x0, y0, z0, x1, y1, z1 = ROOM
    # Planes as (origin, axis u, axis v): back wall, floor, ceiling, left, right, then block faces.
    planes = [
        ((x0, y0, z1), (x1 - x0, 0, 0), (0, y1 - y0, 0)),
        ((x0, y1, z0), (x1 - x0, 0, 0), (0, 0, z1 - z0)),
        ((x0, y0, z0), (x1 - x0, 0, 0), (0, 0, z1 - z0)),
        ((x0, y0, z0), (0, y1 - y0, 0), (0, 0, z1 - z0)),
        ((x1, y0, z0), (0, y1 - y0, 0), (0, 0, z1 - z0)),
    ]
    for _ in range(6):
        cx, cz, size = rng.uniform(x0 + 1, x1 - 1), rng.uniform(z0 + 3, z1 - 2), rng.uniform(0.5, 1.2)
        top = y1 - 2 * size
        planes += [((cx - size, top, cz - size), (2 * size, 0, 0), (0, 2 * size, 0)),
                   ((cx - size, top, cz - size), (0, 0, 2 * size), (0, 2 * size, 0)),
                   ((cx + size, top, cz - size), (0, 0, 2 * size), (0, 2 * size, 0)),
                   ((cx - size, top, cz - size), (2 * size, 0, 0), (0, 0, 2 * size))]
    origins, us, vs = (np.array(p, dtype=np.float64) for p in zip(*planes, strict=True))
    areas = np.linalg.norm(np.cross(us, vs), axis=1)
    num_floaters = num // 20
    num_surface = num - num_floaters
    plane = rng.choice(len(planes), size=num_surface, p=areas / areas.sum())
    a, b = rng.uniform(size=(2, num_surface, 1))
    means = origins[plane] + a * us[plane] + b * vs[plane]
    # About 3 layers: pi s^2 N = 3 area.
    base = math.sqrt(3 * areas.sum() / (math.pi * num_surface))
    tangent = np.exp(rng.normal(math.log(base), 0.5, size=(num_surface, 2)))
    log_scales = np.log(np.c_[tangent, 0.02 * tangent.min(1, keepdims=True)])
    e1 = us[plane] / np.linalg.norm(us[plane], axis=1, keepdims=True)
    normal = np.cross(us[plane], vs[plane])
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    axes = np.stack([e1, np.cross(normal, e1), normal], axis=2)  # columns
    quats = matrix_to_quaternion(torch.from_numpy(axes)).numpy()
    means += rng.normal(0, 0.2 * base, size=(num_surface, 1)) * normal
    floater_means = rng.uniform([x0, y0, z0], [x1, y1, z1], size=(num_floaters, 3))
    floater_scales = rng.normal(math.log(base), 0.7, size=(num_floaters, 3))
    return Gaussians(
        means=torch.tensor(np.r_[means, floater_means], dtype=torch.float32),
        quats=torch.tensor(np.r_[quats, rng.normal(size=(num_floaters, 4))], dtype=torch.float32),
        log_scales=torch.tensor(np.r_[log_scales, floater_scales], dtype=torch.float32),
        opacity_logits=torch.tensor(np.r_[rng.normal(2.0, 1.5, num_surface), rng.normal(-2.0, 1.0, num_floaters)],
                                    dtype=torch.float32),
        sh=torch.tensor(rng.normal(0, 1, size=(num, 1, 3)), dtype=torch.float32),
    )


def view(index: int, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """K (focal = width) and cam_from_world of the ``index``-th pose: near the room's front, small turns."""
    K = np.array([[0.9 * width, 0, width / 2], [0, 0.9 * width, height / 2], [0, 0, 1]])
    yaw, pitch = 0.15 * math.sin(index), 0.08 * math.cos(1.7 * index)
    cy, sy, cp, sp = math.cos(yaw), math.sin(yaw), math.cos(pitch), math.sin(pitch)
    R = np.array([[cy, 0, -sy], [0, 1, 0], [sy, 0, cy]]) @ np.array([[1, 0, 0], [0, cp, sp], [0, -sp, cp]])
    centre = np.array([0.3 * math.cos(index), -0.2, 0.0])
    pose = np.eye(4)
    pose[:3, :3], pose[:3, 3] = R, -R @ centre
    return K, pose


class PeakMemory:
    """Peak memory above the level at entry: CUDA max allocated, or the resident set sampled every 2 ms."""

    def __init__(self, device: torch.device):
        self.device = device

    def __enter__(self):
        if self.device.type == "cuda":
            torch.cuda.synchronize()
            torch.cuda.reset_peak_memory_stats()
            self.start = torch.cuda.memory_allocated()
        else:
            self.start = self.peak = rss()
            self.running = True
            self.thread = threading.Thread(target=self._sample, daemon=True)
            self.thread.start()
        return self

    def _sample(self):
        while self.running:
            self.peak = max(self.peak, rss())
            time.sleep(0.002)

    def __exit__(self, *exc):
        if self.device.type == "cuda":
            torch.cuda.synchronize()
            self.bytes = torch.cuda.max_memory_allocated() - self.start
        else:
            self.running = False
            self.thread.join()
            self.bytes = max(self.peak, rss()) - self.start


def rss() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


def time_view(gaussians, width, height, backend, budget, tau, views, device):
    """(median wall s, median CPU s, max peak bytes, last ViewHits) over ``views`` poses."""
    times, cpu_times, peaks, hits = [], [], [], None
    for index in range(views):
        K, pose = view(index, width, height)
        with PeakMemory(device) as memory:
            start, cpu_start = time.perf_counter(), time.process_time()
            hits = view_max_weights(gaussians, K, pose, width, height, tau=tau, backend=backend, budget=budget)
            if device.type == "cuda":
                torch.cuda.synchronize()
            times.append(time.perf_counter() - start)
            cpu_times.append(time.process_time() - cpu_start)
        peaks.append(memory.bytes)
    return statistics.median(times), statistics.median(cpu_times), max(peaks), hits


def oracle_ratio(device, budget, tau):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
    from raster_oracle import oracle_rasterize

    width, height = 80, 60
    gaussians = surface_scene(20000, seed=3)
    K, pose = view(0, width, height)
    start = time.perf_counter()
    oracle_rasterize(gaussians, K, pose, width, height, tau=tau)
    oracle_s = time.perf_counter() - start
    torch_s, _, _, hits = time_view(gaussians.to(device), width, height, "torch", budget, tau, 3, device)
    print(f"\noracle (float64 sequential loop) on {len(gaussians)} Gaussians at {width}x{height}: "
          f"{oracle_s:.2f} s; torch backend {torch_s * 1e3:.1f} ms ({oracle_s / torch_s:.0f}x faster), "
          f"{len(hits)} hits")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="small scenes (10k, 100k) and 2 views")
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
                view_max_weights(gaussians, *view(99, width, height), width, height, tau=args.tau,
                                 backend=backend, budget=args.budget)  # warm-up (Triton compiles here)
                seconds, cpu, peak, hits = time_view(gaussians, width, height, backend, args.budget, args.tau,
                                                     args.views, device)
                elements = hits.stats["elements"]
                print(f"{backend:>7} {resolution:>9} {num:>9} {seconds:7.3f} {cpu:7.3f} {peak / 2**20:8.0f} "
                      f"{hits.stats['box_pairs']:>10} {hits.stats['pairs']:>10} "
                      f"{'-' if elements is None else elements:>12} {len(hits):>8}")
        del gaussians
    oracle_ratio(device, args.budget, args.tau)


if __name__ == "__main__":
    main()
