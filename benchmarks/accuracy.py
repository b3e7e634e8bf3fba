"""Accuracy benchmark: SplitGS-Loc against its ablations and a classic SfM map, on synthetic and real images.

Rows (one extractor, one localizer and one RANSAC setting for all; by default the paper's setting: features
sampled at the argmax pixels, ``--sample-at argmax``, and STDLoc's sparse localizer, ``--localizer-preset sparse``;
``--extractor disk --sample-at centre --localizer-preset default`` measures the project's defaults instead):
- SplitGS-Loc and PlugGS-Loc: ``build.build_map`` with the paper's presets (``split``, ``plug``);
- SplitGS-Loc + point refinement (``split-refine``): ``split`` with ``refine_points.enabled`` (``build.refine_points``);
- Projection+Average (paper Table 3b): ``build_map(selector="proj-avg")`` at PlugGS-Loc's anchor budget;
- NN upsampling (paper Table 3b): ``build_map(selector="nn-upsampling")`` with anchors = SplitGS-Loc's map points / 4
  on the same scene (each chosen parent brings itself and 3 midpoints): maps of about equal size;
- SfM map (the "HLoc / Active Search" row): ``pipelines.sfm_map.build_sfm_map`` on the training views.

Scenes (prepared once into ``--work`` and reused): synthetic indoor and outdoor scenes (``gsff_plugin.synthetic``,
several seeds), ``lund_door`` (leave-one-out folds, pooled), ``snowmiku`` (distorted photos, points triangulated
at the poses) and ``snowmiku_colmap`` (the photometrically fitted 3DGS). lund_door's and snowmiku's Gaussians
come from COLMAP points and are NOT photometrically trained; the tables say so.

Columns: median error (cm / deg), recall at 1cm/1deg, 5cm/5deg, 25cm/2deg, map points, map MB (xyz float64 +
float16 descriptors), mapping seconds, ms per query, mean many-to-one matches and inliers per query. Distances
of real scenes are in the units of their COLMAP model ("cm" = 0.01 units). Query keypoints are extracted once
per query and shared by the rows (same extractor, same image); every row's ms per query is that extraction
plus its own matching and PnP.

    python -m benchmarks.accuracy --quick          # the quick suite
    python -m benchmarks.accuracy                  # the full suite
    python -m benchmarks.accuracy --sweep [--quick]  # map-capacity, tau and beta sweep on one synthetic scene
    python -m benchmarks.accuracy --smoke          # the smallest setting: one tiny synthetic scene

Rows that ask for the point refinement (``split-refine``) are skipped, with a line saying so, when the extractor
has no dense descriptors (ALIKED).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import os
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # before torch loads: no thread policy here (docs/RASTER.md)

import numpy as np
from gsff_plugin.adapters import load_image, load_views, read_image
from gsff_plugin.adapters.atomic import atomic_write_text
from gsff_plugin.adapters.real_scenes import SceneFiles
from gsff_plugin.eval.metrics import Threshold, compute_errors, recall_by_group, summarize
from gsff_plugin.eval.plots import plot_error_against_size

from benchmarks.common import (
    SceneSpec,
    SharedDetections,
    add_data_argument,
    markdown_row,
    markdown_table,
    prepare,
    synthetic,
)
from gsff_plugin import logger
from gsff_plugin.config import BuildConfig, LocalizerConfig, RunSettings
from gsff_plugin.features import PRECISIONS, Extractor, get_extractor
from gsff_plugin.gsff_map import GSFFMap
from gsff_plugin.pipelines.build import build_map
from gsff_plugin.pipelines.localize_image import localize_image
from gsff_plugin.pipelines.sfm_map import SfMConfig, build_sfm_map

ROWS = ("split", "split-refine", "plug", "proj-avg", "nn-upsampling", "sfm")
LABELS = {
    "split": "SplitGS-Loc",
    "split-refine": "SplitGS-Loc + point refinement",
    "plug": "PlugGS-Loc",
    "proj-avg": "Projection+Average",
    "nn-upsampling": "NN upsampling",
    "sfm": "SfM map (HLoc-style)",
}
RECALLS = ("1cm1deg", "5cm5deg", "25cm2deg")
FIVE_CM_FIVE_DEG = Threshold(0.05, 5.0)
DEFAULT_WORK = Path(tempfile.gettempdir()) / "gsff-accuracy"


QUICK_SIZE = dict(num_train=12, num_query=8, num_gaussians=80_000, size=(480, 360))
FULL_SIZE = dict(num_train=20, num_query=12, num_gaussians=200_000, size=(480, 360))
SUITES = {
    "quick": [
        synthetic("indoor", 0, **QUICK_SIZE),
        SceneSpec("snowmiku_colmap", "snowmiku_colmap", map_every=8),
    ],
    "full": [
        synthetic("indoor", 0, **FULL_SIZE),
        synthetic("indoor", 1, **FULL_SIZE),
        synthetic("outdoor", 0, **FULL_SIZE),
        synthetic("outdoor", 1, **FULL_SIZE),
        SceneSpec("lund_door", "lund_door", folds=(1, 5, 9)),
        SceneSpec("snowmiku", "snowmiku", map_every=4),
        SceneSpec("snowmiku_colmap", "snowmiku_colmap", map_every=2),
    ],
    "snowmiku84": [SceneSpec("snowmiku_colmap-all", "snowmiku_colmap", map_every=1)],
    "smoke": [synthetic("tiny", 0, num_train=8, num_query=2, num_gaussians=12_000)],
}
"""``snowmiku84``: the fitted snowmiku 3DGS mapped from all 84 training photos (run with ``--rows split
split-refine sfm``). ``smoke``: the tiny synthetic room only (8 training views, 2 queries at 320x240, 12k
Gaussians), every row: the code paths in well under a minute, no shared data."""


def row_config(row: str, features: str, **overrides) -> BuildConfig:
    """The build configuration of a Gaussian row (the SfM row has its own ``SfMConfig``). NN upsampling without
    a ``select.anchors`` override takes 3/4 of SplitGS-Loc's (the suite passes SplitGS-Loc's map points / 4).
    Features are sampled at the paper's argmax pixels unless ``register.sample_at`` is overridden."""
    overrides.setdefault("register.sample_at", "argmax")
    overrides["register.extractor"] = features
    if row in ("split", "plug"):
        return BuildConfig.preset(row, **{"refine_points.enabled": False, **overrides})
    if row == "split-refine":
        return BuildConfig.preset("split", **{**overrides, "refine_points.enabled": True})
    if row == "proj-avg":
        return BuildConfig.preset("plug", **overrides)
    if row == "nn-upsampling":
        overrides.setdefault("select.anchors", 3 * BuildConfig.preset("split").select.anchors // 4)
        return BuildConfig.preset("split", **overrides)
    raise ValueError(f"row {row!r} has no BuildConfig")


def build_row(row: str, scene: SceneFiles, config: BuildConfig | None, extractor: Extractor, work: Path,
              device: str, map_name: str = "") -> tuple[GSFFMap, float]:
    """The map of one row on one scene folder and its mapping seconds (inputs to finished map, not writing).
    The Gaussian rows' maps are also written to ``work/maps/<scene>/<map_name or row>``; the SfM map's
    keypoints come from ``extractor`` (the queries' one)."""
    start = time.perf_counter()
    if row in ("split", "split-refine", "plug", "proj-avg", "nn-upsampling"):
        gsff_map = build_map(scene.colmap_dir, scene.images_dir, scene.gaussians,
                             work / "maps" / scene.name / (map_name or row), config=config,
                             run=RunSettings(device=device, overwrite=True),
                             selector=None if row in ("split", "split-refine", "plug") else row)
        return gsff_map, float(gsff_map.stats["total_seconds"])
    views = load_views(scene.colmap_dir, scene.images_dir, max_size=BuildConfig().register.max_size)
    gsff_map = build_sfm_map(views, lambda v: load_image(v).to(device), extractor, BuildConfig().register.max_size,
                             SfMConfig())
    return gsff_map, time.perf_counter() - start


def localize_scene(gsff_map: GSFFMap, scene: SceneFiles, config: LocalizerConfig, shared: SharedDetections,
                   device: str) -> tuple[dict, list[dict]]:
    """Estimates ``{name: pose}`` of the scene's queries and one record per query (matches, inliers, ms)."""
    estimates, records = {}, []
    for name, camera in scene.query_list():
        image = read_image(scene.images_dir / name)
        result = localize_image(gsff_map, image, camera, config, name=name, device=device)
        extract_ms = 1e3 * shared.seconds[shared.last_key]
        records.append({
            "name": name, "success": result.success, "matches": result.num_matches,
            "many_to_one": result.num_many_to_one, "inliers": result.num_inliers,
            "ms": extract_ms + result.match_ms + result.pnp_ms,
        })
        if result.success:
            estimates[name] = result.cam_from_world
    return estimates, records


def run_row(row, scenes, config, localizer, work, device, shared: SharedDetections,
            map_name: str = "") -> dict:
    """Build and localize one row on every folder of a scene (folds pooled); the row's table entry, with every
    query's errors (``queries``: name -> [metres, degrees], inf / 180 when not localized)."""
    gt, estimates, records, points, megabytes, seconds, database, stages = {}, {}, [], [], [], [], [], []
    for scene in scenes:
        gsff_map, mapping_seconds = build_row(row, scene, config, shared.extractor, work, device, map_name)
        with shared:
            found, per_query = localize_scene(gsff_map, scene, localizer, shared, device)
        gt.update(scene.gt_poses())
        estimates.update(found)
        records += per_query
        points.append(len(gsff_map))
        megabytes.append(gsff_map.size_mb())
        seconds.append(mapping_seconds)
        stages.append({"timings": gsff_map.stats.get("timings"), "load_average": os.getloadavg()[0],
                       "point_refinement": gsff_map.stats.get("point_refinement")})
        if row == "sfm":  # what hloc keeps besides: every training keypoint, float16 (x, y, score, descriptor)
            database.append(gsff_map.stats["counts"]["keypoints"] * (gsff_map.descriptor_dim + 3) * 2 / 1e6)
        del gsff_map
    errors = compute_errors(gt, estimates)
    summary = summarize(errors)
    kinds = {name: kind for scene in scenes for name, kind in scene.query_kinds().items()}
    return {
        "row": row, "median_t_cm": summary["median_t_cm"], "median_r_deg": summary["median_r_deg"],
        "recall": {key: summary["recall"][key] for key in RECALLS},
        "num_queries": summary["num_queries"], "num_localized": summary["num_localized"],
        "map_points": float(np.mean(points)), "map_mb": float(np.mean(megabytes)),
        "mapping_s": float(np.mean(seconds)),
        "ms_per_query": float(np.mean([r["ms"] for r in records])),
        "many_to_one": float(np.mean([r["many_to_one"] for r in records])),
        "inliers": float(np.mean([r["inliers"] for r in records])),
        "config": dataclasses.asdict(config) if config is not None else dataclasses.asdict(SfMConfig()),
        "keypoint_database_mb": float(np.mean(database)) if database else None,
        "queries": {n: [float(t), float(r)] for n, t, r in zip(errors.names, errors.t_err, errors.r_err, strict=True)},
        "recall_5cm5deg_by_kind": recall_by_group(errors, kinds, FIVE_CM_FIVE_DEG),
        "build_stats": stages,
    }


COLUMNS = ("method", "median cm / deg", "1cm/1deg", "5cm/5deg", "25cm/2deg", "points", "MB", "mapping s",
           "ms/query", "many-to-one", "inliers")
HEADER = markdown_table(COLUMNS, [])


def table_row(label: str, entry: dict) -> str:
    return markdown_row([label, f"{entry['median_t_cm']:.2f} / {entry['median_r_deg']:.3f}",
                         *(f"{100 * entry['recall'][key]:.1f}" for key in RECALLS), f"{entry['map_points']:.0f}",
                         f"{entry['map_mb']:.2f}", f"{entry['mapping_s']:.1f}", f"{entry['ms_per_query']:.0f}",
                         f"{entry['many_to_one']:.0f}", f"{entry['inliers']:.0f}"])


def scene_section(name: str, scenes: list[SceneFiles], entries: list[dict]) -> str:
    first = scenes[0]
    train = len(first.info()["train"])
    queries = sum(len(s.query_list()) for s in scenes)
    folds = f", {len(scenes)} leave-one-out folds pooled" if len(scenes) > 1 else ""
    units = "metres" if name.startswith("synthetic") else "COLMAP model units"
    lines = [f"### {name}", "", f"{train} training views, {queries} queries{folds}; distances in {units}; "
             f"Gaussians: {first.gaussians_note}.", "", HEADER]
    lines += [table_row(LABELS[e["row"]], e) for e in entries]
    return "\n".join(lines)


def overall_section(results: dict[str, list[dict]]) -> str:
    """Per row the plain mean over scenes of every column (the paper's average row)."""
    lines = ["### overall (mean over scenes)", "", HEADER]
    for row in ROWS:
        entries = [e for scene in results.values() for e in scene if e["row"] == row]
        if not entries:
            continue
        mean = {key: float(np.mean([e[key] for e in entries])) for key in
                ("median_t_cm", "median_r_deg", "map_points", "map_mb", "mapping_s", "ms_per_query", "many_to_one",
                 "inliers")}
        mean["recall"] = {key: float(np.mean([e["recall"][key] for e in entries])) for key in RECALLS}
        lines.append(table_row(LABELS[row], mean))
    return "\n".join(lines)


def targets_section(results: dict[str, list[dict]]) -> str:
    """The issue's targets, checked on the measured numbers."""
    lines = ["### targets", ""]
    for scene, entries in results.items():
        by_row = {e["row"]: e for e in entries}
        if "indoor" in scene:
            low = [LABELS[r] for r, e in by_row.items() if e["recall"]["5cm5deg"] < 0.95]
            lines.append(f"- {scene}: every method >= 95 % within 5cm/5deg: "
                         + ("yes" if not low else f"no ({', '.join(low)} below)"))
            for row, entry in by_row.items():
                kinds = ", ".join(f"{kind} {100 * share:.0f} %" for kind, share in
                                  entry.get("recall_5cm5deg_by_kind", {}).items())
                lines.append(f"  - {LABELS[row]} within 5cm/5deg by query kind: {kinds}")
        if {"split", "plug", "proj-avg"} <= set(by_row):
            s, p, a = (by_row[r]["median_t_cm"] for r in ("split", "plug", "proj-avg"))
            lines.append(f"- {scene}: median SplitGS {s:.2f} < PlugGS {p:.2f} < Projection+Average {a:.2f}: "
                         + ("yes" if s < p < a else "no"))
        if {"split", "sfm"} <= set(by_row):
            s, m = by_row["split"], by_row["sfm"]
            small = s["map_mb"] <= m["map_mb"] / 4
            good = s["median_t_cm"] <= m["median_t_cm"]
            lines.append(f"- {scene}: SplitGS map {s['map_mb']:.2f} MB <= 1/4 of SfM {m['map_mb']:.2f} MB: "
                         f"{'yes' if small else 'no'} (with hloc's keypoint database of the training images "
                         f"{m['map_mb'] + m['keypoint_database_mb']:.2f} MB); median {s['median_t_cm']:.2f} <= "
                         f"SfM {m['median_t_cm']:.2f}: {'yes' if good else 'no'}")
    return "\n".join(lines)


def paired_section(results: dict[str, list[dict]]) -> str:
    """Per scene and row, on how many queries (paired, query by query) its translation / rotation error is below
    the SfM map's."""
    lines = ["### paired against the SfM map (queries where the row's error is lower)", "",
             "| scene | method | translation wins | rotation wins | both |", "|---|---|---|---|---|"]
    for scene, entries in results.items():
        by_row = {e["row"]: e for e in entries}
        if "sfm" not in by_row:
            continue
        reference = by_row["sfm"]["queries"]
        for row, entry in by_row.items():
            if row == "sfm":
                continue
            names = sorted(set(entry["queries"]) & set(reference))
            t = sum(entry["queries"][n][0] < reference[n][0] for n in names)
            r = sum(entry["queries"][n][1] < reference[n][1] for n in names)
            both = sum(entry["queries"][n][0] < reference[n][0] and entry["queries"][n][1] < reference[n][1]
                       for n in names)
            lines.append(f"| {scene} | {LABELS[row]} | {t} / {len(names)} | {r} / {len(names)} | "
                         f"{both} / {len(names)} |")
    return "\n".join(lines)


def sweep_configs() -> list[tuple[str, str, BuildConfig | None, dict]]:
    """(series, row, config, swept values) of the map-capacity (paper Fig. 5c), tau and beta sweeps."""
    items = []
    for power in (13, 14, 15):
        items.append(("capacity", "split", {"select.anchors": 2**power}))
        items.append(("capacity", "plug", {"select.anchors": 3 * 2**power}))
    for tau in (0.01, 0.05, 0.1, 0.2):
        items += [("tau", "split", {"aggregate.tau": tau}), ("tau", "plug", {"aggregate.tau": tau})]
    for beta in (0.5, 1.0, 1.4):
        items.append(("beta", "split", {"split.beta": beta}))
    return items


def run_sweep(scene_spec: SceneSpec, args, work: Path, localizer: LocalizerConfig) -> str:
    scenes = prepare(scene_spec, work, args.extractor, args.data)
    shared = SharedDetections(get_extractor(args.extractor, args.device, args.precision))
    done: dict[tuple, dict] = {}
    rows = []
    for series, row, values in sweep_configs():
        config = row_config(row, args.extractor, **{"register.sample_at": args.sample_at,
                                                    "register.precision": args.precision, **values})
        key = (row, config)
        if key not in done:
            logger.info("sweep %s: %s %s", series, row, values)
            done[key] = run_row(row, scenes, config, localizer, work, args.device, shared,
                                map_name=f"sweep-{row}")
        rows.append((series, row, values, done[key]))
    lines = [f"### sweep on {scene_spec.name}", "", "| series | method | setting | median cm / deg | 5cm/5deg | "
             "points | MB | mapping s |", "|---|---|---|---|---|---|---|---|"]
    for series, row, values, e in rows:
        setting = ", ".join(f"{k} {v}" for k, v in values.items())
        lines.append(f"| {series} | {LABELS[row]} | {setting} | {e['median_t_cm']:.2f} / {e['median_r_deg']:.3f} | "
                     f"{100 * e['recall']['5cm5deg']:.1f} | {e['map_points']:.0f} | {e['map_mb']:.2f} | "
                     f"{e['mapping_s']:.1f} |")
    plot_error_against_size({LABELS[row]: [(e["map_mb"], e["median_t_cm"], e["median_r_deg"]) for series, r, _, e
                                           in rows if series == "capacity" and r == row] for row in ("split", "plug")},
                            Path(args.out).with_suffix(".png"))
    lines += ["", f"Plot: {Path(args.out).with_suffix('.png').name} (median error against map size)."]
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="the quick suite (same as --suite quick)")
    parser.add_argument("--smoke", action="store_true", help="the smallest setting (same as --suite smoke)")
    parser.add_argument("--suite", choices=sorted(SUITES), default="full")
    parser.add_argument("--sweep", action="store_true", help="the capacity / tau / beta sweep instead of the suite")
    parser.add_argument("--work", type=Path, default=DEFAULT_WORK, help="scene cache and map folders")
    add_data_argument(parser)
    parser.add_argument("--out", default=None, help="markdown output (default: <work>/accuracy[-quick|-sweep].md)")
    parser.add_argument("--extractor", default="aliked-t16", help="one extractor for every row and query")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--rows", nargs="+", default=list(ROWS), choices=ROWS)
    parser.add_argument("--scenes", nargs="+", default=None, help="only these scene names of the suite")
    parser.add_argument("--sample-at", choices=["argmax", "centre", "auto"], default="argmax",
                        help="where registration samples the features (argmax: the paper's)")
    parser.add_argument("--localizer-preset", choices=["sparse", "default", "fast"], default="sparse",
                        help="localizer preset (sparse: STDLoc's, no refinement)")
    parser.add_argument("--precision", choices=PRECISIONS, default="auto",
                        help="extractor arithmetic of every map and query (auto: bfloat16 DISK on AMX CPUs, the "
                             "project's default; tables before December 2026 are float32)")
    args = parser.parse_args()
    logger.setLevel(logging.WARNING)
    suite = "quick" if args.quick else "smoke" if args.smoke else args.suite
    args.out = args.out or str(args.work / f"accuracy-{suite}{'-sweep' if args.sweep else ''}.md")
    localizer = LocalizerConfig.preset(args.localizer_preset, precision=args.precision)
    start = time.perf_counter()
    load = os.getloadavg()[0]
    specs = [s for s in SUITES[suite] if args.scenes is None or s.name in args.scenes]
    header = [f"## accuracy benchmark ({suite}{', sweep' if args.sweep else ''})", "",
              f"Features {args.extractor} at 640 px for every row and query, sampled at {args.sample_at}; localizer "
              f"{args.localizer_preset} {localizer}; precision {args.precision}; device "
              f"{args.device}; load average at start {load:.1f}.", ""]
    if args.sweep:
        body = run_sweep(next(s for s in specs if s.kind == "synthetic"), args, args.work, localizer)
        results = {}
    else:
        results, sections = {}, []
        for spec in specs:
            scenes = prepare(spec, args.work, args.extractor, args.data)
            shared = SharedDetections(get_extractor(args.extractor, args.device, args.precision))
            results[spec.name] = []
            for row in args.rows:
                if row == "split-refine" and not shared.extractor.has_dense_descriptors:
                    print(f"{spec.name:>22} {LABELS[row]:>22}: skipped ({args.extractor} has no dense "
                          "descriptors)", flush=True)
                    continue
                split = [e for e in results[spec.name] if e["row"] == "split"]
                overrides = {"register.sample_at": args.sample_at, "register.precision": args.precision}
                if row == "nn-upsampling" and split:  # equal map size: 4 points per chosen parent
                    overrides["select.anchors"] = max(1, round(split[0]["map_points"] / 4))
                config = None if row == "sfm" else row_config(row, args.extractor, **overrides)
                clock = time.perf_counter()
                results[spec.name].append(run_row(row, scenes, config, localizer, args.work,
                                                  args.device, shared))
                print(f"{spec.name:>22} {LABELS[row]:>22}: {table_row('', results[spec.name][-1])} "
                      f"({time.perf_counter() - clock:.0f} s)", flush=True)
            sections.append(scene_section(spec.name, scenes, results[spec.name]))
        body = "\n\n".join(sections + [overall_section(results), paired_section(results), targets_section(results)])
    total = time.perf_counter() - start
    text = "\n".join(header) + body + f"\n\nTotal {total / 60:.1f} min (load average at the end "\
        f"{os.getloadavg()[0]:.1f}).\n"
    atomic_write_text(args.out, text)
    atomic_write_text(Path(args.out).with_suffix(".json"), json.dumps(results, indent=1, default=str) + "\n")
    print(text)


if __name__ == "__main__":
    main()
