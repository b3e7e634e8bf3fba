"""Localization of query images against a GSFF map: keypoints, direct 2D-3D matching, pycolmap absolute pose,
then (``refine_iterations``) dense refinement: the map points are looked for in the query's dense descriptor map
around their projections under the pose, and the pose is estimated again from those correspondences
(``gsff_plugin.refinement``; needs an extractor with dense descriptors, DISK).

``localize_image`` handles one query with the map already loaded (for applications); ``localize`` runs a batch
from an hloc query list and writes hloc results, per-query JSON-lines statistics and a summary. A query that
fails (unreadable image, too few matches, PnP failure) is recorded with its reason and left out of the results;
the batch goes on.
"""

from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from . import logger
from .devices import resolve_device
from .errors import GSFFError, InvalidConfigError, MapFormatError
from .features import get_extractor
from .gsff_map import GSFFMap
from .matching import many_to_one_count, match_descriptors
from .progress import progress
from .views import working_size

REFERENCE_EDGE = 640
"""Longest image edge (px) at which ``ransac_max_error`` is given; it is scaled with the working resolution."""

MIN_MATCHES = 4
REFINE_MIN_TRIALS = 100
"""RANSAC trials of a refinement round: its correspondences are mostly inliers, so few trials reach the confidence."""
REFINE_MIN_INLIERS = 50
"""A refinement round whose pose has fewer inliers is dropped (the pose before it is kept)."""


@dataclass(frozen=True)
class LocalizerConfig:
    """Query-side settings: STDLoc's for matching and the first pose (see REFERENCE.md), then the refinement.

    ``ransac_max_error`` and ``refine_max_error`` are in px at a 640 px longest edge (scaled with the working
    resolution). ``refine_iterations`` rounds of dense refinement (0: none), each searching a window of radius
    ``refine_radius`` px around the projections and keeping points whose best cosine is > ``refine_min_score``.
    """

    num_keypoints: int = 2048
    match_threshold: float = 0.0
    mutual: bool = False
    ransac_max_error: float = 12.0
    min_trials: int = 1000
    max_trials: int = 100000
    confidence: float = 0.99999
    seed: int = 0
    refine_iterations: int = 2
    refine_radius: int = 2
    refine_min_score: float = 0.75
    refine_max_error: float = 2.0

    def __post_init__(self) -> None:
        for name, low in (("num_keypoints", 1), ("min_trials", 1), ("refine_iterations", 0), ("refine_radius", 1)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < low:
                raise InvalidConfigError(f"{name} = {value!r} must be an integer >= {low}")
        if self.max_trials < self.min_trials:
            raise InvalidConfigError(f"max_trials = {self.max_trials} is below min_trials = {self.min_trials}")
        for name in ("ransac_max_error", "refine_max_error"):
            if not getattr(self, name) > 0:
                raise InvalidConfigError(f"{name} = {getattr(self, name)!r} must be > 0 pixels")
        if not 0 < self.confidence < 1:
            raise InvalidConfigError(f"confidence = {self.confidence!r} must be in (0, 1)")

    @staticmethod
    def preset(name: str, **overrides) -> LocalizerConfig:
        """``default`` (STDLoc's accurate setting, then 2 rounds of dense refinement), ``sparse`` (the same without
        refinement: STDLoc's sparse stage alone) or ``fast`` (threshold 0.5, 100..1000 RANSAC trials, no
        refinement)."""
        presets = {
            "default": LocalizerConfig(),
            "sparse": LocalizerConfig(refine_iterations=0),
            "fast": LocalizerConfig(match_threshold=0.5, min_trials=100, max_trials=1000, refine_iterations=0),
        }
        if name not in presets:
            raise ValueError(f"unknown localizer preset {name!r}; choose one of {sorted(presets)}")
        return dataclasses.replace(presets[name], **{k: v for k, v in overrides.items() if v is not None})


@dataclass
class LocalizationResult:
    """One query's outcome. ``cam_from_world`` (4x4 world-to-camera) is None when ``success`` is False."""

    name: str
    success: bool
    cam_from_world: np.ndarray | None
    num_keypoints: int = 0
    num_matches: int = 0
    num_many_to_one: int = 0
    num_inliers: int = 0
    num_refined: int = 0
    num_refined_inliers: int = 0
    reason: str = ""
    extract_ms: float = 0.0
    match_ms: float = 0.0
    pnp_ms: float = 0.0
    refine_ms: float = 0.0

    def stats(self) -> dict:
        """The JSON-lines record (everything but the pose)."""
        record = dataclasses.asdict(self)
        record.pop("cam_from_world")
        return record


def _resize_to_map(image: torch.Tensor, camera, max_size: int):
    """Resize a (3,H,W) image to the map's working resolution and return it with a rescaled copy of ``camera``."""
    import pycolmap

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
    camera,
    config: LocalizerConfig | None = None,
    name: str = "",
    device: str | torch.device = "cpu",
) -> LocalizationResult:
    """Localize one query image (3,H,W float [0,1], RGB) taken by ``camera`` (a pycolmap.Camera of that image).

    The image is resized to the map's working resolution and the camera rescaled to match; keypoints come from
    the map's extractor; each keypoint is matched to its nearest map descriptor by cosine; the pose comes from
    pycolmap's RANSAC + refinement with COLMAP-convention points.
    """
    from .adapters.pose import estimate_pose

    config = config or LocalizerConfig()
    extractor = get_extractor(gsff_map.extractor, device)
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
        extract_ms=extract_ms, match_ms=match_ms,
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
    if config.refine_iterations > 0 and keypoints.dense is not None:
        start = time.perf_counter()
        _refine(result, gsff_map, keypoints.dense, map_descriptors.descriptors, camera, config)
        result.refine_ms = 1e3 * (time.perf_counter() - start)
    return result


def _at_working_size(pixels_at_reference: float, camera) -> float:
    """A pixel threshold given at a ``REFERENCE_EDGE`` longest edge, at ``camera``'s (working) size."""
    return pixels_at_reference * max(camera.width, camera.height) / REFERENCE_EDGE


def _refine(result: LocalizationResult, gsff_map: GSFFMap, dense: torch.Tensor, map_descriptors: torch.Tensor,
            camera, config: LocalizerConfig) -> None:
    """Rounds of dense refinement of ``result``'s pose, in place; a round that fails keeps the pose before it."""
    from .adapters.pose import estimate_pose
    from .refinement import refine_correspondences

    for _ in range(config.refine_iterations):
        refined = refine_correspondences(
            dense, gsff_map.xyz, map_descriptors, camera, result.cam_from_world,
            radius=config.refine_radius, min_score=config.refine_min_score,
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


class QueryLocalizer:
    """A loaded map and the query images' folder: localizes queries one at a time (``localize`` runs one, or one
    per Ray actor with ``--workers``). A query that fails is returned with its reason, never raised."""

    def __init__(self, map_dir: str | Path, images_dir: str | Path, config: LocalizerConfig | None = None,
                 device: str = "auto") -> None:
        self.config = config or LocalizerConfig()
        self.device = resolve_device(device)
        self.map = GSFFMap.load(map_dir, with_tracks=False)
        if len(self.map) == 0:
            raise MapFormatError(f"{map_dir}: the map holds no points; rebuild it (gsff build)")
        self.images_dir = Path(images_dir)

    def localize(self, name: str, camera) -> LocalizationResult:
        """The query ``images_dir / name`` taken by ``camera`` (a pycolmap.Camera of the stored image)."""
        from .adapters.images import read_image

        try:
            image = read_image(self.images_dir / name)
        except GSFFError as error:
            return LocalizationResult(name=name, success=False, cam_from_world=None, reason=str(error))
        try:
            result = localize_image(self.map, image, camera, self.config, name=name, device=self.device)
        except GSFFError as error:
            result = LocalizationResult(name=name, success=False, cam_from_world=None, reason=str(error))
        if not result.success:
            logger.warning("query %s not localized: %s", name, result.reason)
        return result


def localize(
    map_dir: str | Path,
    queries: str | Path,
    images_dir: str | Path,
    out: str | Path,
    config: LocalizerConfig | None = None,
    device: str = "auto",
    workers: int | None = None,
    ray_address: str | None = None,
) -> list[LocalizationResult]:
    """Localize every query of an hloc query list and write ``out`` (hloc results), ``out`` with the suffix
    ``_stats.jsonl`` (one JSON record per query) and ``_summary.json``. Returns the per-query results.

    ``workers`` (a local Ray) or ``ray_address`` (a running cluster): the queries go to Ray actors that each
    load the map once (``executors.make_executor``); results and statistics keep the query list's order."""
    from .adapters.atomic import atomic_write_text
    from .adapters.hloc_io import read_query_list, write_results
    from .executors import make_executor

    config = config or LocalizerConfig()
    localizer = QueryLocalizer(map_dir, images_dir, config, device)
    executor = make_executor(workers, ray_address)
    if config.refine_iterations > 0 and not get_extractor(localizer.map.extractor,
                                                          localizer.device).has_dense_descriptors:
        logger.info("the map's extractor %s gives no dense descriptors: poses are not refined", localizer.map.extractor)
    query_list = read_query_list(queries)
    if executor is None:
        results = [localizer.localize(name, camera)
                   for name, camera in progress(query_list, desc="localize", unit="query")]
    else:  # the actors' log lines stay on their machines: the failures are reported here
        results = executor.localize(map_dir, images_dir, query_list, config, device)
        for result in results:
            if not result.success:
                logger.warning("query %s not localized: %s", result.name, result.reason)

    out = Path(out)
    write_results(out, {r.name: r.cam_from_world for r in results if r.success})
    stats_path, summary_path = stats_paths(out)
    atomic_write_text(stats_path, "".join(json.dumps(r.stats()) + "\n" for r in results))
    summary = summarize(results, config)
    atomic_write_text(summary_path, json.dumps(summary, indent=2) + "\n")
    logger.info(
        "localized %d / %d queries; mean %.0f matches, %.0f inliers (%.0f after refinement); %.0f ms extract, "
        "%.1f ms match, %.1f ms PnP, %.1f ms refinement",
        summary["num_localized"], summary["num_queries"], summary["mean_matches"], summary["mean_inliers"],
        summary["mean_refined_inliers"], summary["mean_extract_ms"], summary["mean_match_ms"], summary["mean_pnp_ms"],
        summary["mean_refine_ms"],
    )
    return results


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

