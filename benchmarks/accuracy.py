"""Accuracy benchmark: SplitGS-Loc against its ablations and a classic SfM map, on synthetic and real images.

Rows (one extractor, one localizer and one RANSAC setting for all; by default the paper's setting: features
sampled at the argmax pixels, ``--sample-at argmax``, and STDLoc's sparse localizer, ``--localizer sparse``;
``--features disk --sample-at centre --localizer default`` measures the project's defaults instead):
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

    python benchmarks/accuracy.py --quick          # the quick suite
    python benchmarks/accuracy.py                  # the full suite
    python benchmarks/accuracy.py --sweep [--quick]  # map-capacity, tau and beta sweep on one synthetic scene
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import logging
import os
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # before torch loads: no thread policy here (docs/RASTER.md)

import numpy as np
from gsff_plugin.adapters import load_image, load_views, read_image
from gsff_plugin.adapters.atomic import atomic_write_text
from gsff_plugin.eval.metrics import PoseErrors, Threshold, compute_errors, recall, summarize
from real_scenes import (
    SceneFiles,
    prepare_lund_door,
    prepare_snowmiku,
    prepare_snowmiku_colmap,
    read_scene,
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


@dataclass(frozen=True)
class SceneSpec:
    """One scene of a suite. ``kind``: synthetic | lund_door | snowmiku | snowmiku_colmap.

    Synthetic: ``preset``, ``seed`` and ``overrides`` of ``make_scene`` (num_train, num_query, num_gaussians,
    size). lund_door: the leave-one-out ``folds`` (indices of the held-out photo). snowmiku*: ``map_every``
    (every n-th training photo goes into the map).
    """

    name: str
    kind: str
    preset: str = ""
    seed: int = 0
    overrides: dict = field(default_factory=dict)
    folds: tuple[int, ...] = ()
    map_every: int = 1


def synthetic(preset: str, seed: int, **overrides) -> SceneSpec:
    return SceneSpec(f"synthetic-{preset}-{seed}", "synthetic", preset, seed, overrides)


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
}
"""``snowmiku84``: the fitted snowmiku 3DGS mapped from all 84 training photos (run with ``--rows split
split-refine sfm``)."""


def source_digest(*modules) -> str:
    """8 hex digits of the source files of ``modules`` (packages: every .py file in them): a scene cached under
    an older version of the code that makes it is not reused."""
    digest = hashlib.sha1()
    for module in modules:
        path = Path(module.__file__)
        files = sorted(path.parent.glob("*.py")) if path.name == "__init__.py" else [path]
        for file in files:
            digest.update(file.read_bytes())
    return digest.hexdigest()[:8]


def prepare(spec: SceneSpec, work: Path, extractor: str, data: Path) -> list[SceneFiles]:
    """The scene folder(s) of ``spec`` in ``work`` (made once per version of the code that makes them, then
    reused): one per lund_door fold. ``data``: the shared data folder (real scenes in ``data/real``)."""
    import real_scenes

    import gsff_plugin.synthetic as synthetic_package

    if spec.kind == "synthetic":
        root = work / "scenes" / source_digest(synthetic_package)
        key = "".join(f"-{k}{v[0]}x{v[1]}" if k == "size" else f"-{k}{v}" for k, v in sorted(spec.overrides.items()))
        folder = root / f"{spec.name}{key}"
        if not folder.is_dir():
            from gsff_plugin.adapters.synthetic_io import write_scene

            from gsff_plugin.synthetic import make_scene

            write_scene(make_scene(spec.preset, seed=spec.seed, **spec.overrides), folder)
        return [read_scene(folder)]
    root = work / "scenes" / source_digest(real_scenes)
    if spec.kind == "lund_door":
        folders = [root / f"lund_door-fold{fold}" for fold in spec.folds]
        return [read_scene(f) if f.is_dir() else prepare_lund_door(f, fold, data / "real" / "lund_door")
                for f, fold in zip(folders, spec.folds, strict=True)]
    if spec.kind == "snowmiku":
        folder = root / f"snowmiku-every{spec.map_every}-{extractor}"
        return [read_scene(folder) if folder.is_dir() else prepare_snowmiku(folder, data / "real" / "snowmiku",
                                                                            extractor=extractor,
                                                                            map_every=spec.map_every)]
    if spec.kind == "snowmiku_colmap":
        folder = root / f"snowmiku_colmap-every{spec.map_every}"
        return [read_scene(folder) if folder.is_dir() else prepare_snowmiku_colmap(
            folder, data / "real" / "snowmiku_colmap", map_every=spec.map_every)]
    raise ValueError(f"unknown scene kind {spec.kind!r}")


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


class SharedDetections:
    """While active (``with``), ``extractor.detect`` is memoised by image content, across every ``with`` block of
    this object (one object per scene: the rows share the query keypoints); ``seconds`` keeps each first call's
    time."""

    def __init__(self, extractor) -> None:
        self.extractor = extractor
        self.cache: dict = {}
        self.seconds: dict = {}
        self.last_key = None

    def __enter__(self) -> SharedDetections:
        original = self.extractor.detect

        def detect(image, num_keypoints=2048, with_dense=False):
            digest = hashlib.sha1(image.detach().cpu().contiguous().numpy().tobytes()).hexdigest()
            key = (digest, tuple(image.shape), int(num_keypoints), bool(with_dense))
            if key not in self.cache:
                start = time.perf_counter()
                self.cache[key] = original(image, num_keypoints=num_keypoints, with_dense=with_dense)
                self.seconds[key] = time.perf_counter() - start
            self.last_key = key
            return self.cache[key]

        self.extractor.detect = detect
        return self

    def __exit__(self, *exc) -> None:
        del self.extractor.detect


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
    kinds = {name: kind for scene in scenes for name, kind in query_kinds(scene).items()}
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
        "recall_5cm5deg_by_kind": recall_by_kind(errors, kinds),
        "build_stats": stages,
    }


def query_kinds(scene: SceneFiles) -> dict[str, str]:
    """A synthetic scene's query name -> "between" | "away" | "close" (empty for real scenes)."""
    info = scene.root / "synthetic.json"
    return json.loads(info.read_text(encoding="utf-8"))["queries"] if info.is_file() else {}


def recall_by_kind(errors: PoseErrors, kinds: dict[str, str]) -> dict[str, float]:
    """``eval.metrics.recall`` at 5cm/5deg of each kind's queries."""
    by_kind = {}
    for kind in sorted(set(kinds.values())):
        mask = np.array([kinds.get(name) == kind for name in errors.names])
        subset = dataclasses.replace(errors, names=[n for n, m in zip(errors.names, mask, strict=True) if m],
                                     t_err=errors.t_err[mask], r_err=errors.r_err[mask],
                                     localized=errors.localized[mask])
        by_kind[kind] = recall(subset, [FIVE_CM_FIVE_DEG])[FIVE_CM_FIVE_DEG.key]
    return by_kind


HEADER = ("| method | median cm / deg | 1cm/1deg | 5cm/5deg | 25cm/2deg | points | MB | mapping s | ms/query "
          "| many-to-one | inliers |\n|---|---|---|---|---|---|---|---|---|---|---|")


def table_row(label: str, entry: dict) -> str:
    median = f"{entry['median_t_cm']:.2f} / {entry['median_r_deg']:.3f}"
    recalls = " | ".join(f"{100 * entry['recall'][key]:.1f}" for key in RECALLS)
    return (f"| {label} | {median} | {recalls} | {entry['map_points']:.0f} | {entry['map_mb']:.2f} | "
            f"{entry['mapping_s']:.1f} | {entry['ms_per_query']:.0f} | {entry['many_to_one']:.0f} | "
            f"{entry['inliers']:.0f} |")


def scene_section(name: str, scenes: list[SceneFiles], entries: list[dict]) -> str:
    first = scenes[0]
    info = json.loads((first.root / ("scene.json" if (first.root / "scene.json").is_file() else "synthetic.json"))
                      .read_text(encoding="utf-8"))
    train = len(info["train"])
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
    scenes = prepare(scene_spec, work, args.features, args.data)
    shared = SharedDetections(get_extractor(args.features, args.device, args.precision))
    done: dict[tuple, dict] = {}
    rows = []
    for series, row, values in sweep_configs():
        config = row_config(row, args.features, **{"register.sample_at": args.sample_at,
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
    plot_capacity([(row, e) for series, row, _, e in rows if series == "capacity"], Path(args.out).with_suffix(".png"))
    lines += ["", f"Plot: {Path(args.out).with_suffix('.png').name} (median error against map size)."]
    return "\n".join(lines)


def plot_capacity(points: list[tuple[str, dict]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axes = plt.subplots(1, 2, figsize=(9, 3.6))
    for row in ("split", "plug"):
        entries = sorted((e for r, e in points if r == row), key=lambda e: e["map_mb"])
        sizes = [e["map_mb"] for e in entries]
        axes[0].plot(sizes, [e["median_t_cm"] for e in entries], "o-", label=LABELS[row])
        axes[1].plot(sizes, [e["median_r_deg"] for e in entries], "o-", label=LABELS[row])
    for axis, unit in zip(axes, ("median translation error (cm)", "median rotation error (deg)"), strict=True):
        axis.set_xlabel("map size (MB)")
        axis.set_ylabel(unit)
        axis.grid(alpha=0.3)
    axes[0].legend()
    figure.tight_layout()
    figure.savefig(path, dpi=120)
    plt.close(figure)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="the quick suite (same as --suite quick)")
    parser.add_argument("--suite", choices=sorted(SUITES), default="full")
    parser.add_argument("--sweep", action="store_true", help="the capacity / tau / beta sweep instead of the suite")
    parser.add_argument("--work", type=Path, default=DEFAULT_WORK, help="scene cache and map folders")
    parser.add_argument("--data", type=Path, default=Path(os.environ.get("GSFF_DATA", "../shared/data")),
                        help="the shared data folder, real scenes in its real/ (default: $GSFF_DATA, else "
                             "../shared/data from the current folder, the project root)")
    parser.add_argument("--out", default=None, help="markdown output (default: <work>/accuracy[-quick|-sweep].md)")
    parser.add_argument("--features", default="aliked-t16", help="one extractor for every row and query")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--rows", nargs="+", default=list(ROWS), choices=ROWS)
    parser.add_argument("--scenes", nargs="+", default=None, help="only these scene names of the suite")
    parser.add_argument("--sample-at", choices=["argmax", "centre", "auto"], default="argmax",
                        help="where registration samples the features (argmax: the paper's)")
    parser.add_argument("--localizer", choices=["sparse", "default", "fast"], default="sparse",
                        help="localizer preset (sparse: STDLoc's, no refinement)")
    parser.add_argument("--precision", choices=PRECISIONS, default="auto",
                        help="extractor arithmetic of every map and query (auto: bfloat16 DISK on AMX CPUs, the "
                             "project's default; tables before December 2026 are float32)")
    args = parser.parse_args()
    logger.setLevel(logging.WARNING)
    suite = "quick" if args.quick else args.suite
    args.out = args.out or str(args.work / f"accuracy-{suite}{'-sweep' if args.sweep else ''}.md")
    localizer = LocalizerConfig.preset(args.localizer, precision=args.precision)
    start = time.perf_counter()
    load = os.getloadavg()[0]
    specs = [s for s in SUITES[suite] if args.scenes is None or s.name in args.scenes]
    header = [f"## accuracy benchmark ({suite}{', sweep' if args.sweep else ''})", "",
              f"Features {args.features} at 640 px for every row and query, sampled at {args.sample_at}; localizer "
              f"{args.localizer} {localizer}; precision {args.precision}; device "
              f"{args.device}; load average at start {load:.1f}.", ""]
    if args.sweep:
        body = run_sweep(next(s for s in specs if s.kind == "synthetic"), args, args.work, localizer)
        results = {}
    else:
        results, sections = {}, []
        for spec in specs:
            scenes = prepare(spec, args.work, args.features, args.data)
            shared = SharedDetections(get_extractor(args.features, args.device, args.precision))
            results[spec.name] = []
            for row in args.rows:
                split = [e for e in results[spec.name] if e["row"] == "split"]
                overrides = {"register.sample_at": args.sample_at, "register.precision": args.precision}
                if row == "nn-upsampling" and split:  # equal map size: 4 points per chosen parent
                    overrides["select.anchors"] = max(1, round(split[0]["map_points"] / 4))
                config = None if row == "sfm" else row_config(row, args.features, **overrides)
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
