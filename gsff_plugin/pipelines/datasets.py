"""The per-scene runner of the dataset pipelines (``cambridge``, ``sevenscenes``), after hloc's pipelines/Cambridge
and 7Scenes.

A dataset module prepares each scene (:class:`PreparedScene`, with ``adapters.scene_prep``): a COLMAP model of the
training images whose cameras match the size of the image files, an hloc query list with intrinsics, and the
queries' ground-truth poses (``{name: (4,4) cam_from_world}``). :func:`run_scenes` then builds a map per scene (or
reuses it), localizes its queries and scores them (``metrics``); :func:`write_benchmark` writes the paper's table
(``eval.report.benchmark_tables``) as markdown and JSON.

Outputs under ``outputs/``: per scene ``<scene>/model_train/`` (the prepared model), ``<scene>/`` + ``QUERY_LIST``,
``<scene>/map/`` (reused when present unless ``run.overwrite``), ``<scene>/results.txt`` (hloc results, with the
localizer's ``_stats.jsonl`` / ``_summary.json``); for the dataset ``benchmark.md``, ``benchmark.json`` and
``benchmark_errors.csv``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable, Mapping
from pathlib import Path

import numpy as np

from gsff_plugin import logger
from gsff_plugin.adapters.atomic import atomic_write_text
from gsff_plugin.adapters.map_io import read_map
from gsff_plugin.adapters.outputs import check_output_files, check_outputs_apart
from gsff_plugin.config import BuildConfig, LocalizerConfig, RunSettings
from gsff_plugin.errors import InputFileError
from gsff_plugin.eval import metrics, report
from gsff_plugin.executors import LocalExecutor
from gsff_plugin.pipelines.build import build_map
from gsff_plugin.pipelines.localize import localize
from gsff_plugin.pipelines.ray_backend import make_executor

MODEL_DIR = "model_train"
QUERY_LIST = "query_list_with_intrinsics.txt"
MAP_DIR = "map"
RESULTS_FILE = "results.txt"
REPORT_STEM = "benchmark"
REPORT_SUFFIXES = (".md", ".json", "_errors.csv")


@dataclasses.dataclass
class PreparedScene:
    """One scene ready to run: ``model_dir`` (COLMAP model of the training images, cameras at the image files'
    size), ``queries_path`` (hloc query list with intrinsics), ``gt`` (``{name: (4,4) cam_from_world}`` of the
    queries), ``images_dir`` (image names are relative to it), ``num_train`` (registered training images) and
    ``sources`` (what the training poses, the query intrinsics and the ground truth were made from, in words)."""

    scene: str
    images_dir: Path
    model_dir: Path
    queries_path: Path
    gt: dict[str, np.ndarray]
    num_train: int
    sources: dict[str, str] = dataclasses.field(default_factory=dict)


def scenes_to_run(dataset_root: str | Path, scenes: Iterable[str] | None, known: Iterable[str]) -> list[str]:
    """``scenes`` if given, else the ``known`` scenes (in that order) with a folder under ``dataset_root``."""
    found = list(scenes) if scenes else [scene for scene in known if (Path(dataset_root) / scene).is_dir()]
    if not found:
        raise InputFileError(f"{dataset_root}: none of the scenes {', '.join(known)} is here; give the dataset root")
    return found


def check_outputs_folder(outputs: str | Path, inputs: Iterable[tuple[str, str | Path | None]]) -> None:
    """Before any work: ``outputs`` is none of the input folders (``(setting, path)`` pairs, None skipped: the
    scenes' folders, the ground truth's), does not hold or lie inside one, and the dataset reports under it can be
    written (``adapters.outputs``)."""
    outputs = Path(outputs)
    check_outputs_apart([("--outputs", outputs)], inputs, folders=True)
    check_output_files([("--outputs", outputs / f"{REPORT_STEM}{suffix}") for suffix in REPORT_SUFFIXES], inputs)


def scene_gaussians(gaussians: str | Path | Mapping[str, str | Path], scene: str, num_scenes: int) -> Path:
    """The 3DGS file of ``scene``: ``gaussians[scene]`` for a mapping, else a path where ``{scene}`` is replaced
    by the scene name (a path without it serves a single scene only)."""
    if isinstance(gaussians, Mapping):
        if scene not in gaussians:
            raise InputFileError(f"no 3DGS file given for scene {scene!r} (have {sorted(gaussians)})")
        path = Path(gaussians[scene])
    else:
        text = str(gaussians)
        if "{scene}" not in text and num_scenes > 1:
            raise InputFileError(
                f"--gaussians {text}: one file for {num_scenes} scenes; write the path with {{scene}} where the "
                "scene name goes, e.g. outputs/3dgs/{scene}/point_cloud.ply"
            )
        path = Path(text.replace("{scene}", scene))
    if not path.exists():
        raise InputFileError(f"{path}: no such 3DGS file (scene {scene}); train the 3DGS first or fix the path")
    return path


def scenes_gaussians(gaussians: str | Path | Mapping[str, str | Path], scenes: list[str]) -> dict[str, Path]:
    """``{scene: 3DGS file}`` of every scene (:func:`scene_gaussians`), each checked to exist."""
    return {scene: scene_gaussians(gaussians, scene, len(scenes)) for scene in scenes}


def map_of_scene(prepared: PreparedScene, gaussians_path: Path, map_dir: Path, config: BuildConfig,
                 run: RunSettings):
    """The scene's GSFFMap: the one in ``map_dir`` unless ``run.overwrite`` or there is none, else built there."""
    if map_dir.exists() and not run.overwrite:
        logger.info("%s: reusing the map %s (pass --overwrite to rebuild it)", prepared.scene, map_dir)
        return read_map(map_dir, with_tracks=False)
    return build_map(prepared.model_dir, prepared.images_dir, gaussians_path, map_dir, config=config, run=run)


def evaluate_scene(
    prepared: PreparedScene,
    gaussians_path: Path,
    out_dir: Path,
    config: BuildConfig,
    localizer: LocalizerConfig,
    run: RunSettings,
) -> tuple[dict, metrics.PoseErrors]:
    """Build (or reuse, :func:`map_of_scene`) the map of one scene in ``out_dir``, localize its queries and score
    them against ``prepared.gt``; ``run`` runs both in this process (its Ray settings are not used).

    Returns the scene's record (``metrics.summarize`` fields plus ``map_mb``, ``mapping_seconds`` from the map's
    build statistics, ``timings`` per stage, ``num_points``, ``num_train``, ``sources``, ``paths``) and its errors.
    """
    out_dir = Path(out_dir)
    map_dir, results_path = out_dir / MAP_DIR, out_dir / RESULTS_FILE
    gsff_map = map_of_scene(prepared, gaussians_path, map_dir, config, run)
    results = localize(map_dir, prepared.queries_path, prepared.images_dir, results_path, config=localizer, run=run)
    estimates = {result.name: result.cam_from_world for result in results if result.success}
    errors = metrics.compute_errors(prepared.gt, estimates, label=prepared.scene)
    record = metrics.summarize(errors)
    record.update(
        map_mb=gsff_map.size_mb(),
        mapping_seconds=float(gsff_map.stats["total_seconds"]),
        timings=dict(gsff_map.stats.get("timings", {})),
        num_points=len(gsff_map),
        num_train=prepared.num_train,
        sources=dict(prepared.sources),
        paths={"model": str(prepared.model_dir), "queries": str(prepared.queries_path), "map": str(map_dir),
               "results": str(results_path), "gaussians": str(gaussians_path)},
    )
    logger.info("%s: median %.1f cm / %.2f deg, %d / %d localized, map %.2f MB, mapping %.1f s", prepared.scene,
                record["median_t_cm"], record["median_r_deg"], record["num_localized"], record["num_queries"],
                record["map_mb"], record["mapping_seconds"])
    return record, errors


@dataclasses.dataclass(frozen=True)
class SceneJob:
    """What every scene of :func:`run_scenes` shares (a task's job on an executor)."""

    gaussians: Mapping[str, Path]
    outputs: Path
    config: BuildConfig
    localizer: LocalizerConfig
    run: RunSettings


def _evaluate(job: SceneJob, scene: PreparedScene) -> tuple[dict, metrics.PoseErrors]:
    """:func:`evaluate_scene` of one scene of :func:`run_scenes` (a task of an executor)."""
    return evaluate_scene(scene, job.gaussians[scene.scene], job.outputs / scene.scene, job.config, job.localizer,
                          job.run)


def run_scenes(
    prepared: list[PreparedScene],
    gaussians: Mapping[str, Path],
    outputs: str | Path,
    config: BuildConfig,
    localizer: LocalizerConfig,
    run: RunSettings,
) -> tuple[dict[str, dict], dict[str, metrics.PoseErrors]]:
    """Build, localize and score every prepared scene (:func:`evaluate_scene`) under ``outputs/<scene>``, with the
    3DGS file ``gaussians[scene]``; returns the records and the errors by scene. ``run.workers`` /
    ``run.ray_address``: the scenes run as Ray tasks, one per GPU or CPU (``ray_backend.make_executor``), each
    scene's build and localization in its task's process; the outputs are the single-process run's."""
    executor = make_executor(run) or LocalExecutor()
    job = SceneJob(dict(gaussians), Path(outputs), config, localizer,
                   dataclasses.replace(run, workers=None, ray_address=None))
    records, errors = {}, {}
    for scene, (record, scene_errors) in zip(prepared, executor.map(_evaluate, prepared, job), strict=True):
        records[scene.scene], errors[scene.scene] = record, scene_errors
    return records, errors


def write_benchmark(dataset: str, records: dict[str, dict], errors: dict[str, metrics.PoseErrors],
                    outputs: str | Path, config: BuildConfig, localizer: LocalizerConfig) -> dict:
    """Write ``benchmark.md`` (``report.benchmark_tables``, also printed), ``benchmark.json`` and
    ``benchmark_errors.csv`` under ``outputs``.

    Returns the JSON report: ``dataset``, ``method``, ``label`` (``report.method_label``), ``build`` and
    ``localizer`` (the settings), ``scenes`` (records by scene) and ``average`` (``metrics.average`` plus mean
    ``map_mb`` and ``mapping_seconds``).
    """
    outputs = Path(outputs)
    average = metrics.average(records)
    average.update(
        map_mb=float(np.mean([record["map_mb"] for record in records.values()])),
        mapping_seconds=float(np.mean([record["mapping_seconds"] for record in records.values()])),
    )
    label = report.method_label(config)
    result = {
        "dataset": dataset,
        "method": config.method,
        "label": label,
        "build": config.to_dict(),
        "localizer": dataclasses.asdict(localizer),
        "scenes": records,
        "average": average,
    }
    tables = report.benchmark_tables(dataset, label, records, average)
    markdown, json_path, csv_path = (outputs / f"{REPORT_STEM}{suffix}" for suffix in REPORT_SUFFIXES)
    atomic_write_text(markdown, tables)
    report.write_json(result, json_path)
    report.write_csv(errors, csv_path)
    print(tables)
    logger.info("wrote %s, %s and %s", markdown, json_path, csv_path)
    return result
