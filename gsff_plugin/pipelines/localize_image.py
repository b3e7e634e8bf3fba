"""The method on one query image, with the map already loaded: keypoints, direct 2D-3D matching, pycolmap
absolute pose, then ``refine_iterations`` rounds of dense refinement (the map points are looked for in the
query's dense descriptor map around their projections under the pose, and the pose is estimated again from those
correspondences; ``gsff_plugin.query.refine``, needs an extractor with dense descriptors, DISK), then the
confidence gate (``gsff_plugin.query.gate``).

``query_image`` turns what a caller holds (a path, an HWC uint8 RGB array, a CHW float tensor) into the tensor
the method works on; ``localize_image`` is the method. The batch over a query list is ``pipelines.localize``.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pycolmap
import torch

from ..adapters.hloc_io import invalid_intrinsics
from ..adapters.images import read_image, to_tensor
from ..adapters.inverted_index import match_map
from ..adapters.pose import estimate_pose
from ..config import LocalizerConfig
from ..devices import resolve_device
from ..errors import GSFFError, InputFileError, UnsupportedCameraError
from ..features import get_extractor
from ..gsff_map import GSFFMap
from ..query.gate import LOW_CONFIDENCE, doubts, pose_change
from ..query.match import many_to_one_count
from ..query.refine import refine_correspondences
from ..query.result import LocalizationResult
from ..views import working_size

REFERENCE_EDGE = 640
"""Longest image edge (px) at which ``ransac_max_error`` is given; it is scaled with the working resolution."""
MIN_MATCHES = 4
"""Fewest matches PnP is tried with (fewer: reason "too few matches")."""
REFINE_MIN_TRIALS = 100
"""RANSAC trials of a refinement round: its correspondences are mostly inliers, so few trials reach the confidence."""
REFINE_MIN_INLIERS = 50
"""A refinement round whose pose has fewer inliers is dropped (the pose before it is kept)."""
ACCEPTED = "an image path, an (H, W, 3) uint8 RGB numpy array or a (3, H, W) float torch tensor in [0, 1]"
"""What ``query_image`` accepts, as its errors say it."""


def query_image(image: str | Path | np.ndarray | torch.Tensor) -> torch.Tensor:
    """(3,H,W) float RGB in [0, 1] of a query image given as a path (str or Path: the file as stored, no resize),
    an (H,W,3) uint8 RGB array or a (3,H,W) floating tensor in [0, 1] (returned as it is). Anything else, and a
    file ``adapters.images.read_rgb`` refuses (missing, not a regular file, empty, truncated, over the pixel
    limit), is an InputFileError naming what was given."""
    if isinstance(image, str | Path):
        return read_image(image)  # a missing, special, empty, truncated or oversized file: adapters.images.read_rgb
    if isinstance(image, np.ndarray):
        if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
            raise InputFileError(f"query image: a numpy array of shape {image.shape} and dtype {image.dtype}; "
                                 f"give {ACCEPTED}")
        return to_tensor(image)
    if isinstance(image, torch.Tensor):
        if image.ndim != 3 or image.shape[0] != 3 or not image.is_floating_point():
            raise InputFileError(f"query image: a tensor of shape {tuple(image.shape)} and dtype {image.dtype}; "
                                 f"give {ACCEPTED}")
        if not bool(((image >= 0) & (image <= 1)).all()):
            raise InputFileError(f"query image: a float tensor with values outside [0, 1] (or NaN); give {ACCEPTED} "
                                 "(divide 8-bit values by 255)")
        return image
    raise InputFileError(f"query image: a {type(image).__module__}.{type(image).__qualname__}; give {ACCEPTED}")


def localize_image(
    gsff_map: GSFFMap,
    image: str | Path | np.ndarray | torch.Tensor,
    camera: pycolmap.Camera,
    config: LocalizerConfig | None = None,
    name: str = "",
    device: str | torch.device = "auto",
) -> LocalizationResult:
    """Localize one query ``image`` (any input of ``query_image``) taken by ``camera``, a pycolmap.Camera of the
    image as given (its width and height; else a GSFFError), against ``gsff_map``.

    The image is resized to the map's working resolution and the camera rescaled to match; keypoints come from
    the map's extractor; each keypoint is matched to its nearest map descriptor by cosine; the pose comes from
    pycolmap's RANSAC + refinement with COLMAP-convention points, then the dense refinement. Returns the pose
    (world-to-camera) with its numbers, or ``success=False`` with the reason: too few matches, no pose, or
    ``gate.LOW_CONFIDENCE`` (the pose the gate did not pass is dropped, its numbers kept). A camera with a focal
    length <= 0 or non-finite parameters raises ``UnsupportedCameraError``; ``device``: auto | cpu | cuda[:N].
    The same inputs and ``config.seed`` give the same pose.
    """
    config = config or LocalizerConfig()
    device = resolve_device(str(device))
    problem = invalid_intrinsics(camera)
    if problem:
        raise UnsupportedCameraError(f"query {name or 'image'}: {problem}")
    image = query_image(image)
    extractor = get_extractor(gsff_map.extractor, device, config.precision, config.feature_backend)
    image, camera = _resize_to_map(image, camera, gsff_map.max_size)

    start = time.perf_counter()
    keypoints = extractor.detect(image.to(device), num_keypoints=config.num_keypoints,
                                 with_dense=config.refine_iterations > 0)
    extract_ms = 1e3 * (time.perf_counter() - start)

    start = time.perf_counter()
    map_descriptors = gsff_map.descriptors_on(device)
    matches = match_map(keypoints.descriptors, gsff_map, config.matcher, config.nprobe, config.match_threshold,
                        config.mutual, device)
    match_ms = 1e3 * (time.perf_counter() - start)
    result = LocalizationResult(
        name=name, success=False, cam_from_world=None, num_keypoints=len(keypoints.points),
        num_matches=len(matches.query_idx), num_many_to_one=many_to_one_count(matches.map_idx),
        extract_ms=extract_ms, match_ms=match_ms, precision=extractor.precision, feature_backend=extractor.backend,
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
        refine_pose(result, gsff_map, keypoints.dense, map_descriptors.descriptors, camera, config)
        result.refine_ms = 1e3 * (time.perf_counter() - start)
        inliers = points3d[estimate.inlier_mask]
        result.refine_rotation_deg, result.refine_shift = pose_change(first, result.cam_from_world, inliers)
    if config.confidence_gate:
        result.doubts = doubts(result, config, refined)
        if result.doubts:
            result.success, result.cam_from_world, result.reason = False, None, LOW_CONFIDENCE
    return result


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


def _at_working_size(pixels_at_reference: float, camera: pycolmap.Camera) -> float:
    """A pixel threshold given at a ``REFERENCE_EDGE`` longest edge, at ``camera``'s (working) size."""
    return pixels_at_reference * max(camera.width, camera.height) / REFERENCE_EDGE


def refine_pose(result: LocalizationResult, gsff_map: GSFFMap, dense: torch.Tensor, map_descriptors: torch.Tensor,
           camera: pycolmap.Camera, config: LocalizerConfig) -> None:
    """``config.refine_iterations`` rounds of dense refinement of ``result``'s pose, in place: ``dense`` (H,W,D)
    the query's dense descriptors at ``camera``'s (working) size, ``map_descriptors`` (M,D) the map's on the same
    device. A round with fewer than ``REFINE_MIN_INLIERS`` correspondences or inliers stops, keeping the pose
    before it; each kept round sets ``num_refined`` and ``num_refined_inliers``."""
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
