"""Whether the training images show the scene of the COLMAP poses, from registration's features alone.

Where the images are the photos the poses and the Gaussians were made from, a map point's features in two of its
views describe the same surface and agree more than the features of two different points; under other photos
(another scene's, or the right ones under shifted names) the two are alike. Registration keeps, for a seeded
sample of up to ``SAMPLE_POINTS`` points with 2 or more views, the L2-normalised features of each point's first
two views (its two smallest view ids; ``PairFeatures``). The agreement is the mean cosine of a point's two
features minus the mean cosine of a point's first feature and another point's second (the next one of the sample,
which is in random order), so it calibrates itself: about 0 where the features do not follow the points, whatever
the extractor. ``images_mismatch`` judges with it the builds that skip the point refinement (which has its own
check, ``refine_points.images_mismatch``); the right and wrong values are in docs/RESULTS.md.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from .aggregate import WeightSets

SAMPLE_POINTS = 4096
"""Most points whose two features registration keeps (the memory: 2 x this x the descriptor size, float32)."""
MIN_POINTS = 100
"""Sampled points ``images_mismatch`` needs to judge at all."""
MISMATCH_AGREEMENT = 0.1
"""``images_mismatch``: the agreement below which the training images are called mismatched."""


@dataclass
class PairFeatures:
    """The sampled pairs: ``entries (2K,) int64`` weight-set entries, the first views' of the K sampled points, then
    their second views' in the same order; ``features (2K, D) float32``, L2-normalised, in the same order: None
    until registration fills them (``build.register.register_descriptors``)."""

    entries: torch.Tensor
    features: torch.Tensor | None = None

    @property
    def points(self) -> int:
        return len(self.entries) // 2


def sample_pairs(weight_sets: WeightSets, seed: int, points: int = SAMPLE_POINTS) -> PairFeatures:
    """Up to ``points`` Gaussians of ``weight_sets`` with 2 or more entries, drawn with ``seed`` (in the random
    order of the draw), as the entries of their first two views; on the weight sets' device."""
    eligible = torch.nonzero(weight_sets.counts.cpu() >= 2)[:, 0]
    order = torch.randperm(len(eligible), generator=torch.Generator().manual_seed(seed))[:points]
    first = weight_sets.offsets.cpu()[eligible[order]]
    return PairFeatures(torch.cat([first, first + 1]).to(weight_sets.device))


def agreement(pairs: PairFeatures) -> dict:
    """The statistics of filled ``pairs``: ``points`` K; ``same_point`` the mean cosine of each point's two
    features, ``other_point`` that of point k's first and point k+1's second (cyclic), ``agreement`` their
    difference (float64; None with fewer than 2 points); ``judged``: K >= ``MIN_POINTS``."""
    count = pairs.points
    stats = {"points": count, "same_point": None, "other_point": None, "agreement": None,
             "judged": count >= MIN_POINTS}
    if count < 2:
        return stats
    first, second = pairs.features[:count].double(), pairs.features[count:].double()
    same = float((first * second).sum(1).mean())
    other = float((first * second.roll(-1, 0)).sum(1).mean())
    return {**stats, "same_point": same, "other_point": other, "agreement": same - other}


def images_mismatch(stats: dict | None) -> str | None:
    """The numbers, in words, when ``agreement``'s ``stats`` say that the training images do not show the scene of
    the COLMAP poses and the Gaussians: an agreement under ``MISMATCH_AGREEMENT``; else None, also when not
    ``judged`` or with no stats."""
    if not stats or not stats["judged"] or stats["agreement"] >= MISMATCH_AGREEMENT:
        return None
    return (
        f"registration's features of a map point in its first two views agree hardly more than those of two "
        f"different points: mean cosine {stats['same_point']:.3f} for the same point, {stats['other_point']:.3f} "
        f"for another point, over {stats['points']} points seen in 2 or more views (agreement "
        f"{stats['agreement']:.3f}, under {MISMATCH_AGREEMENT})"
    )
