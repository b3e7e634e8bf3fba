"""Per-query stage times (extract, match, PnP, refine) and per-view build stage times of a built map, with each
extractor precision run against float32 (the previous code path) in the same run.

Every query of the scene is localized with every ``--precisions`` entry in turn, ``--repeats`` times, the
precisions alternating so that a load change hits both; per stage the min and median ms over all runs, the
median's ratio to the first precision's, and the pose errors (median cm / deg against ``queries_gt.txt``).
The map's ``build.json`` gives the build stages' seconds per training view (as that build measured them). The
thread policy of the CLI (``gsff_plugin.cli.threads``) is applied first unless ``--threads`` is given. The load
average is printed with each table: on a shared CPU compare the ratios, not the milliseconds.

    python -m benchmarks.throughput --map MAP --scene SCENE [--presets default fast]
        [--precisions float32 bfloat16] [--repeats 2] [--max-queries N] [--threads N]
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
from gsff_plugin.gsff_map import GSFFMap
from gsff_plugin.pipelines.localize_image import localize_image

STAGES = ("extract_ms", "match_ms", "pnp_ms", "refine_ms")


def query_table(gsff_map: GSFFMap, scene, presets: list[str], precisions: list[str], repeats: int,
                max_queries: int | None) -> list[str]:
    """Markdown rows: preset, precision, per-stage min / median ms, total, ratio to the first precision, errors."""
    queries = scene.query_list()[:max_queries]
    images = {name: read_image(scene.images_dir / name) for name, _ in queries}
    gt = scene.gt_poses()
    rows = []
    for preset in presets:
        times = {precision: {stage: [] for stage in (*STAGES, "total")} for precision in precisions}
        poses = {precision: {} for precision in precisions}
        for _ in range(repeats):
            for name, camera in queries:
                for precision in precisions:
                    config = LocalizerConfig.preset(preset, precision=precision)
                    start = time.perf_counter()
                    result = localize_image(gsff_map, images[name], camera, config, name=name)
                    times[precision]["total"].append(1e3 * (time.perf_counter() - start))
                    for stage in STAGES:
                        times[precision][stage].append(getattr(result, stage))
                    if result.success:
                        poses[precision][name] = result.cam_from_world
        base = statistics.median(times[precisions[0]]["total"])
        for precision in precisions:
            cells = [f"{min(v):.0f} / {statistics.median(v):.0f}" for v in times[precision].values()]
            errors = compute_errors({n: gt[n] for n, _ in queries}, poses[precision])
            localized = errors.t_err[np.isfinite(errors.t_err)]
            accuracy = (f"{100 * np.median(errors.t_err):.2f} / {np.median(errors.r_err):.3f}, "
                        f"{len(localized)}/{len(queries)}")
            ratio = statistics.median(times[precision]["total"]) / base
            rows.append(f"| {preset} | {precision} | " + " | ".join(cells) + f" | {ratio:.2f} | {accuracy} |")
    return rows


def build_table(map_dir: Path) -> list[str]:
    """Markdown rows: each build stage's seconds in all and per training view, from the map's build.json."""
    info = json.loads((map_dir / "build.json").read_text(encoding="utf-8"))
    views = info["counts"]["views"]
    timings = info["stats"]["timings"]
    precision = info.get("config", {}).get("precision", "float32")
    return [f"| {stage} | {seconds:.1f} | {seconds / views:.2f} |" for stage, seconds in timings.items()] + [
        f"\n{views} views, extractor {info['extractor']} in {precision}"]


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
    print("| preset | precision | extract ms min / med | match | PnP | refine | total | total ratio | "
          "median cm / deg, localized |")
    print("|---|---|---|---|---|---|---|---|---|")
    for row in query_table(gsff_map, scene, args.presets, args.precisions, args.repeats, args.max_queries):
        print(row)
    print(f"\nload average at the end {os.getloadavg()[0]:.1f}\n")
    print("| build stage | s | s per view |\n|---|---|---|")
    print("\n".join(build_table(args.map)))


if __name__ == "__main__":
    main()
