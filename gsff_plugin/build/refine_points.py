"""Feature-metric refinement of the map's 3D points: a build stage after registration.

A map point starts at its Gaussian's centre, which on a real 3DGS sits off the surface by up to the Gaussian's
extent. For each point, in the ``views`` views of its weight set with the largest weights, the point's
registered descriptor is looked for in a ``(2 radius + 1)^2`` window of the view's dense descriptor map around
the centre's projection (best cosine > ``min_score``, not on the window's border, parabola sub-pixel fit:
``query.refine.window_peaks``). With at least ``min_views`` such observations the point is triangulated with
the views' poses fixed (``triangulation.triangulate``): the least-squares meeting point of the viewing rays,
then Gauss-Newton on the reprojection error; observations with a residual over ``max_residual`` px are dropped
and the rest solved again. The point moves there when at least ``min_views`` observations stay, all under
``max_residual`` px, and the move is at most ``move_scale`` times its Gaussian's largest standard deviation;
otherwise it keeps its centre. A moved point's descriptor is re-registered: the contributions of its searched
views are sampled again at the refined point's projections (registration's softmax coefficients, the other
views' contributions kept), and its tracks become the sub-pixel peaks (kept views) and the refined projections
(its other views).

The windows come from ``window_cache`` (filled during registration's pass, chunked within ``memory_mb``,
further chunks spilled to temporary files up to ``spill_mb``; a plan of more than ``max_passes`` passes over the
views is refused before registration). In the statistics, ``searched_pairs`` counts the
valid pairs (the ones searched), ``found_pairs`` those whose peak was kept, ``window_chunks`` the chunks,
``spilled_mb`` what went to disk, ``passes_over_views`` the extractor's passes (registration's included),
``triangulable_points`` the points with ``min_views`` searched pairs, ``triangulated_points`` those with
``min_views`` found observations, of which ``points_moved`` met all the bounds. Training images that are not
the photos of the model leave few of the triangulable points moved (``images_mismatch``).

Conventions: COLMAP pixels (centre of pixel (x, y) at (x + 0.5, y + 0.5)); world-to-camera poses; undistorted
pinhole views (``views.View``); distances in the units of the map.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
import torch
import torch.nn.functional as F

from ..errors import InvalidConfigError
from ..query.refine import window_peaks
from ..settings import check_integers, check_number
from ..views import View
from .aggregate import WeightSets
from .register import softmax_weights
from .triangulation import project, residuals, triangulate, view_tensors, window_bilinear
from .window_cache import CHUNK_POINTS, WindowCache

MISMATCH_MOVED_SHARE = 0.15
"""``images_mismatch``: the share of the triangulable points moved below which the training images are called
mismatched (right and wrong images measured in docs/RESULTS.md)."""
MISMATCH_MIN_POINTS = 100
"""Triangulable points ``images_mismatch`` needs to judge at all."""


@dataclass(frozen=True)
class RefinePointsSettings:
    """The point refinement's settings (module docstring), its on/off switch ``enabled`` included."""

    enabled: bool | None = field(default=None, metadata={
        "help": "move each map point to where its descriptor is found in its training views (feature-metric "
                "triangulation; needs an extractor with dense descriptors, DISK)", "bool": True,
        "default_text": "on with extractors that have dense descriptors, such as DISK"})
    views: int = field(default=8, metadata={"help": "views searched per point, those of its largest weights"})
    radius: int = field(default=3, metadata={
        "help": "search window half-size around the projection of the point's centre, px"})
    min_score: float = field(default=0.75, metadata={"help": "smallest cosine of a found observation"})
    min_views: int = field(default=3, metadata={
        "help": "observations a point needs to be triangulated (fewer: it keeps its centre)"})
    max_residual: float = field(default=1.0, metadata={
        "help": "largest reprojection error of a kept observation, px"})
    move_scale: float = field(default=3.0, metadata={
        "help": "largest move, in units of the Gaussian's largest standard deviation"})
    memory_mb: int = field(default=2048, metadata={
        "help": "memory budget of the cached descriptor windows, MB (the windows beyond it go to temporary "
                "files, spill_mb)"})
    spill_mb: int = field(default=16384, metadata={
        "help": "most MB of descriptor windows written to temporary files (TMPDIR, deleted after the stage) "
                "instead of more passes of the extractor over the views; 0: never"})
    max_passes: int = field(default=4, metadata={
        "help": "most passes of the extractor over the views (registration's included) that the descriptor "
                "windows may cost when they fit neither in memory_mb nor in temporary files; a plan of more stops "
                "the build before registration"})

    def __post_init__(self) -> None:
        if self.enabled is not None and not isinstance(self.enabled, bool):
            raise InvalidConfigError(f"enabled = {self.enabled!r} must be True, False or None (auto)")
        check_integers(self, {"views": 1, "radius": 1, "min_views": 2, "memory_mb": 1, "spill_mb": 0,
                              "max_passes": 1})
        for name in ("min_score", "max_residual", "move_scale"):
            check_number(self, name, 0.0, math.inf, "a finite number > 0", above_low=True)

    def runs(self, has_dense_descriptors: bool) -> bool:
        """Whether the stage runs with an extractor that has (or has not) dense descriptors: ``enabled``, or
        where it is None (auto) whether it has them."""
        return has_dense_descriptors if self.enabled is None else self.enabled


@dataclass(frozen=True)
class RefinedPoints:
    """The stage's result: ``xyz (M, 3)`` float64, ``descriptor_sums (M, D)`` (re-registered, not normalised),
    ``pixels`` per weight-set entry ``(E, 2)`` float64 COLMAP (the tracks), ``moved (M,) bool`` and ``stats``."""

    xyz: torch.Tensor
    descriptor_sums: torch.Tensor
    pixels: torch.Tensor
    moved: torch.Tensor
    stats: dict


def refine_points(
    weight_sets: WeightSets,
    means: torch.Tensor,
    extents: torch.Tensor,
    descriptor_sums: torch.Tensor,
    pixels: torch.Tensor,
    views: Sequence[View],
    caches: Sequence[WindowCache],
    fill: Callable[[WindowCache, str], None],
    settings: RefinePointsSettings,
) -> RefinedPoints:
    """Refine the points ``means (M, 3)`` (module docstring) from their chunks' ``caches`` (``make_caches``); a
    cache that is not filled yet (nothing written) is filled by ``fill(cache, progress label)``, a pass over its
    views (``WindowCache.fill`` in this process, ``pipelines.mapreduce.WindowFiller`` on an executor).
    ``extents (M,)``: each Gaussian's largest standard deviation;
    ``descriptor_sums (M, D)``: registration's un-normalised sums; ``pixels (E, 2)``: the weight sets' tracks
    (argmax pixel centres)."""
    coefficients = softmax_weights(weight_sets)
    xyz, sums, pixels = means.double().clone(), descriptor_sums.clone(), pixels.double().clone()
    moved = torch.zeros(len(means), dtype=torch.bool, device=means.device)
    record = {"before": [], "after": [], "searched_pairs": 0, "found_pairs": 0, "triangulable_points": 0,
              "triangulated_points": 0}
    cameras = view_tensors(views, xyz.device)
    passes, spilled = 1, sum(cache.size_bytes() for cache in caches if cache.spill is not None)
    spare = None
    for index, cache in enumerate(caches):
        if not cache.filled:
            passes += 1
            fill(cache, f"point refinement pass {passes} (window chunk {index + 1} of {len(caches)})")
        cache.load(spare)
        if cache.windows is not None:
            _refine_chunk(cache, weight_sets, coefficients, extents, settings, cameras, xyz, sums, pixels, moved,
                          record)
        spare = cache.windows if spare is None else spare  # the first chunk's memory, for the spilled ones
        cache.release()
    displacement = (xyz - means.double()).norm(dim=1)[moved].cpu().numpy()
    before, after = (np.concatenate(record[k]) if record[k] else np.zeros(0) for k in ("before", "after"))
    stats = {
        "points": len(means), "points_moved": int(moved.sum()), "window_chunks": len(caches),
        "spilled_mb": round(spilled / 2**20, 1), "passes_over_views": passes,
        "searched_pairs": record["searched_pairs"], "found_pairs": record["found_pairs"],
        "triangulable_points": record["triangulable_points"], "triangulated_points": record["triangulated_points"],
        "displacement_median": float(np.median(displacement)) if len(displacement) else 0.0,
        "displacement_p90": float(np.percentile(displacement, 90)) if len(displacement) else 0.0,
        "residual_px_before_median": float(np.median(before)) if len(before) else 0.0,
        "residual_px_after_median": float(np.median(after)) if len(after) else 0.0,
    }
    return RefinedPoints(xyz, sums, pixels, moved, stats)


def _refine_chunk(cache, weight_sets, coefficients, extents, settings, cameras, xyz, sums, pixels, moved,
                  record) -> None:
    """Search, triangulate, bound, re-register and re-track the points of one filled cache (in place);
    ``cameras``: ``_view_tensors`` of the views."""
    pairs, r = cache.pairs, settings.radius
    side = 2 * r + 1
    device = xyz.device
    rows = pairs.rows
    # 1. the sub-pixel peak of the registered descriptor in each valid window
    descriptors = F.normalize(sums, dim=1)
    found = torch.zeros(len(rows), dtype=torch.bool, device=device)
    peaks = torch.zeros(len(rows), 2, dtype=torch.float64, device=device)
    for start in range(0, len(rows), CHUNK_POINTS):
        part = slice(start, start + CHUNK_POINTS)
        scores = torch.bmm(cache.windows[part].float(), descriptors[rows[part], :, None])[..., 0]
        keep, offsets, _ = window_peaks(scores.view(-1, side, side), settings.min_score)
        found[part] = keep
        peaks[part] = (pairs.corners[part] - r + 0.5).double() + offsets.double()
    record["searched_pairs"] += len(rows)
    record["found_pairs"] += int(found.sum())
    # 2. points with enough observations, padded to (N, V)
    count = torch.zeros(len(xyz), dtype=torch.long, device=device).index_add_(0, rows, found.long())
    valid = torch.zeros(len(xyz), dtype=torch.long, device=device).index_add_(0, rows, torch.ones_like(rows))
    record["triangulable_points"] += int((valid >= settings.min_views).sum())
    candidates = torch.nonzero(count >= settings.min_views)[:, 0]
    record["triangulated_points"] += len(candidates)
    if not len(candidates):
        return
    slot = torch.full((len(xyz),), -1, dtype=torch.long, device=device)
    slot[candidates] = torch.arange(len(candidates), device=device)
    use = found & (slot[rows] >= 0)
    at = (slot[rows[use]], pairs.ranks[use])
    shape = (len(candidates), settings.views)
    observations = torch.zeros(*shape, 2, dtype=torch.float64, device=device)
    mask = torch.zeros(shape, dtype=torch.bool, device=device)
    view_ids = torch.zeros(shape, dtype=torch.long, device=device)
    pair_index = torch.zeros(shape, dtype=torch.long, device=device)
    observations[at], mask[at], view_ids[at] = peaks[use], True, pairs.view_ids[use]
    pair_index[at] = torch.nonzero(use)[:, 0]
    all_K, all_pose = cameras
    K, pose = all_K[view_ids], all_pose[view_ids]
    centres = xyz[candidates]
    # 3. triangulate, drop the outlying observations, solve again from the first solution
    point = triangulate(observations, mask, K, pose)
    inliers = mask & (residuals(point, observations, K, pose) < settings.max_residual)
    enough = inliers.sum(1) >= settings.min_views
    point = torch.where(enough[:, None], triangulate(observations, torch.where(enough[:, None], inliers, mask), K, pose,
                                                     point), point)
    error = residuals(point, observations, K, pose)
    inliers = inliers & (error < settings.max_residual)
    bound = settings.move_scale * extents[candidates].double()
    accept = (
        enough & (inliers.sum(1) >= settings.min_views) & ((point - centres).norm(dim=1) <= bound)
        & torch.isfinite(point).all(1)
    )
    before = residuals(centres, observations, K, pose)
    record["before"].append(before[inliers & accept[:, None]].cpu().numpy())
    record["after"].append(error[inliers & accept[:, None]].cpu().numpy())
    # 4. move, re-register the searched views' contributions, re-track
    targets = candidates[accept]
    new_point = point[accept]
    keep = inliers[accept]
    xyz[targets] = new_point
    moved[targets] = True
    _reregister(cache, cameras, targets, centres[accept], new_point, coefficients, sums)
    _retrack(weight_sets, cache.views, cameras, targets, new_point, pixels)
    chosen = pair_index[accept][keep]
    pixels[pairs.entries[chosen]] = observations[accept][keep]


def _reregister(cache, cameras, targets, old_point, new_point, coefficients, sums) -> None:
    """Replace, in ``sums``, each searched view's contribution to the moved points ``targets`` (from
    ``old_point`` to ``new_point``, both ``(T, 3)``) by the window's descriptor at the refined projection (views
    whose window does not hold it keep theirs)."""
    pairs, r = cache.pairs, cache.radius
    side = 2 * r + 1
    slot = torch.full((len(sums),), -1, dtype=torch.long, device=sums.device)
    slot[targets] = torch.arange(len(targets), device=sums.device)
    ids = torch.nonzero(slot[pairs.rows] >= 0)[:, 0]
    if not len(ids):
        return
    all_K, all_pose = cameras
    K, pose = all_K[pairs.view_ids[ids]], all_pose[pairs.view_ids[ids]]
    base = (pairs.corners[ids] - r).double()
    old = project(old_point[slot[pairs.rows[ids]]], K, pose)[0] - 0.5 - base
    new = project(new_point[slot[pairs.rows[ids]]], K, pose)[0] - 0.5 - base
    inside = ((new >= 0) & (new <= side - 1)).all(1)
    ids, old, new = ids[inside], old[inside], new[inside]
    weight = coefficients[pairs.entries[ids], None]
    change = weight * (window_bilinear(cache.windows, ids, new) - window_bilinear(cache.windows, ids, old))
    sums.index_add_(0, pairs.rows[ids], change.to(sums.dtype))


def _retrack(weight_sets, views, cameras, targets, new_point, pixels) -> None:
    """Every weight-set entry of the moved points ``targets``: the refined point's projection in that view
    (clamped into the image; entries behind the view keep their pixel). The kept peaks overwrite them after."""
    rows = weight_sets.rows()
    slot = torch.full((len(weight_sets),), -1, dtype=torch.long, device=pixels.device)
    slot[targets] = torch.arange(len(targets), device=pixels.device)
    entries = torch.nonzero(slot[rows] >= 0)[:, 0]
    view_ids = weight_sets.view_ids[entries].long()
    all_K, all_pose = cameras
    projected, depth = project(new_point[slot[rows[entries]]], all_K[view_ids], all_pose[view_ids])
    size = torch.as_tensor([[v.width, v.height] for v in views], dtype=torch.float64, device=pixels.device)
    ahead = depth > 0
    entries, projected = entries[ahead], projected[ahead]
    pixels[entries] = torch.minimum(projected.clamp(min=0.0), size[view_ids[ahead]])


def images_mismatch(stats: dict | None) -> str | None:
    """The numbers, in words, when the stage's ``stats`` (``RefinedPoints.stats``) say that the training images do
    not show the scene of the COLMAP poses and the Gaussians: fewer than ``MISMATCH_MOVED_SHARE`` of the
    triangulable points moved (where a point's descriptor is found at random places in its views, their rays
    meet nowhere); else None, also with fewer than ``MISMATCH_MIN_POINTS`` triangulable points or no stats."""
    if not stats or stats["triangulable_points"] < MISMATCH_MIN_POINTS:
        return None
    moved, triangulable = stats["points_moved"], stats["triangulable_points"]
    if moved >= MISMATCH_MOVED_SHARE * triangulable:
        return None
    return (
        f"the point refinement could move only {moved} of the {triangulable} map points seen in enough views to be "
        f"triangulated ({moved / triangulable:.1%}, under {MISMATCH_MOVED_SHARE:.0%}): their descriptors were "
        f"found in {stats['found_pairs']} of the {stats['searched_pairs']} searched windows, and the rays met "
        f"within the residual bound for {moved} of the {stats['triangulated_points']} points found in enough views"
    )
