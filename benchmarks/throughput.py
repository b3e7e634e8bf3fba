"""Per-query stage times (extract, match, PnP, refine) and per-view build stage times of a built map, with each
extractor precision and feature backend run against float32 on torch (the previous code path) in the same run.

Every query of the scene is localized with every ``--precisions`` entry on every ``--backends`` entry in turn,
``--repeats`` times, the variants alternating so that a load change hits all; per stage the min and median ms
over all runs, the median's ratio to the first variant's, and the pose errors (median cm / deg against
``queries_gt.txt``). ``--describe-views N``: the registration's network pass per training view as well (DISK's
dense map of N scene images and the descriptors of ``DESCRIBE_POINTS`` points sampled from it, each variant in
turn), as min / median ms and the ratio to the first variant's.
The map's ``build.json`` gives the build stages' seconds per training view (as that build measured them). The
thread policy of the CLI (``gsff_plugin.cli.threads``) is applied first unless ``--threads`` is given. The load
average is printed with each table: on a shared CPU compare the ratios, not the milliseconds.

    python -m benchmarks.throughput --map MAP --scene SCENE [--presets default fast]
        [--precisions float32 bfloat16] [--backends torch onnxruntime] [--describe-views N] [--repeats 2]
        [--max-queries N] [--threads N]
    python -m benchmarks.throughput --refine-points 1000000 [--repeats 2]
    python -m benchmarks.throughput --smoke    # the smallest setting: --refine-points 2000 --repeats 1

``--refine-points N`` times one refinement round (``refine_correspondences``) of N map points projecting into
a 640x480 smooth random 128-D dense map, each point's descriptor that of a pixel within 1 px plus noise.

SCENE is a scene folder prepared by ``python -m benchmarks.accuracy`` (``queries_with_intrinsics.txt``,
``queries_gt.txt``, ``images/``), MAP a map built from it (``gsff build`` or accuracy.py's ``maps/``).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time
from pathlib import Path

import numpy as np
import torch
from gsff_plugin.adapters import read_image
from gsff_plugin.adapters.map_io import read_map
from gsff_plugin.adapters.real_scenes import read_scene
from gsff_plugin.eval.metrics import compute_errors

from gsff_plugin.cli.threads import apply_thread_policy
from gsff_plugin.config import LocalizerConfig
from gsff_plugin.features import BACKENDS, get_extractor
from gsff_plugin.gsff_map import GSFFMap
from gsff_plugin.pipelines.localize_image import localize_image

STAGES = ("extract_ms", "match_ms", "pnp_ms", "refine_ms")
DESCRIBE_POINTS = 4096
"""Points a training view's descriptors are sampled at in ``describe_table`` (the snowmiku maps: 2k to 5k)."""


def query_table(gsff_map: GSFFMap, scene, presets: list[str], variants: list[tuple[str, str]], repeats: int,
                max_queries: int | None) -> list[str]:
    """Markdown rows: preset, precision, backend, per-stage min / median ms, total, ratio to the first variant
    (``(precision, backend)``), errors."""
    queries = scene.query_list()[:max_queries]
    images = {name: read_image(scene.images_dir / name) for name, _ in queries}
    gt = scene.gt_poses()
    rows = []
    for preset in presets:
        times = {variant: {stage: [] for stage in (*STAGES, "total")} for variant in variants}
        poses = {variant: {} for variant in variants}
        ran = {}
        for _ in range(repeats):
            for name, camera in queries:
                for variant in variants:
                    precision, backend = variant
                    config = LocalizerConfig.preset(preset, precision=precision, feature_backend=backend)
                    start = time.perf_counter()
                    result = localize_image(gsff_map, images[name], camera, config, name=name)
                    times[variant]["total"].append(1e3 * (time.perf_counter() - start))
                    for stage in STAGES:
                        times[variant][stage].append(getattr(result, stage))
                    ran[variant] = (result.precision, result.feature_backend)
                    if result.success:
                        poses[variant][name] = result.cam_from_world
        base = statistics.median(times[variants[0]]["total"])
        for variant in variants:
            cells = [f"{min(v):.0f} / {statistics.median(v):.0f}" for v in times[variant].values()]
            errors = compute_errors({n: gt[n] for n, _ in queries}, poses[variant])
            localized = errors.t_err[np.isfinite(errors.t_err)]
            accuracy = (f"{100 * np.median(errors.t_err):.2f} / {np.median(errors.r_err):.3f}, "
                        f"{len(localized)}/{len(queries)}")
            ratio = statistics.median(times[variant]["total"]) / base
            rows.append(f"| {preset} | {' | '.join(ran[variant])} | " + " | ".join(cells)
                        + f" | {ratio:.2f} | {accuracy} |")
    return rows


def describe_table(extractor_name: str, scene, variants: list[tuple[str, str]], views: int,
                   repeats: int) -> list[str]:
    """Markdown rows: precision, backend, min / median ms of ``describe`` (the dense map and ``DESCRIBE_POINTS``
    descriptors) per scene image, ratio to the first variant's median; the variants alternate image by image."""
    names = sorted(path.name for path in scene.images_dir.iterdir())[:views]
    images = [read_image(scene.images_dir / name) for name in names]
    points = torch.from_numpy(np.random.default_rng(0).uniform(0, 1, (DESCRIBE_POINTS, 2)).astype(np.float32))
    extractors = {variant: get_extractor(extractor_name, "cpu", *variant) for variant in variants}
    times = {variant: [] for variant in variants}
    for _ in range(repeats):
        for image in images:
            size = torch.tensor([image.shape[2], image.shape[1]], dtype=torch.float32)
            for variant, extractor in extractors.items():
                start = time.perf_counter()
                extractor.describe(image, points * size)
                times[variant].append(1e3 * (time.perf_counter() - start))
    base = statistics.median(times[variants[0]])
    return [f"| {extractor.precision} | {extractor.backend} | {min(times[variant]):.0f} / "
            f"{statistics.median(times[variant]):.0f} | {statistics.median(times[variant]) / base:.2f} |"
            for variant, extractor in extractors.items()]


def build_table(map_dir: Path) -> list[str]:
    """Markdown rows: each build stage's seconds in all and per training view, from the map's build.json."""
    info = json.loads((map_dir / "build.json").read_text(encoding="utf-8"))
    views = info["counts"]["views"]
    timings = info["stats"]["timings"]
    register = info.get("config", {}).get("register", {})
    precision, backend = register.get("precision", "float32"), register.get("feature_backend", "torch")
    return [f"| {stage} | {seconds:.1f} | {seconds / views:.2f} |" for stage, seconds in timings.items()] + [
        f"\n{views} views, extractor {info['extractor']} in {precision} on {backend}"]


def refine_timing(count: int, repeats: int) -> str:
    """Min / median ms of one refinement round of ``count`` points on a random dense map, and the points kept."""
    import pycolmap

    from gsff_plugin.query.refine import refine_correspondences

    width, height, dim, focal = 640, 480, 128, 500.0
    rng = np.random.default_rng(0)
    noise = torch.from_numpy(rng.standard_normal((1, dim, height + 2, width + 2), dtype=np.float32))
    dense = torch.nn.functional.normalize(torch.nn.functional.avg_pool2d(noise, 3, 1)[0].permute(1, 2, 0), dim=-1)
    dense = dense.contiguous()
    pixels = rng.uniform([0, 0], [width, height], (count, 2))
    near = np.clip(np.floor(pixels + rng.integers(-1, 2, (count, 2))), 0, [width - 1, height - 1]).astype(int)
    jitter = torch.from_numpy(rng.standard_normal((count, dim), dtype=np.float32))
    descriptors = torch.nn.functional.normalize(dense[near[:, 1], near[:, 0]] + 0.03 * jitter, dim=1)
    depth = rng.uniform(2.0, 5.0, count)
    xyz = np.column_stack([(pixels - [width / 2, height / 2]) / focal * depth[:, None], depth])
    camera = pycolmap.Camera(model="SIMPLE_PINHOLE", width=width, height=height,
                             params=[focal, width / 2, height / 2])
    seconds = []
    for _ in range(repeats):
        start = time.perf_counter()
        kept = refine_correspondences(dense, xyz, descriptors, camera, np.eye(4))
        seconds.append(time.perf_counter() - start)
    return (f"refinement of {count} points: {1e3 * min(seconds):.0f} / {1e3 * statistics.median(seconds):.0f} ms "
            f"min / median, {len(kept)} kept, torch threads {torch.get_num_threads()}, "
            f"load average {os.getloadavg()[0]:.1f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--map", type=Path)
    parser.add_argument("--scene", type=Path)
    parser.add_argument("--refine-points", type=int, help="time the refinement of this many points instead")
    parser.add_argument("--presets", nargs="+", default=["default", "fast"], choices=["default", "sparse", "fast"])
    parser.add_argument("--precisions", nargs="+", default=["float32", "bfloat16"],
                        choices=["float32", "bfloat16", "auto"])
    parser.add_argument("--backends", nargs="+", default=["torch"], choices=list(BACKENDS),
                        help="feature backends, each with every precision")
    parser.add_argument("--describe-views", type=int, default=0,
                        help="also time the registration's network pass on this many scene images")
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--max-queries", type=int)
    parser.add_argument("--threads", type=int, help="torch threads (default: the CLI's policy)")
    parser.add_argument("--smoke", action="store_true", help="the smallest setting: --refine-points 2000 --repeats 1")
    args = parser.parse_args()
    if args.smoke:
        args.refine_points, args.repeats = 2000, 1
    apply_thread_policy(args.threads)
    if args.refine_points:
        print(refine_timing(args.refine_points, args.repeats))
        return
    if args.map is None or args.scene is None:
        parser.error("--map and --scene are needed (or --refine-points)")
    gsff_map = read_map(args.map, with_tracks=False)
    scene = read_scene(args.scene)
    print(f"{args.map}: {len(gsff_map)} points; torch threads {torch.get_num_threads()}; "
          f"load average at start {os.getloadavg()[0]:.1f}\n")
    variants = [(precision, backend) for precision in args.precisions for backend in args.backends]
    print("| preset | precision | backend | extract ms min / med | match | PnP | refine | total | total ratio | "
          "median cm / deg, localized |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for row in query_table(gsff_map, scene, args.presets, variants, args.repeats, args.max_queries):
        print(row)
    print(f"\nload average at the end {os.getloadavg()[0]:.1f}\n")
    if args.describe_views:
        print(f"| precision | backend | describe ms per view min / med ({gsff_map.extractor}) | ratio |\n"
              "|---|---|---|---|")
        print("\n".join(describe_table(gsff_map.extractor, scene, variants, args.describe_views, args.repeats)))
        print(f"\nload average at the end {os.getloadavg()[0]:.1f}\n")
    print("| build stage | s | s per view |\n|---|---|---|")
    print("\n".join(build_table(args.map)))


if __name__ == "__main__":
    main()
