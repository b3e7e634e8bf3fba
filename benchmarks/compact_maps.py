"""Compact maps: each map folder re-stored in each descriptor codec, its size, and what its queries lose query by query.

Every ``--map LABEL=FOLDER`` (e.g. a SplitGS-Loc, a PlugGS-Loc and an SfM map folder of the same scene) is
compressed with every ``--codecs`` codec into ``--work`` (``gsff compress``; a map's own codec is the folder
itself), and the queries of the scene folder ``--scene`` (its ``queries_with_intrinsics.txt``, ``queries_gt.txt``
and ``images/``, as ``gsff synth`` and the prepared real scenes write them; ``--names`` keeps the names listed in a
file, one a line) are localized with the default localizer against each, the maps alternating per query. Per map x
codec: median error, recall, ``descriptors.h5`` MB (what ``gsff localize`` loads) and the whole folder's MB, the
cosine of the descriptors to their decoded copies, median ms per query, and the paired per-query wins on the
camera-centre error against the same map in float16 with the two-sided sign test (ties dropped; a failed query
has an infinite error); ``--versus LABEL`` also pairs every row against that map's float16 (e.g. the SfM map).
``--plot`` draws median error against descriptors.h5 MB, one line per map.

    python -m benchmarks.compact_maps --scene SCENE --map split=MAP_SPLIT --map plug=MAP_PLUG --map sfm=MAP_SFM \\
        --codecs float16 pq32 pq16 pq8 --versus sfm --work /tmp/compact --plot compact.png
    python -m benchmarks.compact_maps --smoke --work /tmp/compact   # a small synthetic scene and its plug map

Errors in cm (0.01 scene units) and degrees; recall at 5 cm / 5 deg and 25 cm / 2 deg.
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

import numpy as np
from gsff_plugin.adapters import read_image
from gsff_plugin.adapters.map_io import DESCRIPTORS_FILE, read_map
from gsff_plugin.adapters.real_scenes import read_scene
from gsff_plugin.eval.metrics import compute_errors
from gsff_plugin.eval.paired import compare_paired

from benchmarks.common import markdown_table, path_mb, prepare, synthetic
from gsff_plugin.cli.threads import apply_thread_policy
from gsff_plugin.config import BuildConfig, LocalizerConfig, RunSettings
from gsff_plugin.pipelines.build import build_map
from gsff_plugin.pipelines.compress import compress_folder
from gsff_plugin.pipelines.localize_image import localize_image

STAGES = ("extract_ms", "match_ms", "pnp_ms", "refine_ms")
SMOKE_SCENE = {"num_query": 2}
"""The smoke run's scene: the tiny room with 2 queries."""


def variants(maps: dict[str, Path], codecs: list[str], work: Path) -> dict[tuple[str, str], Path]:
    """(label, codec) -> the map folder in that codec (the map itself in its own codec, else compressed)."""
    found = {}
    for label, folder in maps.items():
        own = json.loads((folder / "build.json").read_text()).get("descriptor_codec", "float16")
        for codec in codecs:
            if codec == own:
                found[label, codec] = folder
            else:
                found[label, codec] = work / f"{label}-{codec}"
                compress_folder(folder, found[label, codec], codec, overwrite=True)
    return found


def localize_query(runs: dict, image, camera, gt_pose, name: str) -> dict:
    """One query against each ``{key: (map, LocalizerConfig)}`` of ``runs``, in order: ``{key: {"t": cm, "r": deg,
    "ms": per query, "match_ms": matching}}`` (a failed query: infinite errors)."""
    records = {}
    for key, (gsff_map, config) in runs.items():
        result = localize_image(gsff_map, image, camera, config, name=name)
        errors = compute_errors({name: gt_pose}, {name: result.cam_from_world} if result.success else {})
        records[key] = {"t": 100 * float(errors.t_err[0]), "r": float(errors.r_err[0]),
                        "ms": sum(getattr(result, stage) or 0.0 for stage in STAGES), "match_ms": result.match_ms}
    return records


def localize_variants(folders: dict, scene, names: list[str]) -> dict:
    """``{key: {name: record}}`` (``localize_query``) with the default localizer, the maps alternating per query."""
    config = LocalizerConfig()
    runs = {key: (read_map(folder, with_tracks=False), config) for key, folder in folders.items()}
    cameras, gt = dict(scene.query_list()), scene.gt_poses()
    records = {key: {} for key in folders}
    for name in names:
        found = localize_query(runs, read_image(scene.images_dir / name), cameras[name], gt[name], name)
        for key, record in found.items():
            records[key][name] = record
    return records


def paired(a: np.ndarray, b: np.ndarray) -> str:
    """``b`` against ``a``: wins (lower error) / losses and the sign test's p-value."""
    result = compare_paired(a, b)
    return f"{result.wins} / {result.losses} (p {result.p_value:.3f})"


def report(records: dict, folders: dict, names: list[str], versus: str | None) -> tuple[list[str], list[list]]:
    header = ["map", "codec", "descriptors.h5 MB", "folder MB", "cosine median / p10", "median cm / deg",
              "5cm5deg %", "25cm2deg %", "ms / query", "wins / losses vs float16"]
    if versus:
        header.append(f"wins / losses vs {versus} float16")
    rows = []
    for (label, codec), folder in folders.items():
        t = np.array([records[label, codec][n]["t"] for n in names])
        r = np.array([records[label, codec][n]["r"] for n in names])
        built = json.loads((folder / "build.json").read_text())["stats"].get("descriptor_codec")
        cosines = "1 / 1" if built is None or codec == "float16" else (
            f"{built['cosine_median']:.3f} / {built['cosine_p10']:.3f}")
        reference = np.array([records[label, "float16"][n]["t"] for n in names]) if (
            label, "float16") in records else None
        row = [label, codec, f"{(folder / DESCRIPTORS_FILE).stat().st_size / 1e6:.3f}", f"{path_mb(folder):.1f}",
               cosines, f"{np.median(t):.2f} / {np.median(r):.3f}", f"{100 * np.mean((t < 5) & (r < 5)):.1f}",
               f"{100 * np.mean((t < 25) & (r < 2)):.1f}",
               f"{np.median([records[label, codec][n]['ms'] for n in names]):.0f}",
               "-" if reference is None or codec == "float16" else paired(reference, t)]
        if versus:
            other = np.array([records[versus, "float16"][n]["t"] for n in names])
            row.append("-" if label == versus else paired(other, t))
        rows.append(row)
    return header, rows


def plot(rows: list[list], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axis = plt.subplots(figsize=(6, 4))
    for label in dict.fromkeys(row[0] for row in rows):
        mine = sorted((float(row[2]), float(row[5].split(" / ")[0]), row[1]) for row in rows if row[0] == label)
        axis.plot([m[0] for m in mine], [m[1] for m in mine], "o-", label=label)
        for mb, cm, codec in mine:
            axis.annotate(codec, (mb, cm), fontsize=7, textcoords="offset points", xytext=(3, 3))
    axis.set_xscale("log")
    axis.set_xlabel("descriptors.h5 (MB)")
    axis.set_ylabel("median error (cm)")
    axis.legend()
    figure.tight_layout()
    figure.savefig(path, dpi=120)


def smoke_map(work: Path) -> tuple[Path, dict[str, Path]]:
    """The smoke run's scene folder and its plug map (built once into ``work``)."""
    scene = prepare(synthetic("tiny", 0, **SMOKE_SCENE), work, "disk", work)[0]
    folder = work / "smoke-plug"
    if not (folder / "build.json").is_file():
        build_map(scene.colmap_dir, scene.images_dir, scene.gaussians, folder, config=BuildConfig.preset("plug"),
                  run=RunSettings(device="cpu", overwrite=True))
    return scene.root, {"plug": folder}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scene", type=Path, help="scene folder with the queries and their ground truth")
    parser.add_argument("--map", action="append", default=[], help="LABEL=FOLDER (repeat)")
    parser.add_argument("--codecs", nargs="+", default=["float16", "pq32", "pq16", "pq8"])
    parser.add_argument("--names", type=Path, help="file of the query names to use, one a line (default: all)")
    parser.add_argument("--versus", help="also pair every row against this map label's float16")
    parser.add_argument("--work", type=Path, required=True, help="folder for the compressed maps")
    parser.add_argument("--plot", type=Path, help="write the plot of error against MB here (PNG)")
    parser.add_argument("--smoke", action="store_true", help="a small synthetic scene's plug map, float16 and pq16")
    parser.add_argument("--threads", type=int, help="torch threads (default: the CLI's policy)")
    args = parser.parse_args()
    apply_thread_policy(args.threads)
    args.work.mkdir(parents=True, exist_ok=True)
    if args.smoke:
        scene_dir, maps = smoke_map(args.work)
        codecs = ["float16", "pq16"]
    else:
        if args.scene is None or not args.map:
            parser.error("give --scene and at least one --map LABEL=FOLDER (or --smoke)")
        scene_dir, codecs = args.scene, args.codecs
        maps = {text.partition("=")[0]: Path(text.partition("=")[2]) for text in args.map}
    if "float16" not in codecs:
        codecs = ["float16", *codecs]
    scene = read_scene(scene_dir)
    names = [name for name, _ in scene.query_list()]
    if args.names:
        wanted = set(args.names.read_text().split())
        names = [name for name in names if name in wanted]
    folders = variants(maps, codecs, args.work)
    records = localize_variants(folders, scene, names)
    header, rows = report(records, folders, names, args.versus)
    print(f"{scene.name}: {len(names)} queries; load average {os.getloadavg()[0]:.1f}")
    print(markdown_table(header, rows))
    if args.plot:
        plot(rows, args.plot)
        print(f"plot: {args.plot}")


if __name__ == "__main__":
    main()
