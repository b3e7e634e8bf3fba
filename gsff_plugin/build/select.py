"""Gaussian sampling (paper Sec. "Gaussian sampling", after STDLoc) and the selection pipeline of a map build.

``sample_salient``: draw random anchors among the Gaussians (seeded), group each with its k nearest centres
(Euclidean, exact), and in anchor order keep the highest-scoring member of each group that no earlier
anchor kept (nothing if all are taken). ``select_map_gaussians``: the paper's implementation details around
it: pre-filter, (split, re-aggregate,) score, sample.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import torch

from .. import logger
from ..errors import FrameMismatchError
from ..gaussians import Gaussians
from ..settings import check_integers
from ..views import View
from .aggregate import AggregateSettings, WeightSets, aggregate_weights, parent_scores
from .split import SplitSettings, split_gaussians

AggregateFn = Callable[..., WeightSets]
"""(gaussians, views, tau=..., backend=...) -> the weight sets of the Gaussians over the views."""
KNN_ELEMENT_BUDGET = 2**24
"""Most elements of one anchors x candidates distance block of the kNN (64 MB in float32)."""
KNN_BLOCK = 256
"""Points per block of the kNN's pruning (consecutive in Z-order)."""
KNN_ANCHOR_CHUNK = 32
"""Anchors searched together; they share one candidate box, so they are taken consecutive in Morton order."""
METHODS = ("split", "plug")
"""SplitGS-Loc (split the Gaussians, sample on the parents) and PlugGS-Loc (sample the Gaussians as they are)."""


@dataclass(frozen=True)
class SelectSettings:
    """The anchor sampling's settings (``sample_salient``)."""

    anchors: int = field(default=32768, metadata={
        "help": "random anchors of the sampling, drawn among the parents for split"})
    k: int = field(default=32, metadata={"help": "Gaussians per anchor group"})
    seed: int = field(default=0, metadata={"help": "seed of the anchor draw"})

    def __post_init__(self) -> None:
        check_integers(self, {"anchors": 1, "k": 1, "seed": None})


def knn_indices(queries: torch.Tensor, points: torch.Tensor, k: int) -> torch.Tensor:
    """(Q,k) int64 indices of the k nearest ``points (N,3)`` to each of ``queries (Q,3)``, nearest first.

    Exact (up to ties at the k-th distance), memory bounded: an upper bound u_q on each query's k-th distance
    comes from 2k neighbours in Morton order; the exact search per chunk of queries then only looks at the
    points in the box of its queries +- u_q (every true neighbour lies there) with ``torch.cdist`` + ``topk``.
    """
    num_points = points.shape[0]
    k = min(k, num_points)
    if queries.shape[0] == 0 or k == 0:
        return torch.empty(queries.shape[0], k, dtype=torch.int64, device=points.device)
    centre = points.mean(dim=0)
    points = points - centre
    queries = queries - centre
    grid_low = points.amin(dim=0)
    extent = (points.amax(dim=0) - grid_low).max().clamp(min=1e-12)
    point_codes = _morton_codes(points, grid_low, extent)
    order = torch.argsort(point_codes)
    sorted_points = points[order]
    query_codes = _morton_codes(queries, grid_low, extent)
    query_rank = torch.searchsorted(point_codes[order], query_codes)

    window = min(num_points, 2 * k)
    start = (query_rank - k).clamp(0, num_points - window)
    near = sorted_points[start[:, None] + torch.arange(window, device=points.device)]  # (Q, window, 3)
    bound = (near - queries[:, None, :]).norm(dim=-1).kthvalue(k, dim=1).values
    bound = bound * (1 + 1e-5) + 1e-12  # cover rounding between this distance and cdist's

    # Blocks of consecutive points in Z-order, with their bounding boxes, prune the exact search.
    num_blocks = -(-num_points // KNN_BLOCK)
    padded = torch.cat([sorted_points, sorted_points[-1:].expand(num_blocks * KNN_BLOCK - num_points, 3)])
    padded = padded.reshape(num_blocks, KNN_BLOCK, 3)
    block_low, block_high = padded.amin(dim=1), padded.amax(dim=1)
    in_block = torch.arange(KNN_BLOCK, device=points.device)
    query_order = torch.argsort(query_codes)
    result = torch.empty(queries.shape[0], k, dtype=torch.int64, device=points.device)
    for chunk in query_order.split(KNN_ANCHOR_CHUNK):
        q, r = queries[chunk], bound[chunk, None]
        low, high = (q - r).amin(dim=0), (q + r).amax(dim=0)
        blocks = ((block_low <= high) & (block_high >= low)).all(dim=1).nonzero()
        positions = (blocks * KNN_BLOCK + in_block).reshape(-1)
        positions = positions[positions < num_points]
        span = sorted_points[positions]
        candidates = positions[((span >= low) & (span <= high)).all(dim=1)]
        step = max(1, KNN_ELEMENT_BUDGET // max(1, candidates.shape[0]))
        for sub in range(0, chunk.shape[0], step):
            distances = torch.cdist(
                q[sub : sub + step], sorted_points[candidates], compute_mode="donot_use_mm_for_euclid_dist"
            )
            nearest = distances.topk(k, dim=1, largest=False).indices
            result[chunk[sub : sub + step]] = order[candidates[nearest]]
    return result


def knn_distances(queries: torch.Tensor, points: torch.Tensor, k: int) -> torch.Tensor:
    """(Q,k) ascending Euclidean distances from each of ``queries (Q,3)`` to its ``k`` nearest ``points (N,3)``
    (``knn_indices``). Queries that are points of the set find themselves first, at distance 0."""
    neighbours = knn_indices(queries, points, k)
    return (points[neighbours] - queries[:, None]).norm(dim=-1).sort(dim=1).values


def sample_salient(
    centers: torch.Tensor, scores: torch.Tensor, num_anchors: int, k: int = 32, seed: int = 0
) -> torch.Tensor:
    """Indices (sorted, unique, int64) of the Gaussians kept by anchor sampling.

    ``centers (N,3)``, ``scores (N,)``. Anchors: the first ``num_anchors`` of a seeded random permutation (all
    N, in that order, if N <= num_anchors). Each anchor's group is its k nearest centres (itself included);
    in anchor order the group's best member not yet taken is kept (ties: the lower index), none if all are.
    """
    num = centers.shape[0]
    if num == 0:
        return torch.empty(0, dtype=torch.int64, device=centers.device)
    generator = torch.Generator().manual_seed(int(seed))
    anchors = torch.randperm(num, generator=generator)[: min(num_anchors, num)].to(centers.device)
    groups = knn_indices(centers[anchors], centers, k)
    chosen = first_free_best(groups, scores.to(centers.device))
    return torch.sort(chosen[chosen >= 0]).values


def first_free_best(groups: torch.Tensor, scores: torch.Tensor) -> torch.Tensor:
    """(A,) for groups (A,k) of item indices taken in row order: the best-scoring item no earlier row took.

    -1 where every item of the row is taken. Identical to the sequential rule, computed in rounds: a row's
    current best free item is final once no earlier unresolved row still has that item among its free ones
    (the first unresolved row always is, so every round makes progress).
    """
    num_rows = groups.shape[0]
    device = groups.device
    # Each row's items best first: score descending, then index ascending; then items renumbered 0..U-1.
    by_index = torch.sort(groups, dim=1).values
    by_score = torch.sort(scores[by_index], dim=1, descending=True, stable=True).indices
    items_used, candidates = torch.unique(torch.gather(by_index, 1, by_score), return_inverse=True)
    num_items = int(items_used.shape[0])
    taken = torch.zeros(num_items, dtype=torch.bool, device=device)
    chosen = torch.full((num_rows,), -1, dtype=torch.int64, device=device)
    open_rows = torch.arange(num_rows, device=device)
    no_claim = torch.iinfo(torch.int64).max
    while open_rows.numel():
        items = candidates[open_rows]
        free = ~taken[items]
        has_free = free.any(dim=1)
        open_rows, items, free = open_rows[has_free], items[has_free], free[has_free]
        if not open_rows.numel():
            break
        current = torch.gather(items, 1, free.to(torch.int8).argmax(dim=1, keepdim=True)).squeeze(1)
        first_claim = torch.full((num_items,), no_claim, dtype=torch.int64, device=device)
        claimants = open_rows[:, None].expand_as(items)[free]
        first_claim.scatter_reduce_(0, items[free], claimants, reduce="amin")
        final = first_claim[current] == open_rows
        chosen[open_rows[final]] = current[final]
        taken[current[final]] = True
        open_rows = open_rows[~final]
    return torch.where(chosen >= 0, items_used[chosen.clamp(min=0)], -1)


@dataclass
class Selection:
    """The Gaussians a map is made of, with their weight sets and the statistics of how they were chosen.

    ``parent_ids (M,) int64``: index in the input Gaussians of each split child's parent, -1 for ``plug``.
    ``input_ids (M,) int64``: index in the input Gaussians of the Gaussian (plug) or its parent (split).
    ``counts``: input, after_prefilter, children, valid, selected. ``timings``: seconds of the stages
    split, pre_filter, aggregation, sampling.
    """

    gaussians: Gaussians
    weight_sets: WeightSets
    parent_ids: torch.Tensor
    input_ids: torch.Tensor
    counts: dict[str, int]
    timings: dict[str, float]


def select_map_gaussians(
    gaussians: Gaussians,
    views: Sequence[View],
    method: str,
    split: SplitSettings,
    aggregation: AggregateSettings,
    sampling: SelectSettings,
    aggregate: AggregateFn | None = None,
) -> Selection:
    """Pre-filter, (split and re-aggregate,) score and sample the Gaussians of a map (paper, impl. details).

    1. pre-filter: aggregate over all views, drop the Gaussians whose W_n is empty;
    2. ``method`` "split": split the survivors (``split.beta``), aggregate on the children, score parents by
       psi-bar, sample ``sampling.anchors`` anchors on parent centres, keep every child of a chosen parent with
       non-empty W_n; "plug": aggregate again on the survivors (their clean weight sets), sample on psi.

    Every aggregation uses ``aggregation`` (tau, backend). ``aggregate``: how the weight sets are aggregated
    (default ``aggregate.aggregate_weights`` in this process; or a map-reduce over chunks of views,
    ``mapreduce.Aggregator``, with the same result).
    """
    aggregate = aggregate or aggregate_weights
    device = gaussians.device
    timings = {"split": 0.0, "pre_filter": 0.0, "aggregation": 0.0, "sampling": 0.0}
    clock = _Clock(device)

    prefilter_sets = aggregate(gaussians, views, tau=aggregation.tau, backend=aggregation.backend)
    survivor_ids = (prefilter_sets.counts > 0).nonzero().squeeze(1)
    del prefilter_sets
    survivors = gaussians[survivor_ids]
    timings["pre_filter"] = clock.lap()
    if len(survivors) == 0:
        raise FrameMismatchError(
            f"no Gaussian reaches a composition weight >= tau = {aggregation.tau} in any of the {len(views)} views: "
            "check that the Gaussians and the COLMAP model share one coordinate frame (and scale), or lower tau"
        )
    logger.info("pre-filter kept %d of %d Gaussians", len(survivors), len(gaussians))

    if method == "split":
        children, _ = split_gaussians(survivors, split.beta)
        timings["split"] = clock.lap()
        sets = aggregate(children, views, tau=aggregation.tau, backend=aggregation.backend)
        timings["aggregation"] = clock.lap()
        scores = parent_scores(sets.psi, len(survivors))
        chosen = sample_salient(survivors.means, scores, sampling.anchors, sampling.k, sampling.seed)
        rows = (3 * chosen[:, None] + torch.arange(3, device=device)).reshape(-1)
        rows = rows[sets.counts[rows] > 0]
        parent_ids = survivor_ids[rows // 3]
        selected = Selection(
            gaussians=children[rows],
            weight_sets=sets.select(rows),
            parent_ids=parent_ids,
            input_ids=parent_ids,
            counts={"children": len(children), "valid": int((sets.counts > 0).sum())},
            timings=timings,
        )
    else:
        sets = aggregate(survivors, views, tau=aggregation.tau, backend=aggregation.backend)
        timings["aggregation"] = clock.lap()
        valid = sets.counts > 0
        scores = torch.where(valid, sets.psi, 0.0)
        chosen = sample_salient(survivors.means, scores, sampling.anchors, sampling.k, sampling.seed)
        chosen = chosen[valid[chosen]]
        selected = Selection(
            gaussians=survivors[chosen],
            weight_sets=sets.select(chosen),
            parent_ids=torch.full((chosen.shape[0],), -1, dtype=torch.int64, device=device),
            input_ids=survivor_ids[chosen],
            counts={"children": 0, "valid": int(valid.sum())},
            timings=timings,
        )
    timings["sampling"] = clock.lap()
    selected.counts = {
        "input": len(gaussians),
        "after_prefilter": len(survivors),
        **selected.counts,
        "selected": len(selected.gaussians),
    }
    logger.info("selected %d map Gaussians (%s)", len(selected.gaussians), method)
    return selected


class _Clock:
    """Seconds between laps, waiting for the device's queued work first."""

    def __init__(self, device: torch.device) -> None:
        self.device = device
        self.last = time.perf_counter()

    def lap(self) -> float:
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
        now = time.perf_counter()
        elapsed, self.last = now - self.last, now
        return elapsed


def _morton_codes(points: torch.Tensor, low: torch.Tensor, extent: torch.Tensor, bits: int = 16) -> torch.Tensor:
    """(N,) int64 Z-order codes of (N,3) points on a 2^bits grid over the cube ``low + [0, extent]^3``."""
    cells = ((points - low) / extent * (2**bits - 1)).round().long().clamp(0, 2**bits - 1)
    code = torch.zeros(points.shape[0], dtype=torch.int64, device=points.device)
    for bit in range(bits):
        for axis in range(3):
            code |= ((cells[:, axis] >> bit) & 1) << (3 * bit + axis)
    return code
