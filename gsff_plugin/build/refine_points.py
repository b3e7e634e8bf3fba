"""Feature-metric refinement of the map's 3D points: a build stage after registration.

A map point starts at its Gaussian's centre, which on a real 3DGS sits off the surface by up to the Gaussian's
extent. For each point, in the ``views`` views of its weight set with the largest weights, the point's
registered descriptor is looked for in a ``(2 radius + 1)^2`` window of the view's dense descriptor map around
the centre's projection (best cosine > ``min_score``, not on the window's border, parabola sub-pixel fit:
``refinement.window_peaks``). With at least ``min_views`` such observations the point is triangulated with the
views' poses fixed (``triangulate``): the least-squares meeting point of the viewing rays, then Gauss-Newton on
the reprojection error; observations with a residual over ``max_residual`` px are dropped and the rest solved
again. The point moves there when at least ``min_views`` observations stay, all under ``max_residual`` px, and
the move is at most ``move_scale`` times its Gaussian's largest standard deviation; otherwise it keeps its
centre. A moved point's descriptor is re-registered: the contributions of its searched views are sampled again
at the refined point's projections (registration's softmax coefficients, the other views' contributions kept),
and its tracks become the sub-pixel peaks (kept views) and the refined projections (its other views).

Memory: the windows of descriptors are cached in float16 while registration computes each view's dense map,
for the valid (point, searched view) pairs only: the point in front of the view and its whole window inside the
image (``valid_windows``, the one rule), decided for every pair before any pass from the point's centre, the
view's pose, intrinsics and size (``searched_pairs``); ``(2 radius + 1)^2 * D * 2`` bytes a pair (12.5 kB for
radius 3, D 128). The valid pairs are cut, by point, into chunks of at most ``memory_mb``, refined one after the
other. The first chunk is held in memory; each further chunk is written, during the same pass, to a temporary
file (``spill_dir``, up to ``spill_mb`` in all and while the disk keeps ``SPILL_MARGIN_MB`` free) and read back
when its turn comes, so registration's pass is the only pass of the extractor. A chunk that is not written to
disk costs one more pass of the extractor over the views its points use. A map has at most ``anchors *
children`` points whatever the size of the 3DGS: for 3M Gaussians and 300 views, a SplitGS-Loc map of about 131k
points x 8 views = at most 1.05M valid pairs = 13 GB of windows: 2 GB in memory and 11 GB of temporary files at
the defaults, one pass (``views``, ``radius``, ``memory_mb`` and ``spill_mb`` trade memory and disk for passes);
the peak memory is the budget plus one view's dense map and windows (and under 60 bytes a searched pair for the
pairs' indices, ranks and corners). In the statistics, ``searched_pairs`` counts the valid pairs (the ones
searched), ``found_pairs`` those whose peak was kept, ``window_chunks`` the chunks, ``spilled_mb`` what went to
disk, ``passes_over_views`` the extractor's passes (registration's included).

Distributed (``--workers`` / ``--ray-address``, ``pipelines.mapreduce``): a task of registration also gathers the
first chunk's windows of the pairs whose view is in its chunk of views (``WindowCache.gather``, ``join``) and
returns them; the driver writes them into the cache (``WindowCache.write``) and refines there. A further chunk's
pass runs as tasks over chunks of its views the same way (no chunk goes to disk there). A task holds its chunk of
views' windows, at most the budget; the driver the budget, as in one process, where ``collect`` gathers and writes
one view at a time.

Conventions: COLMAP pixels (centre of pixel (x, y) at (x + 0.5, y + 0.5)); world-to-camera poses; undistorted
pinhole views (``views.View``); distances in the units of the map.
"""

from __future__ import annotations

import math
import shutil
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from .aggregate import WeightSets
from ..errors import ExtractorError
from ..progress import progress
from ..query.refine import window_corners, window_peaks
from .register import DenseHook, softmax_weights
from ..views import View, project_to_view

CHUNK_POINTS = 4096
"""Points whose windows are gathered or scored at once: ``CHUNK_POINTS * (2 radius + 1)^2 * D`` floats."""

SPILL_MARGIN_MB = 1024
"""Disk space the temporary window files leave free (``make_caches``)."""
READ_BLOCK = 64 << 20
"""Bytes a temporary windows file is read in per call (``WindowCache.load``)."""
GAUSS_NEWTON_STEPS = 5
"""Gauss-Newton iterations of each triangulation solve (they converge in 2 to 3 from the rays' solution)."""


@dataclass(frozen=True)
class RefineSettings:
    """The stage's settings (``config.BuildConfig``'s ``refine_*`` fields; module docstring)."""

    views: int = 8
    radius: int = 3
    min_score: float = 0.75
    min_views: int = 3
    max_residual: float = 1.0
    move_scale: float = 3.0
    memory_mb: int = 2048
    spill_mb: int = 16384


@dataclass(frozen=True)
class Pairs:
    """The valid (point, view) pairs one chunk searches (``searched_pairs``): ``entries (P,)`` index the weight
    sets' entries, ``rows (P,)`` the map points, ``view_ids (P,)`` the views, ``ranks (P,)`` each entry's rank by
    weight in its point's weight set (0 = largest), ``corners (P, 2)`` the pixel (x, y) holding the centre's
    projection (``valid_windows``); all int64 on the weight sets' device."""

    entries: torch.Tensor
    rows: torch.Tensor
    view_ids: torch.Tensor
    ranks: torch.Tensor
    corners: torch.Tensor

    def __getitem__(self, index) -> Pairs:
        return Pairs(self.entries[index], self.rows[index], self.view_ids[index], self.ranks[index],
                     self.corners[index])

    def to(self, device) -> Pairs:
        return Pairs(self.entries.to(device), self.rows.to(device), self.view_ids.to(device), self.ranks.to(device),
                     self.corners.to(device))


@dataclass(frozen=True)
class WindowPart:
    """The windows of some pairs of one ``WindowCache`` (one view's, or a chunk of views' from a worker): ``ids
    (Q,)`` int64 the pairs' positions in the cache, ``windows (Q, S*S, D)`` float16; picklable."""

    ids: torch.Tensor
    windows: torch.Tensor


def valid_windows(points: torch.Tensor, view: View, radius: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The pixels (x, y) ``(N, 2)`` int64 holding the projections of ``points (N, 3)`` in ``view`` and whether
    each window of radius ``radius`` around them is valid ``(N,)``: the point in front of the view and the whole
    window inside the image (``refinement.window_corners``). The rule for a valid pair."""
    pixels, depth = project_to_view(points, view)
    corner, inside = window_corners(pixels, view.width, view.height, radius)
    return corner, (depth > 0) & inside


def pairs_by_view(view_ids: torch.Tensor, num_views: int) -> list[torch.Tensor]:
    """Per view the positions (ascending, int64) of the entries of ``view_ids (P,)`` in that view."""
    order = torch.argsort(view_ids, stable=True)
    return list(torch.split(order, torch.bincount(view_ids, minlength=num_views).tolist()))


def searched_pairs(weight_sets: WeightSets, means: torch.Tensor, views: Sequence[View], num_views: int,
                   radius: int) -> Pairs:
    """Per point the ``num_views`` entries of its weight set with the largest weights, as pairs sorted by point,
    less the invalid ones (``valid_windows`` of the point's centre ``means (M, 3)``), decided view by view."""
    rows = weight_sets.rows()
    order = torch.argsort(2.0 * rows.double() - weight_sets.weights.double(), stable=True)  # weights in (0, 1]
    rank = torch.arange(len(order), device=rows.device) - weight_sets.offsets[rows[order]]
    top = rank < num_views
    entries = order[top]
    pairs = Pairs(entries, rows[entries], weight_sets.view_ids[entries].long(), rank[top],
                  torch.zeros(len(entries), 2, dtype=torch.int64, device=rows.device))
    valid = torch.zeros(len(entries), dtype=torch.bool, device=rows.device)
    by_view = pairs_by_view(pairs.view_ids, len(views))
    for v, ids in enumerate(progress(by_view, desc="point refinement: valid pairs", unit="view")):
        if len(ids):
            corner, ok = valid_windows(means[pairs.rows[ids]], views[v], radius)
            pairs.corners[ids], valid[ids] = corner.to(rows.device), ok.to(rows.device)
    return pairs[valid]


def chunk_bounds(pairs: Pairs, pair_bytes: int, memory_mb: int) -> list[tuple[int, int]]:
    """[start, stop) ranges of ``pairs`` (sorted by point) of at most ``memory_mb`` MB each, never splitting a
    point (a chunk holds at least one point)."""
    per_chunk = max(1, memory_mb * 2**20 // pair_bytes)
    starts = torch.ones(len(pairs.rows), dtype=torch.bool, device=pairs.rows.device)
    starts[1:] = pairs.rows[1:] != pairs.rows[:-1]
    point_starts = torch.nonzero(starts)[:, 0].tolist() + [len(pairs.rows)]
    bounds, begin = [], 0
    for index, start in enumerate(point_starts[1:], start=1):
        if start - begin > per_chunk and point_starts[index - 1] > begin:
            bounds.append((begin, point_starts[index - 1]))
            begin = point_starts[index - 1]
    return bounds + [(begin, len(pairs.rows))] if len(pairs.rows) else []


class WindowCache:
    """Float16 windows ``(P, S*S, D)`` of descriptors around the centres' projections, for one chunk of pairs
    (all valid: ``searched_pairs``).

    ``collect(view_index, dense (D, H, W))`` fills the pairs of that view (a ``registration.DenseHook``): it
    ``gather``s them into a ``WindowPart`` and ``write``s that in (the windows, one row per pair, are allocated on
    the first part, ``release`` frees them); a worker of a distributed build gathers the parts of its chunk of
    views, ``join``s them and the driver writes the result. With ``spill`` (a file path) ``write`` puts the rows
    in that file instead of memory, ``load`` reads them in and ``release`` deletes it. ``seconds``: the time
    spent in ``collect``.
    """

    def __init__(self, pairs: Pairs, views: Sequence[View], radius: int, dim: int, spill: Path | None = None) -> None:
        self.pairs, self.views, self.radius, self.dim, self.spill = pairs, views, radius, dim, spill
        self.windows: torch.Tensor | None = None
        self.filled = False
        self.seconds = 0.0
        self.by_view = pairs_by_view(pairs.view_ids, len(views))

    @staticmethod
    def pair_bytes(radius: int, dim: int) -> int:
        """Bytes one (point, view) pair's window takes."""
        return (2 * radius + 1) ** 2 * dim * 2

    def shape(self) -> tuple[int, int, int]:
        """``(P, S*S, D)``: the shape of all the cache's windows."""
        return len(self.pairs.rows), (2 * self.radius + 1) ** 2, self.dim

    def size_bytes(self) -> int:
        """Bytes of all the cache's windows."""
        return len(self.pairs.rows) * self.pair_bytes(self.radius, self.dim)

    def load(self, spare: torch.Tensor | None = None) -> None:
        """Read a spilled cache's windows into memory (nothing to do for one held in memory): into the memory of
        ``spare`` (a float16 CPU tensor, the first chunk's windows) where they fit and the pairs are on the CPU,
        else into new memory."""
        if self.spill is None or self.windows is not None or not self.spill.exists():
            return
        shape = self.shape()
        size = math.prod(shape)
        device = self.pairs.rows.device
        reuse = (spare is not None and device.type == spare.device.type == "cpu" and spare.dtype == torch.float16
                 and spare.is_contiguous() and spare.numel() >= size)
        windows = spare.view(-1)[:size].view(shape) if reuse else torch.empty(shape, dtype=torch.float16)
        target = memoryview(windows.numpy()).cast("B")
        with open(self.spill, "rb", buffering=0) as handle:
            done = 0
            while done < len(target):
                got = handle.readinto(target[done : done + READ_BLOCK])
                if not got:
                    raise OSError(f"{self.spill}: the temporary windows file ends at {done} of {len(target)} bytes")
                done += got
        self.windows = windows.to(device)

    def release(self) -> None:
        self.windows = None
        if self.spill is not None:
            self.spill.unlink(missing_ok=True)

    def needed_views(self) -> list[int]:
        return [v for v, ids in enumerate(self.by_view) if len(ids)]

    def collect(self, view_index: int, dense: torch.Tensor, flat: torch.Tensor | None = None) -> None:
        """``gather`` and ``write`` the pairs of one view; ``flat``: ``channels_last(dense)`` if made already."""
        clock = time.perf_counter()
        self.write(self.gather(view_index, dense, flat))
        self.seconds += time.perf_counter() - clock

    def fill(self, dense_for_view: Callable[[int], torch.Tensor], desc: str) -> None:
        """A pass over the needed views in this process: ``collect`` of ``dense_for_view(view index)``."""
        for v in progress(self.needed_views(), desc=desc, unit="view"):
            self.collect(v, dense_for_view(v))

    def gather(self, view_index: int, dense: torch.Tensor, flat: torch.Tensor | None = None) -> WindowPart:
        """The windows of the pairs of view ``view_index`` in its dense map ``dense (D, H, W)`` (the view's size),
        on the pairs' device (nothing is written); ``flat``: ``channels_last(dense)`` if made already."""
        device = self.pairs.rows.device
        dim, height, width = dense.shape
        view = self.views[view_index]
        if (width, height) != (view.width, view.height):
            raise ExtractorError(f"view {view.name}: the extractor's dense map is {width}x{height} px, the image "
                                 f"{view.width}x{view.height} px; dense_descriptors must keep the image's size")
        r = self.radius
        ids = self.by_view[view_index]
        corner = self.pairs.corners[ids]
        offsets = torch.arange(-r, r + 1, device=dense.device)
        window = (offsets[:, None] * width + offsets[None, :]).reshape(-1)
        windows = torch.empty(len(ids), window.numel(), self.dim, dtype=torch.float16, device=device)
        if not len(ids):
            return WindowPart(ids, windows)
        flat = channels_last(dense) if flat is None else flat
        for start in range(0, len(ids), CHUNK_POINTS):
            stop = start + CHUNK_POINTS
            centre = (corner[start:stop, 1] * width + corner[start:stop, 0]).to(dense.device)
            gathered = flat.index_select(0, (centre[:, None] + window).reshape(-1)).view(-1, window.numel(), dim)
            windows[start:stop] = gathered.to(device)
        return WindowPart(ids, windows)

    def join(self, parts: Sequence[WindowPart]) -> WindowPart:
        """``parts`` (``gather``'s, of distinct views) as one part on the CPU: what a worker sends back."""
        if not parts:
            parts = [WindowPart(torch.zeros(0, dtype=torch.int64),
                                torch.zeros(0, *self.shape()[1:], dtype=torch.float16))]
        return WindowPart(torch.cat([p.ids.cpu() for p in parts]), torch.cat([p.windows.cpu() for p in parts]))

    def write(self, part: WindowPart) -> None:
        """Write ``part`` (``gather``'s or ``join``'s) into the cache (into its file, if it spills)."""
        self.filled = True
        if not len(part.ids):
            return
        if self.spill is not None:
            # Mapped for this part only: its pages leave the process's memory when the map is closed.
            rows = np.memmap(self.spill, dtype=np.float16, mode="r+" if self.spill.exists() else "w+",
                             shape=self.shape())
            rows[part.ids.cpu().numpy()] = part.windows.cpu().numpy()
            del rows  # no flush: ``load`` reads the pages back from the page cache
            return
        device = self.pairs.rows.device
        if self.windows is None:
            self.windows = torch.zeros(self.shape(), dtype=torch.float16, device=device)
        self.windows[part.ids.to(device)] = part.windows.to(device)


def channels_last(dense: torch.Tensor) -> torch.Tensor:
    """``dense (D, H, W)`` as one float16 ``(H * W, D)`` copy: every window row is then one contiguous descriptor
    (gathering the channels-first map's columns took 2.6 times as long at 7000 pairs of a 480x360 view)."""
    dim, height, width = dense.shape
    flat = torch.empty(height * width, dim, dtype=torch.float16, device=dense.device)
    flat.view(height, width, dim).copy_(dense.permute(1, 2, 0))
    return flat


def make_caches(
    weight_sets: WeightSets, means: torch.Tensor, views: Sequence[View], settings: RefineSettings, dim: int,
    spill_dir: Path | None = None,
) -> list[WindowCache]:
    """One (unfilled, unallocated) cache per chunk of the valid searched pairs, each within ``settings.memory_mb``
    (one empty cache where no pair is valid). With ``spill_dir`` the caches after the first spill to files there,
    in order, while they fit in ``settings.spill_mb`` and leave ``SPILL_MARGIN_MB`` of its disk free."""
    pairs = searched_pairs(weight_sets, means, views, settings.views, settings.radius)
    bounds = chunk_bounds(pairs, WindowCache.pair_bytes(settings.radius, dim), settings.memory_mb) or [(0, 0)]
    caches = [WindowCache(pairs[a:b], views, settings.radius, dim) for a, b in bounds]
    if spill_dir is not None:
        room = min(settings.spill_mb, shutil.disk_usage(spill_dir).free // 2**20 - SPILL_MARGIN_MB) * 2**20
        for index, cache in enumerate(caches[1:], start=1):
            room -= cache.size_bytes()
            if room < 0:
                break
            cache.spill = Path(spill_dir) / f"windows-{index}.f16"
    return caches


def registration_hook(caches: Sequence[WindowCache]) -> DenseHook:
    """The ``registration.DenseHook`` that fills, from registration's pass, the first cache and the spilling ones
    (one channels-last copy of each dense map for all of them)."""
    filled = [cache for index, cache in enumerate(caches) if index == 0 or cache.spill is not None]

    def collect(view_index: int, dense: torch.Tensor) -> None:
        flat = channels_last(dense) if any(len(cache.by_view[view_index]) for cache in filled) else None
        for cache in filled:
            cache.collect(view_index, dense, flat)

    return collect


def window_bilinear(windows: torch.Tensor, rows: torch.Tensor, position: torch.Tensor) -> torch.Tensor:
    """Descriptors ``(P, D)`` float32, L2-normalised: the windows ``windows[rows]`` (``windows (W, S*S, D)``,
    ``rows (P,)``) sampled bilinearly at ``position (P, 2)`` (x, y) in window pixels from the top-left entry,
    clamped to [0, S - 1]; only the four pixels around each position are read."""
    side = int(round(windows.shape[1] ** 0.5))
    position = position.float().clamp(0, side - 1)
    low = position.floor().clamp(max=side - 2).long()
    frac = position - low

    def at(dx: int, dy: int) -> torch.Tensor:
        return windows[rows, (low[:, 1] + dy) * side + low[:, 0] + dx].float()

    fx, fy = frac[:, :1], frac[:, 1:]
    value = (1 - fy) * ((1 - fx) * at(0, 0) + fx * at(1, 0)) + fy * ((1 - fx) * at(0, 1) + fx * at(1, 1))
    return F.normalize(value, dim=1)


def triangulate(
    observations: torch.Tensor, mask: torch.Tensor, K: torch.Tensor, cam_from_world: torch.Tensor,
    start: torch.Tensor | None = None,
) -> torch.Tensor:
    """World points ``(N, 3)`` float64 minimising the squared reprojection error of ``observations (N, V, 2)``
    (COLMAP pixels) where ``mask (N, V)``, in views with intrinsics ``K (N, V, 3, 3)`` and world-to-camera
    poses ``cam_from_world (N, V, 4, 4)``. Starts from the least-squares meeting point of the viewing rays (or
    ``start (N, 3)``), then ``GAUSS_NEWTON_STEPS`` Gauss-Newton steps. Points need >= 2 observations."""
    w = mask.double()[..., None, None]
    rotation, translation = cam_from_world[..., :3, :3], cam_from_world[..., :3, 3]
    if start is None:
        homogeneous = torch.cat([observations, torch.ones_like(observations[..., :1])], dim=-1)
        rays = torch.linalg.solve(K, homogeneous[..., None])
        directions = F.normalize((rotation.transpose(-1, -2) @ rays)[..., 0], dim=-1)
        centres = -(rotation.transpose(-1, -2) @ translation[..., None])[..., 0]
        eye = torch.eye(3, dtype=torch.float64, device=K.device)
        projector = w * (eye - directions[..., :, None] * directions[..., None, :])
        start = torch.linalg.solve(projector.sum(1) + 1e-9 * eye, (projector @ centres[..., None]).sum(1))[..., 0]
    point = start.double()
    for _ in range(GAUSS_NEWTON_STEPS):
        residual, jacobian = _reprojection(point, observations, K, rotation, translation)
        hessian = (w * jacobian.transpose(-1, -2) @ jacobian).sum(1)
        gradient = (w * jacobian.transpose(-1, -2) @ residual[..., None]).sum(1)
        damping = 1e-9 * hessian.diagonal(dim1=-2, dim2=-1).sum(-1)[:, None, None] * torch.eye(3, device=K.device)
        point = point + torch.linalg.solve(hessian + damping, gradient)[..., 0]
    return point


def _reprojection(point, observations, K, rotation, translation):
    """Residuals ``observation - projection (N, V, 2)`` and their Jacobians d projection / d point ``(N, V, 2, 3)``."""
    in_camera = (rotation @ point[:, None, :, None])[..., 0] + translation
    image = (K @ in_camera[..., None])[..., 0]
    depth = image[..., 2:].clamp(min=1e-12)
    projected = image[..., :2] / depth
    zero = torch.zeros_like(depth)
    one = torch.ones_like(depth)
    d_projection = torch.stack([torch.cat([one, zero, -projected[..., :1]], -1),
                                torch.cat([zero, one, -projected[..., 1:]], -1)], dim=-2) / depth[..., None]
    return observations - projected, d_projection @ K @ rotation


def residuals(point: torch.Tensor, observations: torch.Tensor, K: torch.Tensor, cam_from_world: torch.Tensor):
    """Reprojection errors ``(N, V)`` in px of ``point (N, 3)`` against ``observations (N, V, 2)``."""
    residual, _ = _reprojection(point.double(), observations, K, cam_from_world[..., :3, :3],
                                cam_from_world[..., :3, 3])
    return residual.norm(dim=-1)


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
    settings: RefineSettings,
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
    record = {"before": [], "after": [], "searched_pairs": 0, "found_pairs": 0}
    cameras = _view_tensors(views, xyz.device)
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
        "displacement_median": float(np.median(displacement)) if len(displacement) else 0.0,
        "displacement_p90": float(np.percentile(displacement, 90)) if len(displacement) else 0.0,
        "residual_px_before_median": float(np.median(before)) if len(before) else 0.0,
        "residual_px_after_median": float(np.median(after)) if len(after) else 0.0,
    }
    return RefinedPoints(xyz, sums, pixels, moved, stats)


def _view_tensors(views: Sequence[View], device) -> tuple[torch.Tensor, torch.Tensor]:
    """Every view's intrinsics ``(V, 3, 3)`` and world-to-camera pose ``(V, 4, 4)``, float64 on ``device``."""
    K = torch.as_tensor(np.stack([v.K for v in views]), dtype=torch.float64, device=device)
    pose = torch.as_tensor(np.stack([v.cam_from_world for v in views]), dtype=torch.float64, device=device)
    return K, pose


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
    candidates = torch.nonzero(count >= settings.min_views)[:, 0]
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
    old = _project(old_point[slot[pairs.rows[ids]]], K, pose)[0] - 0.5 - base
    new = _project(new_point[slot[pairs.rows[ids]]], K, pose)[0] - 0.5 - base
    inside = ((new >= 0) & (new <= side - 1)).all(1)
    ids, old, new = ids[inside], old[inside], new[inside]
    weight = coefficients[pairs.entries[ids], None]
    change = weight * (window_bilinear(cache.windows, ids, new) - window_bilinear(cache.windows, ids, old))
    sums.index_add_(0, pairs.rows[ids], change.to(sums.dtype))


def _project(points: torch.Tensor, K: torch.Tensor, pose: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """COLMAP pixels ``(P, 2)`` and camera-frame depths ``(P,)`` of ``points (P, 3)`` in views ``K (P, 3, 3)``,
    ``pose (P, 4, 4)``."""
    in_camera = (pose[:, :3, :3] @ points[..., None])[..., 0] + pose[:, :3, 3]
    image = (K @ in_camera[..., None])[..., 0]
    return image[:, :2] / image[:, 2:].clamp(min=1e-12), in_camera[:, 2]


def _retrack(weight_sets, views, cameras, targets, new_point, pixels) -> None:
    """Every weight-set entry of the moved points ``targets``: the refined point's projection in that view
    (clamped into the image; entries behind the view keep their pixel). The kept peaks overwrite them after."""
    rows = weight_sets.rows()
    slot = torch.full((len(weight_sets),), -1, dtype=torch.long, device=pixels.device)
    slot[targets] = torch.arange(len(targets), device=pixels.device)
    entries = torch.nonzero(slot[rows] >= 0)[:, 0]
    view_ids = weight_sets.view_ids[entries].long()
    all_K, all_pose = cameras
    projected, depth = _project(new_point[slot[rows[entries]]], all_K[view_ids], all_pose[view_ids])
    size = torch.as_tensor([[v.width, v.height] for v in views], dtype=torch.float64, device=pixels.device)
    ahead = depth > 0
    entries, projected = entries[ahead], projected[ahead]
    pixels[entries] = torch.minimum(projected.clamp(min=0.0), size[view_ids[ahead]])
