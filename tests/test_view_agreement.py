"""The registration signal of training images that are not the model's photos (``build.view_agreement``)."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from gsff_plugin.build.aggregate import aggregate_hits
from gsff_plugin.build.register import register_descriptors
from gsff_plugin.build.view_agreement import (
    MIN_POINTS,
    MISMATCH_AGREEMENT,
    PairFeatures,
    agreement,
    images_mismatch,
    sample_pairs,
)
from gsff_plugin.views import View


def test_identical_features_in_both_views_agree_fully_and_alike_points_not_at_all():
    # K one-hot features (orthogonal between points), the same in both views: cosine 1 for the same point, 0 for
    # another: agreement 1 exactly
    count = 150
    one_hot = torch.eye(count)
    stats = agreement(PairFeatures(torch.arange(2 * count), torch.cat([one_hot, one_hot])))
    assert stats == {"points": count, "same_point": 1.0, "other_point": 0.0, "agreement": 1.0, "judged": True}
    # every point's features the same unit vector (features that do not follow the points): agreement 0
    alike = torch.full((2 * count, 4), 0.5)
    stats = agreement(PairFeatures(torch.arange(2 * count), alike))
    assert stats["same_point"] == stats["other_point"] == 1.0 and stats["agreement"] == 0.0
    # the second view's feature at 60 degrees from the first (cos 0.5); the next point's orthogonal: 0.5 - 0
    angle = torch.tensor(np.pi / 3)
    first = torch.zeros(count, 2 * count)
    second = torch.zeros(count, 2 * count)
    first[torch.arange(count), 2 * torch.arange(count)] = 1.0
    second[torch.arange(count), 2 * torch.arange(count)] = torch.cos(angle)
    second[torch.arange(count), 2 * torch.arange(count) + 1] = torch.sin(angle)
    stats = agreement(PairFeatures(torch.arange(2 * count), torch.cat([first, second])))
    assert stats["agreement"] == pytest.approx(0.5, abs=1e-7) and stats["other_point"] == 0.0


def test_the_judgement_uses_the_threshold_and_needs_enough_points():
    judged = {"points": 4096, "same_point": 0.08, "other_point": 0.05, "agreement": 0.03, "judged": True}
    assert images_mismatch(judged) == (
        "registration's features of a map point in its first two views agree hardly more than those of two "
        "different points: mean cosine 0.080 for the same point, 0.050 for another point, over 4096 points seen in "
        f"2 or more views (agreement 0.030, under {MISMATCH_AGREEMENT})")
    assert images_mismatch({**judged, "agreement": MISMATCH_AGREEMENT}) is None
    assert images_mismatch(None) is None
    few = agreement(PairFeatures(torch.arange(2 * (MIN_POINTS - 1)), torch.ones(2 * (MIN_POINTS - 1), 1)))
    assert few["judged"] is False and few["agreement"] == 0.0 and images_mismatch(few) is None
    assert agreement(PairFeatures(torch.arange(2), torch.ones(2, 1)))["agreement"] is None


def random_sets(generator, num_gaussians, num_views, pixels):
    hits = []
    for v in range(num_views):
        seen = torch.randperm(num_gaussians, generator=generator)[: num_gaussians // 2]
        weights = 0.9 * torch.rand(len(seen), generator=generator) + 0.1
        hits.append((v, SimpleNamespace(gaussian_ids=seen, weights=weights,
                                        pixels=torch.randint(pixels, (len(seen),), generator=generator))))
    return aggregate_hits(num_gaussians, hits)


def test_the_sample_is_seeded_and_registration_keeps_the_features_of_each_points_first_two_views():
    generator = torch.Generator().manual_seed(3)
    width, height, num_views = 16, 12, 6
    sets = random_sets(generator, 40, num_views, width * height)
    views = [View(f"v{i}", Path(f"v{i}.png"), np.eye(3), np.eye(4), width, height) for i in range(num_views)]
    table = torch.randn(num_views, height, width, 8, generator=generator)

    def describe(image, points):  # a fixed feature per (view, pixel), not unit length
        xy = (points - 0.5).long()
        return 3.0 * table[int(image[0, 0, 0]), xy[:, 1], xy[:, 0]]

    pairs = sample_pairs(sets, seed=5, points=10)
    assert torch.equal(pairs.entries, sample_pairs(sets, seed=5, points=10).entries)
    assert not torch.equal(pairs.entries, sample_pairs(sets, seed=6, points=10).entries)
    rows = sets.rows()
    first, second = pairs.entries[:10], pairs.entries[10:]
    two_or_more = set(torch.nonzero(sets.counts >= 2)[:, 0].tolist())
    assert pairs.points == 10 and len(set(rows[first].tolist())) == 10 and set(rows[first].tolist()) <= two_or_more
    assert torch.equal(rows[first], rows[second]) and torch.equal(first, sets.offsets[rows[first]])
    assert torch.equal(second, first + 1)
    assert sample_pairs(sets, seed=5, points=1000).points == len(two_or_more)
    register_descriptors(sets, describe, lambda view: torch.full((3, height, width), float(view.name[1:])), views,
                         pairs=pairs)
    # the oracle: the table's feature of each entry's (view, pixel), normalised
    expected = torch.stack([table[int(sets.view_ids[e]), int(sets.pixels[e]) // width, int(sets.pixels[e]) % width]
                            for e in pairs.entries.tolist()])
    torch.testing.assert_close(pairs.features, torch.nn.functional.normalize(expected, dim=1), rtol=0, atol=1e-6)
