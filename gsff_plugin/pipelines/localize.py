"""Localization of query images against a GSFF map: keypoints, direct 2D-3D matching, pycolmap absolute pose,
then (``refine_iterations``) dense refinement: the map points are looked for in the query's dense descriptor map
around their projections under the pose, and the pose is estimated again from those correspondences
(``gsff_plugin.query.refine``; needs an extractor with dense descriptors, DISK).

``localize_image`` handles one query with the map already loaded (for applications); ``localize`` runs a batch
from an hloc query list and writes hloc results, per-query JSON-lines statistics and a summary. A query that
fails (unreadable image, too few matches, PnP failure) is recorded with its reason and left out of the results;
the batch goes on.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pycolmap
import torch

from .. import logger
from ..adapters.atomic import atomic_write_text
from ..adapters.hloc_io import invalid_intrinsics, read_query_list, result_line
from ..adapters.images import read_image
from ..adapters.line_log import LineLog
from ..adapters.map_io import read_map
from ..adapters.outputs import check_output_files
from ..adapters.pose import estimate_pose
from ..config import LocalizerConfig, RunSettings
from ..devices import resolve_device
from ..errors import (
    GSFFError,
    InputFileError,
    MapFormatError,
    UnsupportedCameraError,
)
from ..features import get_extractor
from ..gsff_map import GSFFMap
from ..progress import progress
from ..query.match import many_to_one_count, match_descriptors
from ..query.refine import refine_correspondences
from ..views import working_size
from .mapreduce import make_executor

REFERENCE_EDGE = 640
"""Longest image edge (px) at which ``ransac_max_error`` is given; it is scaled with the working resolution."""

MIN_MATCHES = 4
LOW_CONFIDENCE = "low_confidence"
"""The failure reason of a pose the confidence gate does not pass (its failed tests are in ``doubts``)."""
REFINE_MIN_TRIALS = 100
"""RANSAC trials of a refinement round: its correspondences are mostly inliers, so few trials reach the confidence."""
REFINE_MIN_INLIERS = 50
"""A refinement round whose pose has fewer inliers is dropped (the pose before it is kept)."""


@dataclass
class LocalizationResult:
    """One query's outcome. ``cam_from_world`` (4x4 world-to-camera) is None when ``success`` is False.

    ``inlier_ratio`` = first-pose inliers / matches; ``refine_rotation_deg`` and ``refine_shift`` (camera-centre
    move per median inlier depth) compare the refined pose with the first one (0 without refinement);
    ``doubts`` lists the gate's failed tests (reason ``low_confidence``); ``precision`` the extractor arithmetic
    that ran (``LocalizerConfig.precision`` resolved: "float32" or "bfloat16").
    """

    name: str
    success: bool
    cam_from_world: np.ndarray | None
    num_keypoints: int = 0
    num_matches: int = 0
    num_many_to_one: int = 0
    num_inliers: int = 0
    num_refined: int = 0
    num_refined_inliers: int = 0
    inlier_ratio: float = 0.0
    refine_rotation_deg: float = 0.0
    refine_shift: float = 0.0
    reason: str = ""
    doubts: list[str] = dataclasses.field(default_factory=list)
    extract_ms: float = 0.0
    match_ms: float = 0.0
    pnp_ms: float = 0.0
    refine_ms: float = 0.0
    precision: str = ""

    def stats(self) -> dict:
        """The JSON-lines record (everything but the pose)."""
        record = dataclasses.asdict(self)
        record.pop("cam_from_world")
        return record


def _resize_to_map(image: torch.Tensor, camera: pycolmap.Camera, max_size: int) -> tuple[torch.Tensor, pycolmap.Camera]:
    """Resize a (3,H,W) image to the map's working resolution and return it with a rescaled copy of ``camera``."""
    height, width = image.shape[1:]
    if (camera.width, camera.height) != (width, height):
        raise GSFFError(
            f"the query camera is {camera.width}x{camera.height} but its image is {width}x{height}: "
            "give the intrinsics of the image as stored"
        )
    target = working_size(width, height, max_size)
    camera = pycolmap.Camera(camera.todict())
    if target != (width, height):
        image = torch.nn.functional.interpolate(image[None], size=(target[1], target[0]), mode="area")[0]
        camera.rescale(target[0], target[1])
    return image, camera


def localize_image(
    gsff_map: GSFFMap,
    image: torch.Tensor,
    camera: pycolmap.Camera,
    config: LocalizerConfig | None = None,
    name: str = "",
    device: str | torch.device = "cpu",
) -> LocalizationResult:
    """Localize one query image (3,H,W float [0,1], RGB) taken by ``camera`` (a pycolmap.Camera of that image).

    The image is resized to the map's working resolution and the camera rescaled to match; keypoints come from
    the map's extractor; each keypoint is matched to its nearest map descriptor by cosine; the pose comes from
    pycolmap's RANSAC + refinement with COLMAP-convention points, then the dense refinement. A pose below the
    confidence gate comes back with ``success=False``, reason ``low_confidence`` and its numbers. A camera with
    a focal length <= 0 or non-finite parameters raises ``UnsupportedCameraError``.
    """
    config = config or LocalizerConfig()
    problem = invalid_intrinsics(camera)
    if problem:
        raise UnsupportedCameraError(f"query {name or 'image'}: {problem}")
    extractor = get_extractor(gsff_map.extractor, device, config.precision)
    image, camera = _resize_to_map(image, camera, gsff_map.max_size)

    start = time.perf_counter()
    keypoints = extractor.detect(image.to(device), num_keypoints=config.num_keypoints,
                                 with_dense=config.refine_iterations > 0)
    extract_ms = 1e3 * (time.perf_counter() - start)

    start = time.perf_counter()
    map_descriptors = gsff_map.descriptors_on(device)
    matches = match_descriptors(keypoints.descriptors, map_descriptors, threshold=config.match_threshold,
                                mutual=config.mutual)
    match_ms = 1e3 * (time.perf_counter() - start)
    result = LocalizationResult(
        name=name, success=False, cam_from_world=None, num_keypoints=len(keypoints.points),
        num_matches=len(matches.query_idx), num_many_to_one=many_to_one_count(matches.map_idx),
        extract_ms=extract_ms, match_ms=match_ms, precision=extractor.precision,
    )
    if result.num_matches < MIN_MATCHES:
        result.reason = f"too few matches ({result.num_matches} < {MIN_MATCHES})"
        return result

    start = time.perf_counter()
    points2d = keypoints.points[matches.query_idx.cpu()].double().cpu().numpy()
    points3d = gsff_map.xyz[matches.map_idx.cpu().numpy()]
    estimate = estimate_pose(
        points2d, points3d, camera,
        max_error=_at_working_size(config.ransac_max_error, camera), min_trials=config.min_trials,
        max_trials=config.max_trials, confidence=config.confidence, seed=config.seed,
    )
    result.pnp_ms = 1e3 * (time.perf_counter() - start)
    if estimate is None:
        result.reason = "absolute pose estimation failed"
        return result
    result.success = True
    result.cam_from_world = estimate.cam_from_world
    result.num_inliers = int(estimate.num_inliers)
    result.inlier_ratio = result.num_inliers / result.num_matches
    refined = config.refine_iterations > 0 and keypoints.dense is not None
    if refined:
        start = time.perf_counter()
        first = result.cam_from_world
        _refine(result, gsff_map, keypoints.dense, map_descriptors.descriptors, camera, config)
        result.refine_ms = 1e3 * (time.perf_counter() - start)
        inliers = points3d[estimate.inlier_mask]
        result.refine_rotation_deg, result.refine_shift = pose_change(first, result.cam_from_world, inliers)
    if config.confidence_gate:
        result.doubts = doubts(result, config, refined)
        if result.doubts:
            result.success, result.cam_from_world, result.reason = False, None, LOW_CONFIDENCE
    return result


def pose_change(first: np.ndarray, second: np.ndarray, points3d: np.ndarray) -> tuple[float, float]:
    """``(degrees, shift)`` from world-to-camera pose ``first`` to ``second``: the angle of the relative rotation
    and the distance between the camera centres per median depth of ``points3d (n, 3)`` under ``first``."""
    relative = second[:3, :3] @ first[:3, :3].T
    degrees = math.degrees(math.acos(float(np.clip((np.trace(relative) - 1) / 2, -1.0, 1.0))))
    centres = [-pose[:3, :3].T @ pose[:3, 3] for pose in (first, second)]
    depth = float(np.median(points3d @ first[2, :3] + first[2, 3])) if len(points3d) else 0.0
    shift = float(np.linalg.norm(centres[1] - centres[0])) / depth if depth > 0 else math.inf
    return degrees, shift


def doubts(result: LocalizationResult, config: LocalizerConfig, refined: bool) -> list[str]:
    """The confidence gate's tests that ``result`` fails (empty: confident); ``refined``: refinement ran."""
    tests = [
        (result.num_inliers >= config.min_inliers, f"inliers {result.num_inliers} < {config.min_inliers}"),
        (result.inlier_ratio >= config.min_inlier_ratio,
         f"inlier ratio {result.inlier_ratio:.3f} < {config.min_inlier_ratio}"),
    ]
    if refined:
        tests += [
            (result.num_refined_inliers >= config.min_refined_inliers,
             f"refined inliers {result.num_refined_inliers} < {config.min_refined_inliers}"),
            (result.refine_rotation_deg <= config.max_refine_rotation_deg,
             f"refinement turned the pose by {result.refine_rotation_deg:.2f} > {config.max_refine_rotation_deg} deg"),
            (result.refine_shift <= config.max_refine_shift,
             f"refinement moved the camera by {result.refine_shift:.3f} > {config.max_refine_shift} of the depth"),
        ]
    return [message for passed, message in tests if not passed]


def _at_working_size(pixels_at_reference: float, camera: pycolmap.Camera) -> float:
    """A pixel threshold given at a ``REFERENCE_EDGE`` longest edge, at ``camera``'s (working) size."""
    return pixels_at_reference * max(camera.width, camera.height) / REFERENCE_EDGE


def _refine(result: LocalizationResult, gsff_map: GSFFMap, dense: torch.Tensor, map_descriptors: torch.Tensor,
            camera: pycolmap.Camera, config: LocalizerConfig) -> None:
    """Rounds of dense refinement of ``result``'s pose, in place; a round that fails keeps the pose before it."""
    for _ in range(config.refine_iterations):
        refined = refine_correspondences(
            dense, gsff_map.xyz, map_descriptors, camera, result.cam_from_world,
            radius=config.refine_radius, min_score=config.refine_min_score, max_points=config.refine_max_points,
        )
        if len(refined) < REFINE_MIN_INLIERS:
            return
        estimate = estimate_pose(
            refined.points2d, gsff_map.xyz[refined.map_idx], camera,
            max_error=_at_working_size(config.refine_max_error, camera),
            min_trials=REFINE_MIN_TRIALS, max_trials=config.max_trials, confidence=config.confidence,
            seed=config.seed,
        )
        if estimate is None or estimate.num_inliers < REFINE_MIN_INLIERS:
            return
        result.cam_from_world = estimate.cam_from_world
        result.num_refined = len(refined)
        result.num_refined_inliers = int(estimate.num_inliers)


def localize(
    map_dir: str | Path,
    queries: str | Path,
    images_dir: str | Path,
    out: str | Path,
    config: LocalizerConfig | None = None,
    run: RunSettings | None = None,
) -> list[LocalizationResult]:
    """Localize every query of an hloc query list and write ``out`` (hloc results), ``out`` with the suffix
    ``_stats.jsonl`` (one JSON record per query) and ``_summary.json``. Returns the per-query results.

    Results and statistics are appended as each query finishes (``adapters.line_log``); a query that fails for
    any reason (its exception included) is a stats line with its reason and a warning, and the batch goes on.
    Ctrl-C stops it with what is written (and the summary so far), then re-raises ``KeyboardInterrupt``. Before
    any work: outputs that are inputs, a wrong images folder and a map the extractor cannot match are errors.
    ``config``: the localizer settings (default ``LocalizerConfig()``); ``run``: the run settings (default
    ``RunSettings()``): ``device``, and ``workers`` (a local Ray) or ``ray_address`` (a running cluster), with
    which the queries go to Ray actors that each load the map once (``mapreduce.make_executor``,
    docs/DISTRIBUTED.md; the lines are written in the query list's order as the results come back); the results
    files are always replaced (never an input), so ``overwrite`` is not used.
    """
    config = config or LocalizerConfig()
    run = run or RunSettings()
    device = resolve_device(run.device)
    out, images_dir = Path(out), Path(images_dir)
    try:
        query_list = read_query_list(queries)
        check_output_files([("--out", path) for path in (out, *stats_paths(out))],
                           [("query list (--queries)", queries), ("map folder (--map)", map_dir),
                            *(("query image (--images)", images_dir / name) for name, _ in query_list)])
        _require_some_images(images_dir, [name for name, _ in query_list])
        gsff_map = read_map(map_dir, with_tracks=False)
        _check_map(gsff_map, Path(map_dir), config, device)
        executor = make_executor(run)
    except KeyboardInterrupt:
        logger.error("interrupted before the first query; nothing was written")
        raise
    results: list[LocalizationResult] = []
    try:
        if executor is None:
            outcomes = (_localize_query(gsff_map, images_dir / name, camera, config, name, device)
                        for name, camera in progress(query_list, desc="localize", unit="query"))
        else:
            outcomes = iter(executor.localize(map_dir, images_dir, query_list, config, device))
        _write_batch(outcomes, out, results)
    except KeyboardInterrupt:
        _write_summary(out, results, config, interrupted=True)
        logger.error("interrupted after %d of %d queries; their results are in %s, their stats in %s",
                     len(results), len(query_list), out, stats_paths(out)[0])
        raise
    summary = _write_summary(out, results, config)
    logger.info(
        "localized %d / %d queries (%d below the confidence gate); mean %.0f matches, %.0f inliers (%.0f after "
        "refinement); %.0f ms extract, %.1f ms match, %.1f ms PnP, %.1f ms refinement",
        summary["num_localized"], summary["num_queries"], summary["num_low_confidence"], summary["mean_matches"],
        summary["mean_inliers"], summary["mean_refined_inliers"], summary["mean_extract_ms"],
        summary["mean_match_ms"], summary["mean_pnp_ms"], summary["mean_refine_ms"],
    )
    return results


def _write_batch(outcomes: Iterator[LocalizationResult], out: Path, results: list[LocalizationResult]) -> None:
    """The loop of ``localize``: each result of ``outcomes`` appended to ``results`` and its lines written at once
    (its pose to ``out`` when it succeeded, its statistics always)."""
    with LineLog(out) as poses, LineLog(stats_paths(out)[0]) as stats:
        for result in outcomes:
            if result.success:
                poses.append(result_line(result.name, result.cam_from_world))
            else:
                details = f" ({'; '.join(result.doubts)})" if result.doubts else ""
                logger.warning("query %s not localized: %s%s", result.name, result.reason, details)
            stats.append(json.dumps(result.stats()))
            results.append(result)


class QueryLocalizer:
    """A loaded map and the query images' folder, localizing queries one at a time (one per Ray actor with
    ``--workers``, ``ray_backend``). A query that fails is returned with its reason, never raised."""

    def __init__(self, map_dir: str | Path, images_dir: str | Path, config: LocalizerConfig | None = None,
                 device: str = "auto") -> None:
        self.config = config or LocalizerConfig()
        self.device = resolve_device(device)
        self.map = read_map(map_dir, with_tracks=False)
        self.images_dir = Path(images_dir)

    def localize(self, name: str, camera: pycolmap.Camera) -> LocalizationResult:
        """The query ``images_dir / name`` taken by ``camera`` (a pycolmap.Camera of the stored image)."""
        return _localize_query(self.map, self.images_dir / name, camera, self.config, name, self.device)


def _localize_query(gsff_map: GSFFMap, path: Path, camera, config: LocalizerConfig, name: str,
                    device: str) -> LocalizationResult:
    """One query of a batch; any exception but KeyboardInterrupt becomes its failure with the reason."""
    try:
        image = read_query_image(path)
        return localize_image(gsff_map, image, camera, config, name=name, device=device)
    except GSFFError as error:
        reason = str(error)
    except Exception as error:  # noqa: BLE001  (one query's bug must not lose the batch)
        logger.debug("query %s", name, exc_info=True)
        reason = f"unexpected {type(error).__name__}: {error}"
    return LocalizationResult(name=name, success=False, cam_from_world=None, reason=reason)


def read_query_image(path: Path) -> torch.Tensor:
    """(3,H,W) float [0,1] of a query image; a missing, empty, truncated file or a folder is an InputFileError
    (``adapters.images.read_rgb`` finds the empty and truncated ones)."""
    if path.is_dir():
        raise InputFileError(f"{path}: a folder, not an image; list image files in the queries")
    if not path.is_file():
        raise InputFileError(f"{path}: cannot read the image (missing); check --images and the query name")
    return read_image(path)


def _require_some_images(images_dir: Path, names: list[str]) -> None:
    """InputFileError when none of the query images exists under ``images_dir`` (a wrong --images)."""
    if not any((images_dir / name).exists() for name in names):
        raise InputFileError(
            f"--images {images_dir}: none of the {len(names)} query images is there (first: "
            f"{images_dir / names[0]}); give the folder the query names are relative to"
        )


def _check_map(gsff_map: GSFFMap, map_dir: Path, config: LocalizerConfig, device: str) -> None:
    """Raise what would fail every query (no points, descriptors of another dimension than the extractor's);
    warn once of a map whose build recorded likely misaligned Gaussians."""
    if len(gsff_map) == 0:
        raise MapFormatError(f"{map_dir}: the map holds no points; rebuild it (gsff build)")
    extractor = get_extractor(gsff_map.extractor, device, config.precision)
    if extractor.dim != gsff_map.descriptor_dim:
        raise MapFormatError(
            f"{map_dir}: the map's descriptors are {gsff_map.descriptor_dim}-D but its extractor "
            f"{gsff_map.extractor} gives {extractor.dim}-D ones; rebuild the map (gsff build --features "
            f"{gsff_map.extractor})"
        )
    alignment = (gsff_map.stats or {}).get("alignment") or {}
    if alignment.get("likely_misaligned"):
        logger.warning(
            "%s was built from Gaussians that look misaligned with the COLMAP cameras (%.1f %% of the Gaussians "
            "in view; build.json stats.alignment): poses may be far off; rebuild it from aligned Gaussians",
            map_dir, 100 * float(alignment.get("visible_share", 0.0)),
        )
    if config.refine_iterations > 0 and not extractor.has_dense_descriptors:
        logger.info("the map's extractor %s gives no dense descriptors: poses are not refined", gsff_map.extractor)


def _write_summary(out: Path, results: list[LocalizationResult], config: LocalizerConfig,
                   interrupted: bool = False) -> dict:

    summary = summarize(results, config)
    if interrupted:
        summary["interrupted"] = True
    atomic_write_text(stats_paths(out)[1], json.dumps(summary, indent=2) + "\n")
    return summary


def stats_paths(results_path: Path) -> tuple[Path, Path]:
    """Paths of the per-query JSON-lines statistics and the summary written beside a results file."""
    return (results_path.with_name(results_path.stem + "_stats.jsonl"),
            results_path.with_name(results_path.stem + "_summary.json"))


def summarize(results: list[LocalizationResult], config: LocalizerConfig) -> dict:
    """Counts and means over the queries (means over all queries, failed ones included, as the paper's Table 4)."""
    def mean(field: str) -> float:
        return float(np.mean([getattr(r, field) for r in results])) if results else 0.0

    return {
        "num_queries": len(results),
        "num_localized": sum(r.success for r in results),
        "num_low_confidence": sum(r.reason == LOW_CONFIDENCE for r in results),
        "failed": {r.name: r.reason for r in results if not r.success},
        "mean_keypoints": mean("num_keypoints"),
        "mean_matches": mean("num_matches"),
        "mean_many_to_one": mean("num_many_to_one"),
        "mean_inliers": mean("num_inliers"),
        "mean_extract_ms": mean("extract_ms"),
        "mean_match_ms": mean("match_ms"),
        "mean_pnp_ms": mean("pnp_ms"),
        "mean_refined": mean("num_refined"),
        "mean_refined_inliers": mean("num_refined_inliers"),
        "mean_refine_ms": mean("refine_ms"),
        "config": dataclasses.asdict(config),
    }

