"""The classic structure-from-motion map (the paper's "HLoc / Active Search" row) as a ``GSFFMap``.

Keypoints of every training view from the same extractor as the queries (``Extractor.detect``); image pairs
chosen from the poses (``pose_pairs``); per pair, mutual nearest neighbours by cosine kept when they fit the
epipolar geometry of the known poses (Sampson distance); tracks triangulated at the known poses by COLMAP's
point triangulator (``triangulation.triangulate_known_poses``); one descriptor per track, the mean of its
keypoints' descriptors re-normalised. The same localizer then matches queries to it.

Views are undistorted pinhole views at the working resolution; pixel coordinates are COLMAP's.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass

import numpy as np
import torch

from .. import logger
from ..adapters.triangulation import Tracks, triangulate_known_poses
from ..errors import InvalidConfigError
from ..features import Extractor, Keypoints
from ..gsff_map import GSFFMap, Observations
from ..progress import progress
from ..query.match import match_descriptors
from ..settings import check_integers
from ..views import View


@dataclass(frozen=True)
class SfMConfig:
    """Settings of the SfM map.

    ``num_keypoints`` per training view (hloc maps with 4096); ``pairs_per_view``: nearest views by camera
    centre among those whose optical axes differ by less than ``max_pair_angle_deg``; ``min_score``: cosine
    a mutual match must exceed; ``max_epipolar_error``: Sampson distance in px; ``min_angle_deg``,
    ``max_reprojection_error`` (px), ``ignore_two_view_tracks``: COLMAP's triangulation settings.
    """

    num_keypoints: int = 4096
    pairs_per_view: int = 10
    max_pair_angle_deg: float = 60.0
    min_score: float = 0.0
    max_epipolar_error: float = 4.0
    min_angle_deg: float = 1.5
    max_reprojection_error: float = 4.0
    ignore_two_view_tracks: bool = True

    def __post_init__(self) -> None:
        check_integers(self, {"num_keypoints": 1, "pairs_per_view": 1})
        if not 0.0 < self.max_pair_angle_deg <= 180.0:
            raise InvalidConfigError(f"SfMConfig.max_pair_angle_deg = {self.max_pair_angle_deg} must be in (0, 180]")
        for name in ("max_epipolar_error", "max_reprojection_error"):
            if getattr(self, name) <= 0:
                raise InvalidConfigError(f"SfMConfig.{name} = {getattr(self, name)} px must be positive")


def pose_pairs(views: Sequence[View], per_view: int, max_angle_deg: float) -> np.ndarray:
    """(P,2) int64 unique view pairs ``i < j``: each view with its ``per_view`` nearest views by camera centre
    among those whose optical axes differ by less than ``max_angle_deg``."""
    if len(views) < 2:
        return np.empty((0, 2), dtype=np.int64)
    centres = np.stack([view.camera_center for view in views])
    axes = np.stack([np.asarray(view.cam_from_world)[2, :3] for view in views])  # optical axis in the world
    distances = np.linalg.norm(centres[:, None] - centres[None], axis=2)
    cosines = np.clip(axes @ axes.T, -1.0, 1.0)
    usable = np.degrees(np.arccos(cosines)) < max_angle_deg
    np.fill_diagonal(usable, False)
    distances = np.where(usable, distances, np.inf)
    order = np.argsort(distances, axis=1, kind="stable")[:, :per_view]
    rows = np.repeat(np.arange(len(views)), order.shape[1])
    cols = order.reshape(-1)
    keep = np.isfinite(distances[rows, cols])
    pairs = np.sort(np.stack([rows[keep], cols[keep]], axis=1), axis=1)
    return np.unique(pairs, axis=0).reshape(-1, 2).astype(np.int64)


def fundamental_matrix(view_a: View, view_b: View) -> np.ndarray:
    """(3,3) F with ``x_b^T F x_a = 0`` for homogeneous COLMAP pixels of the same world point."""
    pose_a, pose_b = np.asarray(view_a.cam_from_world), np.asarray(view_b.cam_from_world)
    rotation = pose_b[:3, :3] @ pose_a[:3, :3].T
    translation = pose_b[:3, 3] - rotation @ pose_a[:3, 3]
    tx, ty, tz = translation
    skew = np.array([[0, -tz, ty], [tz, 0, -tx], [-ty, tx, 0]])
    return np.linalg.inv(np.asarray(view_b.K)).T @ skew @ rotation @ np.linalg.inv(np.asarray(view_a.K))


def sampson_distances(points_a: np.ndarray, points_b: np.ndarray, fundamental: np.ndarray) -> np.ndarray:
    """(K,) Sampson distances in px of corresponding COLMAP pixels ``points_a/b (K,2)`` under F."""
    a = np.concatenate([points_a, np.ones((len(points_a), 1))], axis=1)
    b = np.concatenate([points_b, np.ones((len(points_b), 1))], axis=1)
    fa, ftb = a @ fundamental.T, b @ fundamental
    numerator = np.einsum("ki,ki->k", b, fa)
    denominator = fa[:, 0] ** 2 + fa[:, 1] ** 2 + ftb[:, 0] ** 2 + ftb[:, 1] ** 2
    return np.abs(numerator) / np.sqrt(np.maximum(denominator, 1e-300))


def verified_matches(
    keypoints_a: Keypoints, keypoints_b: Keypoints, view_a: View, view_b: View, config: SfMConfig
) -> np.ndarray:
    """(K,2) int64 keypoint index pairs: mutual nearest neighbours by cosine that fit the known epipolar
    geometry within ``config.max_epipolar_error`` px."""
    matches = match_descriptors(
        keypoints_a.descriptors, keypoints_b.descriptors, threshold=config.min_score, mutual=True
    )
    index_a, index_b = matches.query_idx.cpu().numpy(), matches.map_idx.cpu().numpy()
    distances = sampson_distances(
        keypoints_a.points.cpu().double().numpy()[index_a],
        keypoints_b.points.cpu().double().numpy()[index_b],
        fundamental_matrix(view_a, view_b),
    )
    keep = distances < config.max_epipolar_error
    return np.stack([index_a[keep], index_b[keep]], axis=1).astype(np.int64)


def track_descriptors(tracks: Tracks, descriptors: Sequence[torch.Tensor]) -> torch.Tensor:
    """(T,D) float32: per track the mean of its keypoints' descriptors, L2-normalised.

    ``descriptors[i] (N_i,D)`` are view i's keypoint descriptors (indexed by ``tracks.keypoint_ids``).
    """
    dim = int(descriptors[0].shape[1]) if len(descriptors) else 0
    sums = torch.zeros(len(tracks), dim, dtype=torch.float32)
    rows = torch.from_numpy(np.repeat(np.arange(len(tracks)), tracks.lengths))
    view_ids = torch.from_numpy(tracks.view_ids)
    keypoint_ids = torch.from_numpy(tracks.keypoint_ids)
    for view_id in torch.unique(view_ids).tolist():
        entries = view_ids == view_id
        sums.index_add_(0, rows[entries], descriptors[view_id].cpu().float()[keypoint_ids[entries]])
    return torch.nn.functional.normalize(sums, dim=1)


def build_sfm_map(
    views: Sequence[View],
    load_image: Callable[[View], torch.Tensor],
    extractor: Extractor,
    max_size: int,
    config: SfMConfig | None = None,
) -> GSFFMap:
    """The SfM map of ``views`` (working-resolution pinhole views; ``load_image(view)`` gives its (3,H,W) image
    in [0, 1]) with ``extractor``'s keypoints. ``stats`` holds counts and the seconds of each stage."""
    config = config or SfMConfig()
    views = list(views)
    timings: dict[str, float] = {}
    clock = time.perf_counter()
    keypoints: list[Keypoints] = []
    colours: list[torch.Tensor] = []
    for view in progress(views, desc="SfM keypoints", unit="view"):
        image = load_image(view)
        found = extractor.detect(image, num_keypoints=config.num_keypoints)
        keypoints.append(Keypoints(found.points.cpu(), found.descriptors.cpu(), found.scores.cpu()))
        pixels = found.points.cpu().floor().long()
        colours.append(image.cpu()[:, pixels[:, 1].clamp(0, view.height - 1), pixels[:, 0].clamp(0, view.width - 1)].T)
    timings["keypoints"] = time.perf_counter() - clock

    clock = time.perf_counter()
    pairs = pose_pairs(views, config.pairs_per_view, config.max_pair_angle_deg)
    matches = {
        (int(i), int(j)): verified_matches(keypoints[i], keypoints[j], views[i], views[j], config)
        for i, j in progress(pairs, desc="SfM matching", unit="pair")
    }
    timings["matching"] = time.perf_counter() - clock

    clock = time.perf_counter()
    tracks = triangulate_known_poses(
        views, [k.points.double().numpy() for k in keypoints], matches, config.min_angle_deg,
        config.max_reprojection_error, config.ignore_two_view_tracks,
    )
    timings["triangulation"] = time.perf_counter() - clock
    if len(tracks) == 0:
        raise InvalidConfigError(
            f"the SfM map has no points: {sum(len(m) for m in matches.values())} verified matches over "
            f"{len(pairs)} pairs triangulated to nothing; check the poses or raise pairs_per_view"
        )

    clock = time.perf_counter()
    descriptors = track_descriptors(tracks, [k.descriptors for k in keypoints])
    points_xy = np.concatenate([k.points.double().numpy() for k in keypoints])
    starts = np.concatenate([[0], np.cumsum([len(k) for k in keypoints])])
    flat = starts[tracks.view_ids] + tracks.keypoint_ids
    rgb_all = torch.cat(colours)[torch.from_numpy(flat)]
    rows = torch.from_numpy(np.repeat(np.arange(len(tracks)), tracks.lengths))
    rgb = torch.zeros(len(tracks), 3).index_add_(0, rows, rgb_all) / torch.from_numpy(tracks.lengths)[:, None]
    timings["descriptors"] = time.perf_counter() - clock
    num_matches = sum(len(m) for m in matches.values())
    logger.info(
        "SfM map: %d points from %d verified matches over %d pairs (mean track length %.2f)",
        len(tracks), num_matches, len(pairs), float(tracks.lengths.mean()),
    )
    return GSFFMap(
        xyz=tracks.xyz,
        descriptors=descriptors,
        extractor=extractor.name,
        max_size=max_size,
        rgb=(rgb * 255).round().clamp(0, 255).to(torch.uint8),
        views=views,
        observations=Observations(
            tracks.offsets, tracks.view_ids, points_xy[flat], np.ones(len(flat), dtype=np.float32)
        ),
        config={"method": "sfm", "extractor": extractor.name, "max_size": max_size, **asdict(config)},
        stats={
            "counts": {
                "keypoints": int(sum(len(k) for k in keypoints)), "pairs": len(pairs),
                "verified_matches": num_matches, "points": len(tracks),
            },
            "mean_track_length": float(tracks.lengths.mean()),
            "mean_reprojection_error_px": float(tracks.errors.mean()),
            "timings": timings,
        },
    )
