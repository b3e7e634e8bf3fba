"""Weight aggregation (paper Sec. "Weight aggregation"): per Gaussian its informative weight set W_n.

For Gaussian n and view i the rasterizer gives w~(g_n, I_i), the largest composition weight of n over the
pixels of view i, and the pixel j* where it occurs, when that weight is >= tau (``raster.ViewHits``).
Collected over all views, ``W_n = {w~(g_n, I_i) > 0}`` and ``P_n = {(i, j*)}`` are stored for all Gaussians
at once in CSR form (``WeightSets``), with ``|W_n|`` and the score ``psi_n = mean(W_n)``.

Memory: never a dense views x Gaussians table. The hits of each view are kept compactly (12 bytes per hit),
then placed once into the CSR arrays (12 bytes per entry) by a counting sort, view by view, freeing each
view's hits as it is placed: peak about 24 bytes per (Gaussian, view) hit plus about 40 bytes per Gaussian
(docs/METHOD.md has the arithmetic and a measurement).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

import torch

from .. import raster
from ..gaussians import Gaussians
from ..progress import progress
from ..raster import ViewHits
from ..raster.weights import BACKENDS
from ..settings import check_choice, check_number
from ..views import View

INT32_MAX = 2**31 - 1


@dataclass(frozen=True)
class AggregateSettings:
    """The weight aggregation's settings (``aggregate_weights``; every aggregation of a build uses them)."""

    tau: float = field(default=0.1, metadata={"help": "composition-weight threshold in (0, 1]"})
    backend: str = field(default="auto", metadata={
        "help": "rasterizer backend (auto picks by device)", "choices": BACKENDS})

    def __post_init__(self) -> None:
        check_number(self, "tau", 0.0, 1.0, "in (0, 1] (the paper uses 0.1)", above_low=True)
        check_choice(self, "backend", BACKENDS)


@dataclass
class WeightSets:
    """Informative weight sets of N Gaussians in CSR form.

    Entries ``offsets[n]:offsets[n+1]`` belong to Gaussian n, sorted by view id:
    - ``offsets (N+1,) int64``
    - ``view_ids (E,) int32``: index of the view in the list the sets were aggregated over
    - ``weights (E,) float32``: w~(g_n, I_i) in (0, 1]
    - ``pixels (E,) int32`` (int64 only if an image has 2^31 pixels or more): argmax pixel ``y * width + x``
    - ``counts (N,) int64``: |W_n|
    - ``psi (N,) float32``: mean(W_n), 0 where W_n is empty
    """

    offsets: torch.Tensor
    view_ids: torch.Tensor
    weights: torch.Tensor
    pixels: torch.Tensor
    counts: torch.Tensor
    psi: torch.Tensor

    def __len__(self) -> int:
        return int(self.counts.shape[0])

    @property
    def num_entries(self) -> int:
        return int(self.weights.shape[0])

    @property
    def device(self) -> torch.device:
        return self.weights.device

    @property
    def mean_set_size(self) -> float:
        """Mean |W_n| over the Gaussians with a non-empty set (0 if there are none)."""
        valid = self.counts > 0
        return float(self.counts[valid].double().mean()) if bool(valid.any()) else 0.0

    def rows(self) -> torch.Tensor:
        """(E,) int64: the Gaussian (row) of every entry."""
        return torch.repeat_interleave(torch.arange(len(self), device=self.device), self.counts)

    def select(self, index: torch.Tensor) -> WeightSets:
        """The sets of the Gaussians picked by ``index`` (bool mask (N,) or int64 rows), re-indexed 0..S-1."""
        if index.dtype == torch.bool:
            index = index.nonzero().squeeze(1)
        index = index.to(self.device, torch.int64)
        counts = self.counts[index]
        offsets = torch.zeros(index.shape[0] + 1, dtype=torch.int64, device=self.device)
        torch.cumsum(counts, 0, out=offsets[1:])
        # Entry e of the new sets comes from old entry e + (old start - new start) of its Gaussian.
        shift = torch.repeat_interleave(self.offsets[index] - offsets[:-1], counts)
        entries = torch.arange(int(offsets[-1]), device=self.device) + shift
        return WeightSets(
            offsets=offsets,
            view_ids=self.view_ids[entries],
            weights=self.weights[entries],
            pixels=self.pixels[entries],
            counts=counts,
            psi=self.psi[index],
        )

    def to(self, device: torch.device | str) -> WeightSets:
        return WeightSets(
            offsets=self.offsets.to(device),
            view_ids=self.view_ids.to(device),
            weights=self.weights.to(device),
            pixels=self.pixels.to(device),
            counts=self.counts.to(device),
            psi=self.psi.to(device),
        )


def parent_scores(psi_children: torch.Tensor, num_parents: int) -> torch.Tensor:
    """psi-bar of each parent: mean psi of its children 3n, 3n+1, 3n+2 (a child with empty W_n counts 0)."""
    if psi_children.shape != (3 * num_parents,):
        raise ValueError(
            f"parent_scores: psi_children has shape {tuple(psi_children.shape)}, expected "
            f"({3 * num_parents},) for the three children of each parent (rows 3n, 3n+1, 3n+2, as "
            "split_gaussians orders them)"
        )
    return psi_children.reshape(num_parents, 3).mean(dim=1)


def aggregate_hits(
    num_gaussians: int,
    hits_per_view: Iterable[tuple[int, ViewHits]],
    device: torch.device | str | None = None,
) -> WeightSets:
    """Build the CSR weight sets from per-view hits ``(view_id, ViewHits)`` (any view order, ids unique).

    A ``ViewHits`` has ``gaussian_ids (M,) int64`` (each at most once), ``weights (M,) float32`` and
    ``pixels (M,) int64``. Hits with weight <= 0 are not part of W_n and are dropped. ``device``: where the
    sets are built (default: that of the first hits, CPU if there are none).
    """
    stored: list[tuple[int, torch.Tensor, torch.Tensor, torch.Tensor]] = []
    counts = sums = None
    seen_views: set[int] = set()
    for view_id, hits in hits_per_view:
        view_id = int(view_id)
        if view_id in seen_views:
            raise ValueError(f"aggregate_hits: view id {view_id} occurs twice; each view must be given once")
        seen_views.add(view_id)
        if device is None:
            device = hits.weights.device
        if counts is None:
            counts = torch.zeros(num_gaussians, dtype=torch.int64, device=device)
            sums = torch.zeros(num_gaussians, dtype=torch.float64, device=device)
        ids, weights, pixels = _checked_hits(view_id, hits, num_gaussians, device)
        view_counts = torch.bincount(ids, minlength=num_gaussians)
        if ids.numel() and int(view_counts.max()) > 1:
            raise ValueError(
                f"aggregate_hits: view {view_id} lists a Gaussian more than once; give one hit per Gaussian"
            )
        counts += view_counts
        sums.index_add_(0, ids, weights.double())
        stored.append((view_id, ids.to(torch.int32), weights, _compact_pixels(pixels)))
        del view_counts
    if counts is None:
        device = torch.device("cpu") if device is None else device
        counts = torch.zeros(num_gaussians, dtype=torch.int64, device=device)
        sums = torch.zeros(num_gaussians, dtype=torch.float64, device=device)

    offsets = torch.zeros(num_gaussians + 1, dtype=torch.int64, device=device)
    torch.cumsum(counts, 0, out=offsets[1:])
    total = int(offsets[-1])
    pixel_dtype = torch.int64 if any(p.dtype == torch.int64 for *_, p in stored) else torch.int32
    view_ids = torch.empty(total, dtype=torch.int32, device=device)
    weights = torch.empty(total, dtype=torch.float32, device=device)
    pixels = torch.empty(total, dtype=pixel_dtype, device=device)
    # Counting sort: the next free slot of every Gaussian; views placed in increasing id, freed as placed.
    cursor = offsets[:-1].clone()
    stored.sort(key=lambda item: item[0], reverse=True)
    while stored:
        view_id, ids, view_weights, view_pixels = stored.pop()
        ids = ids.long()
        slots = cursor[ids]
        view_ids[slots] = view_id
        weights[slots] = view_weights
        pixels[slots] = view_pixels.to(pixel_dtype)
        cursor[ids] = slots + 1
        del ids, view_weights, view_pixels, slots
    psi = torch.where(counts > 0, sums / counts.clamp(min=1), 0.0).float()
    return WeightSets(
        offsets=offsets, view_ids=view_ids, weights=weights, pixels=pixels, counts=counts, psi=psi
    )


def aggregate_weights(
    gaussians: Gaussians,
    views: Sequence[View],
    tau: float = 0.1,
    backend: str = "auto",
    view_ids: Sequence[int] | None = None,
) -> WeightSets:
    """Rasterize every view (``raster.view_max_weights``) and aggregate the hits.

    View ids are the positions in ``views``; the sets are built on the Gaussians' device. ``view_ids``: only
    these views (one chunk of a distributed build, merged with ``merge_weight_sets``); default all.
    """

    chosen = range(len(views)) if view_ids is None else [int(v) for v in view_ids]
    shapes = raster.gaussian_shapes(gaussians) if len(chosen) > 1 else None  # 96 bytes a Gaussian, computed once

    def hits_per_view() -> Iterable[tuple[int, ViewHits]]:
        for view_id in progress(chosen, desc="weight aggregation", total=len(chosen), unit="view"):
            view = views[view_id]
            hits = raster.view_max_weights(
                gaussians, view.K, view.cam_from_world, view.width, view.height, tau=tau, backend=backend,
                shapes=shapes,
            )
            yield view_id, hits

    return aggregate_hits(len(gaussians), hits_per_view(), device=gaussians.device)


def merge_weight_sets(parts: Sequence[WeightSets]) -> WeightSets:
    """The weight sets of the union of the parts' views: the sets of the same N Gaussians aggregated over
    disjoint chunks of views (``aggregate_weights(..., view_ids=chunk)``), merged on the first part's device.

    Equal to aggregating all the views at once: each Gaussian's entries sorted by view id, and psi recomputed
    from a float64 sum of the float32 weights, which is exact (so independent of the order) up to 2^29 * tau
    views per Gaussian (tau: the smallest weight; 3e7 views at tau = 0.1).
    """
    if not parts:
        raise ValueError("merge_weight_sets: no parts to merge")
    if len({len(part) for part in parts}) != 1:
        raise ValueError("merge_weight_sets: the parts hold different numbers of Gaussians; merge sets of one scene")
    device = parts[0].device
    parts = [part.to(device) for part in parts]
    num_gaussians = len(parts[0])
    rows = torch.cat([part.rows() for part in parts])
    view_ids = torch.cat([part.view_ids for part in parts])
    pixel_dtype = torch.int64 if any(part.pixels.dtype == torch.int64 for part in parts) else torch.int32
    key = rows * (int(view_ids.max()) + 1 if view_ids.numel() else 1) + view_ids.long()
    order = torch.argsort(key)
    if order.numel() > 1 and bool((key[order][1:] == key[order][:-1]).any()):
        raise ValueError("merge_weight_sets: a view occurs in two parts; aggregate disjoint chunks of views")
    counts = torch.stack([part.counts for part in parts]).sum(dim=0)
    offsets = torch.zeros(num_gaussians + 1, dtype=torch.int64, device=device)
    torch.cumsum(counts, 0, out=offsets[1:])
    weights = torch.cat([part.weights for part in parts])[order]
    sums = torch.zeros(num_gaussians, dtype=torch.float64, device=device).index_add_(0, rows[order], weights.double())
    return WeightSets(
        offsets=offsets,
        view_ids=view_ids[order],
        weights=weights,
        pixels=torch.cat([part.pixels.to(pixel_dtype) for part in parts])[order],
        counts=counts,
        psi=torch.where(counts > 0, sums / counts.clamp(min=1), 0.0).float(),
    )


def _checked_hits(
    view_id: int, hits: ViewHits, num_gaussians: int, device: torch.device | str
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(ids int64, weights float32, pixels int64) on ``device`` with the non-positive weights dropped."""
    ids = hits.gaussian_ids.to(device, torch.int64).reshape(-1)
    weights = hits.weights.to(device, torch.float32).reshape(-1)
    pixels = hits.pixels.to(device, torch.int64).reshape(-1)
    if not ids.shape == weights.shape == pixels.shape:
        raise ValueError(
            f"aggregate_hits: view {view_id} has {ids.numel()} ids, {weights.numel()} weights and "
            f"{pixels.numel()} pixels; they must have one entry per hit"
        )
    if ids.numel() and (int(ids.min()) < 0 or int(ids.max()) >= num_gaussians):
        raise ValueError(f"aggregate_hits: view {view_id} has Gaussian ids outside [0, {num_gaussians})")
    if ids.numel() and (not bool(torch.isfinite(weights).all()) or float(weights.max()) > 1.0):
        raise ValueError(f"aggregate_hits: view {view_id} has weights that are not finite or exceed 1")
    if ids.numel() and int(pixels.min()) < 0:
        raise ValueError(f"aggregate_hits: view {view_id} has negative pixel indices")
    keep = weights > 0
    if not bool(keep.all()):
        ids, weights, pixels = ids[keep], weights[keep], pixels[keep]
    return ids, weights, pixels


def _compact_pixels(pixels: torch.Tensor) -> torch.Tensor:
    """int32 where every index fits (always, below 2^31 pixels per image), else int64."""
    if pixels.numel() == 0 or int(pixels.max()) <= INT32_MAX:
        return pixels.to(torch.int32)
    return pixels


def aggregation_peak_bytes(num_gaussians: int, entries: int, hits_per_view: int) -> int:
    """The modelled peak bytes of ``aggregate_hits``: docs/METHOD.md's ``24 E + 44 N + 40 h`` (stored hits and CSR
    arrays per entry, per-Gaussian arrays, one view's temporaries per hit) plus one int32 per Gaussian."""
    return 24 * entries + 44 * num_gaussians + 40 * hits_per_view + 4 * num_gaussians
