"""The point refinement's cache of descriptor windows (``refine_points``), filled from registration's pass.

For the valid (point, searched view) pairs only (the point in front of the view and its whole window inside
the image: ``valid_windows``, the one rule, decided for every pair before any pass from the point's centre, the
view's pose, intrinsics and size: ``searched_pairs``), the ``(2 radius + 1)^2`` window of the view's dense
descriptor map around the centre's projection is kept in float16: ``(2 radius + 1)^2 * D * 2`` bytes a pair.
The valid pairs are cut, by point, into chunks of at most ``memory_mb`` (``chunk_bounds``), refined one after
the other. The first chunk is held in memory; each further chunk is written, during the same pass, to a
temporary file (``spill_dir``, up to ``spill_mb`` in all and while the disk keeps ``SPILL_MARGIN_MB`` free) and
read back when its turn comes, so registration's pass is the only pass of the extractor. A chunk that is not
written to disk costs one more pass of the extractor over the views its points use. The peak memory is the
budget plus one view's dense map and windows (and the pairs' indices, ranks and corners); docs/METHOD.md
works the sizes out for a large scene.

Distributed (``--workers`` / ``--ray-address``, ``pipelines.mapreduce``): a task of registration also gathers
the first chunk's windows of the pairs whose view is in its chunk of views (``WindowCache.gather``, ``join``)
and returns them; the driver writes them into the cache (``WindowCache.write``). A further chunk's pass runs
as tasks over chunks of its views the same way (no chunk goes to disk there). A task holds its chunk of views'
windows, at most the budget; the driver the budget, as in one process, where ``collect`` gathers and writes one
view at a time.

Conventions: COLMAP pixels (centre of pixel (x, y) at (x + 0.5, y + 0.5)); world-to-camera poses.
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

from .. import logger
from ..errors import ExtractorError, InvalidConfigError
from ..progress import progress
from ..query.refine import window_corners
from ..views import View, project_to_view
from .aggregate import WeightSets
from .register import DenseHook

CHUNK_POINTS = 4096
"""Points whose windows are gathered or scored at once: ``CHUNK_POINTS * (2 radius + 1)^2 * D`` floats."""
SPILL_MARGIN_MB = 1024
"""Disk space the temporary window files leave free (``make_caches``)."""
READ_BLOCK = 64 << 20
"""Bytes a temporary windows file is read in per call (``WindowCache.load``)."""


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
    window inside the image (``query.refine.window_corners``). The rule for a valid pair."""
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

    ``collect(view_index, dense (D, H, W))`` fills the pairs of that view (a ``register.DenseHook``): it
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
    (faster to gather than the channels-first map's columns, docs/RESULTS.md)."""
    dim, height, width = dense.shape
    flat = torch.empty(height * width, dim, dtype=torch.float16, device=dense.device)
    flat.view(height, width, dim).copy_(dense.permute(1, 2, 0))
    return flat


def make_caches(
    weight_sets: WeightSets, means: torch.Tensor, views: Sequence[View], dim: int, *, views_per_point: int,
    radius: int, memory_mb: int, spill_mb: int, spill_dir: Path | None = None, max_passes: int | None = None,
) -> list[WindowCache]:
    """One (unfilled, unallocated) cache of ``dim``-dimensional windows of radius ``radius`` per chunk of the
    valid searched pairs (``searched_pairs`` with ``views_per_point`` views a point), each within ``memory_mb``
    (one empty cache where no pair is valid). With ``spill_dir`` the caches after the first spill to files there,
    in order, while they fit in ``spill_mb`` and leave ``SPILL_MARGIN_MB`` of its disk free. The plan
    (``passes_over_views``) is checked before any pass: InvalidConfigError when it makes more than ``max_passes``
    passes of the extractor over the views (None: no limit), else a warning with their number when the disk,
    not ``spill_mb``, is what makes them."""
    pairs = searched_pairs(weight_sets, means, views, views_per_point, radius)
    bounds = chunk_bounds(pairs, WindowCache.pair_bytes(radius, dim), memory_mb) or [(0, 0)]
    caches = [WindowCache(pairs[a:b], views, radius, dim) for a, b in bounds]
    free_mb = None
    if spill_dir is not None:
        free_mb = shutil.disk_usage(spill_dir).free // 2**20
        room = min(spill_mb, free_mb - SPILL_MARGIN_MB) * 2**20
        for index, cache in enumerate(caches[1:], start=1):
            room -= cache.size_bytes()
            if room < 0:
                break
            cache.spill = Path(spill_dir) / f"windows-{index}.f16"
    passes = passes_over_views(caches)
    if passes == 1:
        return caches
    cause, fix = pass_cause(caches, memory_mb, spill_mb, spill_dir, free_mb)
    if max_passes is not None and passes > max_passes:
        raise InvalidConfigError(
            f"point refinement: {cause}, so the extractor would pass over the views {passes} times, more than "
            f"refine_points.max_passes = {max_passes}: {fix}, or pass --refine-points-max-passes {passes} to "
            "make the passes"
        )
    if spill_dir is not None and free_mb - SPILL_MARGIN_MB < spill_mb:  # the disk, not the setting, is the limit
        logger.warning("point refinement: %s, so the extractor passes over the views %d times: %s", cause, passes,
                       fix)
    return caches


def passes_over_views(caches: Sequence[WindowCache]) -> int:
    """The extractor's passes over the views that ``caches`` cost: registration's, and one for each cache after
    the first that is not spilled (``make_caches``)."""
    return 1 + sum(cache.spill is None for cache in caches[1:])


def pass_cause(caches: Sequence[WindowCache], memory_mb: int, spill_mb: int, spill_dir: Path | None,
               free_mb: int | None) -> tuple[str, str]:
    """Why ``caches`` cost more than one pass and the fix, in words: their chunks against the memory budget, and
    what holds the chunks after the first back from the disk (no temporary folder, ``spill_mb``, or the free
    space of ``spill_dir``, ``free_mb`` MB)."""
    unspilled = passes_over_views(caches) - 1
    total_mb = math.ceil(sum(cache.size_bytes() for cache in caches) / 2**20)
    chunks = f"the descriptor windows take {total_mb} MB: {len(caches)} chunks of refine_points.memory_mb = {memory_mb}"
    beyond_mb = math.ceil(sum(cache.size_bytes() for cache in caches[1:]) / 2**20)
    memory = f"raise --refine-points-memory-mb (all of them fit in {total_mb} MB)"
    if spill_dir is None:
        return f"{chunks}, and no temporary files for the {unspilled} after the first", memory
    if free_mb - SPILL_MARGIN_MB < spill_mb:
        return (f"{chunks}, {unspilled} of them not fitting in {spill_dir} ({free_mb} MB free, {SPILL_MARGIN_MB} MB "
                "of them kept free)",
                f"give TMPDIR a disk with {beyond_mb + SPILL_MARGIN_MB} MB free or {memory}")
    return (f"{chunks}, {unspilled} of them beyond refine_points.spill_mb = {spill_mb}",
            f"raise --refine-points-spill-mb to {beyond_mb} or {memory}")


def registration_hook(caches: Sequence[WindowCache]) -> DenseHook:
    """The ``register.DenseHook`` that fills, from registration's pass, the first cache and the spilling ones
    (one channels-last copy of each dense map for all of them)."""
    filled = [cache for index, cache in enumerate(caches) if index == 0 or cache.spill is not None]

    def collect(view_index: int, dense: torch.Tensor) -> None:
        flat = channels_last(dense) if any(len(cache.by_view[view_index]) for cache in filled) else None
        for cache in filled:
            cache.collect(view_index, dense, flat)

    return collect

