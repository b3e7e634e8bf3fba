"""Steps shared by the dataset pipelines (``cambridge``, ``sevenscenes``), after hloc's pipelines/Cambridge and 7Scenes.

A dataset module prepares each scene (:class:`PreparedScene`): a COLMAP model of the training images whose cameras
match the size of the image files, an hloc query list with intrinsics, and the queries' ground-truth poses
(``{name: (4,4) cam_from_world}``). :func:`run_scenes` then builds a map per scene, localizes its queries, scores them
(``metrics``) and writes the paper's table (``report``) as markdown and JSON.

Outputs under ``outputs/``: per scene ``<scene>/model_train/`` (the prepared model), ``<scene>/`` + ``QUERY_LIST``,
``<scene>/map/`` (reused when present unless ``overwrite``), ``<scene>/results.txt`` (hloc results, with the
localizer's ``_stats.jsonl`` / ``_summary.json``); for the dataset ``benchmark.md``, ``benchmark.json`` and
``benchmark_errors.csv``.

Build and localization go through :func:`run_build` and :func:`run_localize` (one place to swap them).
"""

from __future__ import annotations

import dataclasses
import json
import time
from collections.abc import Iterable, Mapping
from pathlib import Path

import numpy as np
import pycolmap

from gsff_plugin import logger
from gsff_plugin.adapters.atomic import atomic_folder, atomic_write_text
from gsff_plugin.adapters.colmap import read_reconstruction
from gsff_plugin.adapters.images import image_size
from gsff_plugin.adapters.map_io import read_map
from gsff_plugin.adapters.outputs import check_outputs
from gsff_plugin.errors import InputFileError, InvalidConfigError, NameMismatchError, UnsupportedCameraError
from gsff_plugin.eval import metrics, report
from gsff_plugin.executors import LocalExecutor
from gsff_plugin.pipelines.build import build_map
from gsff_plugin.pipelines.localize import localize
from gsff_plugin.pipelines.mapreduce import make_executor

MODEL_DIR = "model_train"
QUERY_LIST = "query_list_with_intrinsics.txt"
MAP_DIR = "map"
RESULTS_FILE = "results.txt"
REPORT_STEM = "benchmark"
REPORT_SUFFIXES = (".md", ".json", "_errors.csv")
METHOD_LABELS = {"split": "SplitGS-Loc", "plug": "PlugGS-Loc"}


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


def scaled_camera(camera: pycolmap.Camera, width: int, height: int, where: str = "") -> pycolmap.Camera:
    """A copy of ``camera`` for its images resized to ``width`` x ``height``: focal lengths and principal point
    scaled (COLMAP pixel convention, corner at 0), distortion unchanged. The aspect ratio must be kept (within one
    pixel), as hloc's Cambridge pipeline requires."""
    if abs(height - camera.height * width / camera.width) > 1.0:
        raise UnsupportedCameraError(
            f"{where}: the image is {width}x{height} but its camera is {camera.width}x{camera.height} (another "
            "aspect ratio); give the images the camera model was made for"
        )
    scaled = pycolmap.Camera(camera.todict())
    if (width, height) != (camera.width, camera.height):
        scaled.rescale(width, height)
    return scaled


def missing_images(images_dir: Path, names: Iterable[str]) -> list[str]:
    """The names with no file under ``images_dir``."""
    return [name for name in names if not (images_dir / name).is_file()]


def require_images(images_dir: Path, names: list[str], what: str) -> None:
    """InputFileError listing the ``what`` images missing from ``images_dir``."""
    missing = missing_images(images_dir, names)
    if missing:
        raise InputFileError(
            f"{images_dir}: {len(missing)} of {len(names)} {what} images are missing, e.g. {missing[:5]}; "
            "give the scene folder of the dataset in its original layout"
        )


def write_training_model(
    source_dir: str | Path, images_dir: str | Path, out_dir: str | Path, keep: Iterable[str] | None = None
) -> int:
    """Write the registered images of the COLMAP model ``source_dir`` named in ``keep`` (all if None) to
    ``out_dir``, cameras rescaled to the size of their image files (:func:`scaled_camera`). The other images are
    de-registered as COLMAP does (their observations leave the tracks; points left with fewer than two go), so
    they are not written. ``out_dir`` is replaced atomically. Returns the number of images written."""

    reconstruction = read_reconstruction(source_dir)
    registered = {image.name: image for image in reconstruction.images.values() if image.has_pose}
    names = sorted(registered) if keep is None else sorted(set(keep))
    unknown = [name for name in names if name not in registered]
    if unknown:
        raise NameMismatchError(
            f"{source_dir}: {len(unknown)} training images are not registered in this COLMAP model, e.g. "
            f"{unknown[:5]}; give the model of this scene's training images"
        )
    kept = set(names)
    for name, image in registered.items():
        if name not in kept:
            reconstruction.deregister_frame(image.frame_id)
    images_dir = Path(images_dir)
    require_images(images_dir, names, "training")
    sizes: dict[int, tuple[tuple[int, int], str]] = {}
    for name in names:
        camera_id, size = registered[name].camera_id, image_size(images_dir / name)
        first = sizes.setdefault(camera_id, (size, name))
        if first[0] != size:
            raise InputFileError(
                f"{images_dir}: {name} is {size[0]}x{size[1]} but {first[1]}, of the same camera {camera_id}, is "
                f"{first[0][0]}x{first[0][1]}; images of one camera must have one size"
            )
    for camera_id, ((width, height), name) in sizes.items():
        camera = reconstruction.cameras[camera_id]
        scaled = scaled_camera(camera, width, height, where=str(images_dir / name))
        camera.width, camera.height, camera.params = scaled.width, scaled.height, scaled.params
    write_reconstruction(reconstruction, out_dir)
    return len(names)


def write_reconstruction(reconstruction: pycolmap.Reconstruction, out_dir: str | Path) -> None:
    """Write a COLMAP model (binary) to ``out_dir``, replacing it atomically."""
    with atomic_folder(out_dir, overwrite=True) as tmp:
        reconstruction.write(str(tmp))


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


def run_build(colmap_dir, images_dir, gaussians_path, out_dir, method="split", device="auto", overwrite=False,
              **config_overrides):
    """``build.build_map``: builds and writes the map, returns the GSFFMap (the tests replace it)."""

    return build_map(colmap_dir, images_dir, gaussians_path, out_dir, preset=method, device=device,
                     overwrite=overwrite, **config_overrides)


def run_localize(map_dir, queries_path, images_dir, out_results_path, config=None, device="auto"):
    """``localize.localize``: writes hloc results, returns LocalizationResults (the tests replace it)."""

    return localize(map_dir, queries_path, images_dir, out_results_path, config=config, device=device)


def _map(prepared: PreparedScene, gaussians_path: Path, map_dir: Path, method: str, device: str, overwrite: bool,
         build_overrides: Mapping):
    if map_dir.exists() and not overwrite:
        logger.info("%s: reusing the map %s (pass overwrite to rebuild it)", prepared.scene, map_dir)
        return read_map(map_dir, with_tracks=False)
    return run_build(prepared.model_dir, prepared.images_dir, gaussians_path, map_dir, method=method, device=device,
                     overwrite=overwrite, **build_overrides)


def evaluate_scene(
    prepared: PreparedScene,
    gaussians_path: Path,
    out_dir: Path,
    method: str = "split",
    device: str = "auto",
    overwrite: bool = False,
    localizer_config=None,
    build_overrides: Mapping | None = None,
) -> tuple[dict, metrics.PoseErrors]:
    """Build (or reuse) the map of one scene, localize its queries and score them against ``prepared.gt``.

    Returns the scene's record (``metrics.summarize`` fields plus ``map_mb``, ``mapping_seconds`` from the map's
    build statistics, ``timings`` per stage, ``num_points``, ``num_train``, ``sources``, ``paths``) and its errors.
    """
    out_dir = Path(out_dir)
    map_dir, results_path = out_dir / MAP_DIR, out_dir / RESULTS_FILE
    gsff_map = _map(prepared, gaussians_path, map_dir, method, device, overwrite, build_overrides or {})
    results = run_localize(map_dir, prepared.queries_path, prepared.images_dir, results_path,
                           config=localizer_config, device=device)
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


def method_label(method: str) -> str:
    """The paper's name of a build preset: ``split`` -> SplitGS-Loc, ``plug-fast`` -> PlugGS-Loc (plug-fast)."""
    base = method.split("-")[0]
    label = METHOD_LABELS.get(base, method)
    return label if method == base or base not in METHOD_LABELS else f"{label} ({method})"


def format_duration(seconds: float) -> str:
    """``"42 s"`` below two minutes, ``"6.5 min"`` below two hours, else ``"15.0 h"``."""
    if seconds < 120:
        return f"{seconds:.0f} s"
    if seconds < 7200:
        return f"{seconds / 60:.1f} min"
    return f"{seconds / 3600:.1f} h"


def _row(cells: Iterable[str]) -> str:
    return "| " + " | ".join(cells) + " |"


def benchmark_tables(title: str, label: str, scenes: Mapping[str, Mapping], average: Mapping) -> str:
    """Markdown: the paper's table row (mapping time and size as means per scene, median cm/deg per scene, average),
    ``report.scenes_table`` (counts, medians, recall), then per scene the map and what its inputs came from."""
    header = ["", "Mapping time", "Size (MB)", *scenes, "Average (cm/°)"]
    paper = [
        _row(header),
        "|" + "---|" * len(header),
        _row([label, format_duration(average["mapping_seconds"]), f"{average['map_mb']:.1f}",
              *(report.format_median(record) for record in scenes.values()), report.format_median(average)]),
    ]
    details = [
        _row(["scene", "training views", "map points", "size (MB)", "mapping (s)", "training poses",
              "query intrinsics", "ground truth"]),
        "|" + "---|" * 8,
        *(
            _row([scene, str(record["num_train"]), str(record["num_points"]), f"{record['map_mb']:.2f}",
                  f"{record['mapping_seconds']:.1f}", record["sources"].get("training_poses", ""),
                  record["sources"].get("query_intrinsics", ""), record["sources"].get("ground_truth", "")])
            for scene, record in scenes.items()
        ),
    ]
    note = (
        "Mapping time: the map build alone, mean per scene (the paper adds the RGB 3DGS training, about 6 min). "
        "Size: what localization loads (xyz float64 + float16 descriptors), mean per scene. Medians in cm/°; a query "
        "not localized counts as infinitely wrong."
    )
    return "\n".join([f"## {title}: {label}", "", *paper, "", note, "", report.scenes_table(scenes, average), "",
                      *details]) + "\n"


def run_scenes(
    dataset: str,
    prepared: list[PreparedScene],
    gaussians: str | Path | Mapping[str, str | Path],
    outputs: str | Path,
    method: str = "split",
    device: str = "auto",
    overwrite: bool = False,
    localizer_config=None,
    workers: int | None = None,
    ray_address: str | None = None,
    **build_overrides,
) -> dict:
    """Run every prepared scene (:func:`evaluate_scene`) and write ``benchmark.md``, ``benchmark.json`` and
    ``benchmark_errors.csv`` under ``outputs``; prints the tables. Every 3DGS path is checked before any build.
    ``workers`` / ``ray_address``: the scenes run as Ray tasks, one per GPU or CPU (``mapreduce.make_executor``),
    each scene's build and localization in its task's process; the outputs are the single-process run's.

    Returns the JSON report: ``dataset``, ``method``, ``label``, ``build_overrides``, ``localizer``, ``scenes``
    (records by scene) and ``average`` (``metrics.average`` plus mean ``map_mb`` and ``mapping_seconds``).
    """
    outputs = Path(outputs)
    paths = {scene.scene: scene_gaussians(gaussians, scene.scene, len(prepared)) for scene in prepared}
    records, errors = {}, {}
    start = time.perf_counter()
    settings = dict(paths=paths, outputs=outputs, method=method, device=device, overwrite=overwrite,
                    localizer_config=localizer_config, build_overrides=build_overrides)
    executor = make_executor(workers, ray_address) or LocalExecutor()
    for scene, (record, scene_errors) in zip(prepared, executor.map(_evaluate, prepared, settings), strict=True):
        records[scene.scene], errors[scene.scene] = record, scene_errors
    average = metrics.average(records)
    average.update(
        map_mb=float(np.mean([record["map_mb"] for record in records.values()])),
        mapping_seconds=float(np.mean([record["mapping_seconds"] for record in records.values()])),
    )
    label = method_label(method)
    localizer = None if localizer_config is None else dataclasses.asdict(localizer_config)
    result = {
        "dataset": dataset,
        "method": method,
        "label": label,
        "build_overrides": dict(build_overrides),
        "localizer": localizer,
        "scenes": records,
        "average": average,
        "wall_seconds": time.perf_counter() - start,
    }
    tables = benchmark_tables(dataset, label, records, average)
    markdown, json_path, csv_path = (outputs / f"{REPORT_STEM}{suffix}" for suffix in REPORT_SUFFIXES)
    atomic_write_text(markdown, tables)
    report.write_json(result, json_path)
    report.write_csv(errors, csv_path)
    print(tables)
    logger.info("wrote %s, %s and %s", markdown, json_path, csv_path)
    return result


def check_outputs_folder(outputs: str | Path, inputs: Mapping[str, str | Path | None]) -> None:
    """Before any work: ``outputs`` is none of the input folders (``{setting: path}``, None skipped), whose files
    the per-scene outputs would replace, and the dataset reports under it can be written."""
    outputs = Path(outputs)
    given = [(what, Path(path)) for what, path in inputs.items() if path is not None]
    for what, path in given:
        if path.exists() and outputs.resolve() == path.resolve():
            raise InvalidConfigError(f"outputs {outputs} is the input {what} {path}; give the outputs a folder of "
                                     "their own")
    check_outputs([("outputs", outputs / f"{REPORT_STEM}{suffix}") for suffix in REPORT_SUFFIXES], given)


def _evaluate(settings: dict, scene: PreparedScene) -> tuple[dict, metrics.PoseErrors]:
    """:func:`evaluate_scene` of one scene of :func:`run_scenes` (a task of an executor)."""
    return evaluate_scene(
        scene, settings["paths"][scene.scene], settings["outputs"] / scene.scene, method=settings["method"],
        device=settings["device"], overwrite=settings["overwrite"], localizer_config=settings["localizer_config"],
        build_overrides=settings["build_overrides"],
    )


def parse_override(text: str) -> tuple[str, object]:
    """``"select.anchors=4096"`` -> ("select.anchors", 4096): a build knob by its dotted name
    (``config.BuildConfig``), the value as JSON (numbers, true/false) or else as a string."""
    key, sep, value = text.partition("=")
    if not sep or not key.strip():
        raise ValueError(f"{text!r}: write a build setting as KEY=VALUE, e.g. select.anchors=4096")
    try:
        return key.strip(), json.loads(value)
    except json.JSONDecodeError:
        return key.strip(), value
