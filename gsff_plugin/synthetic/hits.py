"""Random per-view hits, as the rasterizer would give them: input for the aggregation's memory and speed checks.

``random_view_hits`` yields ``(view_id, raster.ViewHits)`` one view at a time (made on the fly, like a rasterizer
would): each view hits ``hits_per_view`` distinct Gaussians drawn uniformly (ids ascending), weights uniform in
[0.1, 1), pixels uniform over a 640x480 view.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator

import torch

from ..raster import ViewHits

PIXELS = 640 * 480


def random_view_hits(num_gaussians: int, view_ids: Iterable[int], hits_per_view: int,
                     generator: torch.Generator) -> Iterator[tuple[int, ViewHits]]:
    """``(view_id, hits)`` for each of ``view_ids``, drawn from ``generator`` (CPU tensors)."""
    for view_id in view_ids:
        ids = torch.randperm(num_gaussians, generator=generator)[:hits_per_view].sort().values
        weights = 0.1 + 0.9 * torch.rand(hits_per_view, generator=generator)
        pixels = torch.randint(0, PIXELS, (hits_per_view,), generator=generator)
        yield view_id, ViewHits(ids, weights, pixels)
