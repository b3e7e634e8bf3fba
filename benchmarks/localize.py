"""Per-query localization cost: matching and PnP on random maps of 10k / 100k / 1M points, feature extraction.

Each map holds random points in a 10 m cube with random unit 128-D descriptors. A query camera looks at the
cube; ``--keypoints`` (2048) query keypoints are projections of visible map points (descriptor = map
descriptor + noise, pixel noise 0.5 px) or outliers (random pixel, random descriptor), the outlier share
drawn in 30..60 %. Matching runs on a prepared map (``prepare_map``, timed once per map); PnP is pycolmap's
LO-RANSAC + refinement with the localizer's defaults (12 px, 1000..100000 trials, confidence 0.99999).
Wall times are median (min) over the queries; "total CPU ms" is the process CPU time of matching + PnP (all
threads): with ``--threads 1`` on a CPU shared with other work it is the cost without the waiting.

    python -m benchmarks.localize [--sizes 10000 100000 1000000] [--queries 5] [--device cpu|cuda|both]
        [--threads N] [--extractors aliked-n16 disk] [--data DIR]
    python -m benchmarks.localize --smoke    # the smallest setting: one 10k map, 2 queries, DISK once

The extraction times a real 640x480 photo of the shared data (``--data``) when it is there, else a smooth
random image of that size.
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import cv2
import numpy as np
import pycolmap
import torch
from gsff_plugin.adapters.pose import estimate_pose

from benchmarks.common import add_data_argument, markdown_table, ms, timed
from gsff_plugin.features import get_extractor
from gsff_plugin.query.match import match_descriptors, prepare_map

WIDTH, HEIGHT, FOCAL = 640, 480, 500.0
PHOTO = Path("real/snowmiku_colmap/images/20240212_003919.jpg")
"""The photo the extraction is timed on, in the shared data folder."""


def random_map(size: int, dim: int, rng: np.random.Generator) -> tuple[np.ndarray, torch.Tensor]:
    xyz = rng.uniform(-5, 5, size=(size, 3))
    descriptors = torch.nn.functional.normalize(torch.from_numpy(rng.standard_normal((size, dim), np.float32)), dim=1)
    return xyz, descriptors


def look_at_cube(rng: np.random.Generator) -> np.ndarray:
    """World-to-camera 4x4: a camera 12 m from the cube's centre, looking at it from a random direction."""
    centre = rng.normal(size=3)
    centre *= 12.0 / np.linalg.norm(centre)
    forward = -centre / np.linalg.norm(centre)
    right = np.cross(forward, rng.normal(size=3))
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    rotation = np.stack([right, down, forward])
    pose = np.eye(4)
    pose[:3, :3], pose[:3, 3] = rotation, -rotation @ centre
    return pose


def synthetic_query(xyz, descriptors, num_keypoints, rng):
    """Keypoints (K,2) COLMAP pixels, their descriptors (K,D), and the outlier share used."""
    pose = look_at_cube(rng)
    cam = xyz @ pose[:3, :3].T + pose[:3, 3]
    pixels = FOCAL * cam[:, :2] / cam[:, 2:] + [WIDTH / 2, HEIGHT / 2]
    visible = np.nonzero((cam[:, 2] > 0) & (pixels >= 0).all(1) & (pixels < [WIDTH, HEIGHT]).all(1))[0]
    outlier_share = rng.uniform(0.3, 0.6)
    num_inliers = min(len(visible), int(round((1 - outlier_share) * num_keypoints)))
    chosen = rng.choice(visible, num_inliers, replace=False)
    num_outliers = num_keypoints - num_inliers
    points = np.concatenate(
        [pixels[chosen] + rng.normal(0, 0.5, (num_inliers, 2)), rng.uniform([0, 0], [WIDTH, HEIGHT], (num_outliers, 2))]
    )
    noise = 0.05 * torch.from_numpy(rng.standard_normal((num_keypoints, descriptors.shape[1]), np.float32))
    query = torch.cat([descriptors[torch.from_numpy(chosen)], torch.zeros(num_outliers, descriptors.shape[1])])
    query = torch.nn.functional.normalize(query + noise, dim=1)
    return points, query, num_outliers / num_keypoints


def bench_size(size, args, device, rng):
    xyz, descriptors = random_map(size, 128, rng)
    camera = pycolmap.Camera(model="SIMPLE_PINHOLE", width=WIDTH, height=HEIGHT, params=[FOCAL, WIDTH / 2, HEIGHT / 2])
    start = time.perf_counter()
    prepared = prepare_map(descriptors.to(device))
    if device.type == "cuda":
        torch.cuda.synchronize()
    prepare_ms = 1e3 * (time.perf_counter() - start)
    match_times, pnp_times, cpu_times, inliers, shares = [], [], [], [], []
    # Queries are made before any timing: making one runs numpy matrix products, and OpenBLAS threads that
    # spin after them would take the cores from the matcher (a real localizer runs no such products per query).
    queries = [synthetic_query(xyz, descriptors, args.keypoints, rng) for _ in range(args.queries + 1)]
    for index, (points, query, share) in enumerate(queries):  # the first query warms up
        query = query.to(device)
        start, cpu_start = time.perf_counter(), time.process_time()
        matches = match_descriptors(query, prepared)
        query_idx, map_idx = matches.query_idx.cpu().numpy(), matches.map_idx.cpu().numpy()
        matched = time.perf_counter()
        estimate = estimate_pose(points[query_idx], xyz[map_idx], camera, seed=index)
        done, cpu_done = time.perf_counter(), time.process_time()
        if index:
            cpu_times.append(cpu_done - cpu_start)
            match_times.append(matched - start)
            pnp_times.append(done - matched)
            inliers.append(0 if estimate is None else estimate.num_inliers)
            shares.append(share)
    totals = [match + pnp for match, pnp in zip(match_times, pnp_times, strict=True)]
    print(
        f"| {size:>9,} | {device.type:>4} | {prepare_ms:10.1f} | {ms(match_times)} | {ms(pnp_times)} | "
        f"{ms(totals)} | {1e3 * statistics.median(cpu_times):7.1f} | "
        f"{100 * min(shares):2.0f}-{100 * max(shares):2.0f} % | "
        f"{statistics.median(inliers):7.0f} |"
    )


def load_photo(data: Path) -> torch.Tensor:
    """A real 640x480 photo when the shared data is in ``data``, else a smooth random image of that size."""
    if (data / PHOTO).is_file():
        rgb = cv2.imread(str(data / PHOTO))[:, :, ::-1]
        return torch.from_numpy(cv2.resize(rgb, (WIDTH, HEIGHT)).copy()).permute(2, 0, 1).float() / 255
    noise = torch.rand(1, 3, HEIGHT // 8, WIDTH // 8)
    return torch.nn.functional.interpolate(noise, size=(HEIGHT, WIDTH), mode="bilinear")[0]


def bench_extraction(names, device, repeats, data: Path):
    """Query side (detect 2048 keypoints) and map side (describe 10,000 points) of one 640x480 image."""
    image = load_photo(data).to(device)
    points = torch.from_numpy(np.random.default_rng(0).uniform([0, 0], [WIDTH, HEIGHT], (10_000, 2))).float()
    for name in names:
        extractor = get_extractor(name, device)
        _, detect = timed(lambda e=extractor: e.detect(image, 2048), device, repeats, warmup=True)
        _, describe = timed(lambda e=extractor: e.describe(image, points), device, repeats, warmup=True)
        print(
            f"feature extraction {name:>10} on {device.type}, 640x480: detect 2048 {ms(detect)} ms, "
            f"describe 10k points {ms(describe)} ms"
        )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="*", default=[10_000, 100_000, 1_000_000])
    parser.add_argument("--queries", type=int, default=5, help="timed queries per map size (median reported)")
    parser.add_argument("--keypoints", type=int, default=2048)
    parser.add_argument(
        "--device", choices=["cpu", "cuda", "both"], default="both" if torch.cuda.is_available() else "cpu"
    )
    parser.add_argument("--extractors", nargs="*", default=["aliked-n16", "disk"])
    parser.add_argument("--repeats", type=int, default=3, help="timed extractions per extractor")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, help="torch CPU threads (default: torch's choice)")
    parser.add_argument("--smoke", action="store_true",
                        help="the smallest setting: --sizes 10000 --queries 2 --extractors disk --repeats 1")
    add_data_argument(parser)
    args = parser.parse_args()
    if args.smoke:
        args.sizes, args.queries, args.extractors, args.repeats = [10_000], 2, ["disk"], 1
    if args.threads:
        torch.set_num_threads(args.threads)
    devices = [torch.device("cpu"), torch.device("cuda")] if args.device == "both" else [torch.device(args.device)]
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, pycolmap {pycolmap.__version__}")
    print(f"{args.keypoints} query keypoints, 128-D descriptors, median of {args.queries} queries")
    print(markdown_table(["map size", "dev", "prepare ms", "match ms median (min)", "PnP ms median (min)",
                          "total ms median (min)", "total CPU ms", "outliers", "inliers"], [], align="---:"))
    for device in devices:
        for size in args.sizes:
            bench_size(size, args, device, np.random.default_rng(args.seed))
    for device in devices:
        bench_extraction(args.extractors, device, args.repeats, args.data)


if __name__ == "__main__":
    main()
