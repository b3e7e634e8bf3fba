"""Projection+Average (the paper's Table 3b): descriptors from the projections of the Gaussian centres.

No composition weights anywhere. A Gaussian is seen by a training view when its centre lies in front of the
camera (camera z > the rasterizer's near plane, 0.2) and projects inside the image; occlusion is ignored (no
depth test: what geometric projection alone gives, the failure the ablation measures). Its descriptor is the
uniform mean of the L2-normalised features at the pixels its centre falls in (the pixel centre, as the
method samples its argmax pixels), re-normalised: registration with equal weights, whose softmax is uniform.

Sampling keeps PlugGS-Loc's budget (``config.select.anchors`` random anchors, kNN groups of ``config.select.k``)
with a score that uses no weights: the number of views that see the Gaussian.
"""

from __future__ import annotations

import time
from collections.abc import Sequence

import torch

from .. import logger
from ..build.aggregate import aggregate_hits
from ..build.select import Selection, sample_salient
from ..config import BuildConfig
from ..errors import FrameMismatchError
from ..gaussians import Gaussians
from ..raster import ViewHits
from ..raster.projection import NEAR_PLANE
from ..views import View, project_to_view


def projection_hits(means: torch.Tensor, view: View) -> ViewHits:
    """The centres ``means (N,3)`` that ``view`` sees (in front of the near plane, inside the image), with
    weight 1 and the flat index ``y * width + x`` of the pixel they project into (COLMAP convention)."""
    pixels, depth = project_to_view(means, view)
    in_front = depth > NEAR_PLANE
    x, y = torch.floor(pixels[:, 0]), torch.floor(pixels[:, 1])
    seen = in_front & (x >= 0) & (x < view.width) & (y >= 0) & (y < view.height)
    ids = seen.nonzero().squeeze(1)
    flat = (y[ids] * view.width + x[ids]).long()
    return ViewHits(gaussian_ids=ids, weights=torch.ones(len(ids), device=means.device), pixels=flat)


def view_counts(means: torch.Tensor, views: Sequence[View]) -> torch.Tensor:
    """(N,) int64: how many of ``views`` see each centre (``projection_hits``)."""
    counts = torch.zeros(len(means), dtype=torch.int64, device=means.device)
    for view in views:
        counts += torch.bincount(projection_hits(means, view).gaussian_ids, minlength=len(means))
    return counts


def select_projection_average(gaussians: Gaussians, views: Sequence[View], config: BuildConfig) -> Selection:
    """Sample among the Gaussians seen by at least one view, scored by their view counts, and give the
    chosen ones uniform weight sets over the views that see them (``config.aggregate`` and ``config.split`` unused)."""
    clock = time.perf_counter()
    means = gaussians.means
    counts = view_counts(means, views)
    seen_ids = (counts > 0).nonzero().squeeze(1)
    if len(seen_ids) == 0:
        raise FrameMismatchError(
            f"no Gaussian centre projects into any of the {len(views)} views: check that the Gaussians and the "
            "COLMAP model share one coordinate frame"
        )
    visibility_seconds = time.perf_counter() - clock
    sampling = config.select
    chosen = sample_salient(means[seen_ids], counts[seen_ids].float(), sampling.anchors, sampling.k, sampling.seed)
    rows = seen_ids[chosen]
    sampling_seconds = time.perf_counter() - clock - visibility_seconds
    subset = means[rows]
    sets = aggregate_hits(len(rows), ((i, projection_hits(subset, v)) for i, v in enumerate(views)), means.device)
    logger.info("Projection+Average: %d of %d Gaussians seen, %d selected", len(seen_ids), len(gaussians), len(rows))
    return Selection(
        gaussians=gaussians[rows],
        weight_sets=sets,
        parent_ids=torch.full((len(rows),), -1, dtype=torch.int64, device=means.device),
        input_ids=rows,
        counts={"input": len(gaussians), "seen": len(seen_ids), "selected": len(rows)},
        timings={
            "visibility": visibility_seconds,
            "sampling": sampling_seconds,
            "aggregation": time.perf_counter() - clock - visibility_seconds - sampling_seconds,
        },
    )
