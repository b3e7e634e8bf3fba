"""NN upsampling (the paper's Table 3b): densify by nearest-neighbour midpoints instead of splitting.

Each Gaussian keeps its place and gets ``k`` = 3 new ones at the midpoints between its centre and its 3
nearest other centres; the new ones copy the rest of their parent's attributes (rotation, scales, opacity,
colour). The SplitGS-Loc pipeline then runs on that set with the upsampling in place of the split:
pre-filter on the input, upsample the survivors, aggregate weights on the upsampled set, score each parent by
the mean psi of its group (itself and its midpoints), sample on parent centres and keep every member of a
chosen group with a non-empty weight set. A parent yields up to 4 map points (all 4 as a rule: the midpoints
keep the parent's opacity), a split one up to 3 (side children at 1/6 of the opacity often miss tau): for a map
of M points give about M / 4 anchors.
"""

from __future__ import annotations

import time
from collections.abc import Sequence

import torch

from .. import logger
from ..build.aggregate import aggregate_weights
from ..build.select import Selection, knn_indices, sample_salient
from ..config import BuildConfig
from ..errors import FrameMismatchError
from ..gaussians import Gaussians
from ..views import View

NEIGHBOURS = 3


def neighbour_indices(means: torch.Tensor, k: int) -> torch.Tensor:
    """(N,k) int64: each centre's k nearest other centres, nearest first (a duplicate centre counts)."""
    found = knn_indices(means, means, k + 1)
    rows = torch.arange(len(means), device=means.device)[:, None]
    other = found != rows
    # Drop the row itself; where a duplicate hid it from the k + 1 found, drop the farthest instead.
    other[:, -1] &= ~other.all(dim=1)
    return found[other].reshape(len(means), k)


def nn_upsample(gaussians: Gaussians, k: int = NEIGHBOURS) -> tuple[Gaussians, torch.Tensor]:
    """``(upsampled, parent_ids)``: ``(k+1) N`` Gaussians where row ``(k+1) n`` is Gaussian n and rows
    ``(k+1) n + 1 .. (k+1) n + k`` sit at the midpoints to its k nearest neighbours, copying n otherwise;
    ``parent_ids = row // (k+1)``. Needs at least k + 1 Gaussians."""
    n = len(gaussians)
    if n < k + 1:
        raise ValueError(f"nn_upsample: {n} Gaussians, need at least {k + 1} for {k} neighbours each")
    neighbours = neighbour_indices(gaussians.means, k)
    midpoints = 0.5 * (gaussians.means[:, None, :] + gaussians.means[neighbours])  # (N,k,3)
    means = torch.cat([gaussians.means[:, None, :], midpoints], dim=1).reshape((k + 1) * n, 3)
    parent_ids = torch.arange(n, device=gaussians.device).repeat_interleave(k + 1)
    upsampled = gaussians[parent_ids]
    upsampled.means = means
    return upsampled, parent_ids


def select_nn_upsampled(gaussians: Gaussians, views: Sequence[View], config: BuildConfig) -> Selection:
    """The SplitGS-Loc selection (module docstring) with ``nn_upsample`` as the densification."""
    group = NEIGHBOURS + 1
    timings = {"pre_filter": 0.0, "upsampling": 0.0, "aggregation": 0.0, "sampling": 0.0}
    clock = time.perf_counter()

    def lap(stage: str) -> None:
        nonlocal clock
        now = time.perf_counter()
        timings[stage], clock = now - clock, now

    aggregation = config.aggregate
    prefilter = aggregate_weights(gaussians, views, tau=aggregation.tau, backend=aggregation.backend)
    survivor_ids = (prefilter.counts > 0).nonzero().squeeze(1)
    del prefilter
    if len(survivor_ids) <= NEIGHBOURS:
        raise FrameMismatchError(
            f"{len(survivor_ids)} Gaussians reach a composition weight >= tau = {aggregation.tau} in the "
            f"{len(views)} views, too few to upsample: check the frame of the Gaussians and the COLMAP model"
        )
    survivors = gaussians[survivor_ids]
    lap("pre_filter")
    upsampled, _ = nn_upsample(survivors)
    lap("upsampling")
    sets = aggregate_weights(upsampled, views, tau=aggregation.tau, backend=aggregation.backend)
    lap("aggregation")
    scores = sets.psi.reshape(len(survivors), group).mean(dim=1)
    sampling = config.select
    chosen = sample_salient(survivors.means, scores, sampling.anchors, sampling.k, sampling.seed)
    rows = (group * chosen[:, None] + torch.arange(group, device=chosen.device)).reshape(-1)
    rows = rows[sets.counts[rows] > 0]
    parent_ids = survivor_ids[rows // group]
    lap("sampling")
    logger.info("NN upsampling: %d survivors -> %d Gaussians, %d selected", len(survivors), len(upsampled), len(rows))
    return Selection(
        gaussians=upsampled[rows],
        weight_sets=sets.select(rows),
        parent_ids=parent_ids,
        input_ids=parent_ids,
        counts={
            "input": len(gaussians), "after_prefilter": len(survivors), "upsampled": len(upsampled),
            "valid": int((sets.counts > 0).sum()), "selected": len(rows),
        },
        timings=timings,
    )
