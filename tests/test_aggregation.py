import math
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from gsff_plugin.build.aggregate import WeightSets, aggregate_hits, aggregate_weights, parent_scores
from gsff_plugin.gaussians import Gaussians
from gsff_plugin.views import View


def hits(ids, weights, pixels):
    """A stand-in with the fields of raster.ViewHits."""
    return SimpleNamespace(
        gaussian_ids=torch.tensor(ids, dtype=torch.int64),
        weights=torch.tensor(weights, dtype=torch.float32),
        pixels=torch.tensor(pixels, dtype=torch.int64),
    )


def per_gaussian(sets: WeightSets, n: int) -> list[tuple[int, float, int]]:
    a, b = int(sets.offsets[n]), int(sets.offsets[n + 1])
    columns = (sets.view_ids[a:b].tolist(), sets.weights[a:b].tolist(), sets.pixels[a:b].tolist())
    return list(zip(*columns, strict=True))


def test_hand_case_views_out_of_order():
    # Views arrive as 2, 0, 1; Gaussian 3 is never hit; in view 1, Gaussian 1 has a zero weight (not in W_n).
    sets = aggregate_hits(
        4,
        [
            (2, hits([0, 2], [0.5, 0.25], [7, 8])),
            (0, hits([2, 0, 1], [0.75, 0.25, 0.125], [1, 2, 3])),
            (1, hits([0, 1], [0.5, 0.0], [4, 5])),
        ],
    )
    assert sets.offsets.tolist() == [0, 3, 4, 6, 6]
    assert per_gaussian(sets, 0) == [(0, 0.25, 2), (1, 0.5, 4), (2, 0.5, 7)]
    assert per_gaussian(sets, 1) == [(0, 0.125, 3)]
    assert per_gaussian(sets, 2) == [(0, 0.75, 1), (2, 0.25, 8)]
    assert per_gaussian(sets, 3) == []
    assert sets.counts.tolist() == [3, 1, 2, 0]
    torch.testing.assert_close(sets.psi, torch.tensor([1.25 / 3, 0.125, 0.5, 0.0]))
    assert sets.view_ids.dtype == torch.int32 and sets.pixels.dtype == torch.int32
    assert sets.offsets.dtype == torch.int64 and sets.psi.dtype == torch.float32
    assert sets.rows().tolist() == [0, 0, 0, 1, 2, 2]
    assert sets.mean_set_size == pytest.approx(2.0)


def random_views(num_gaussians, num_views, seed=0):
    generator = torch.Generator().manual_seed(seed)
    views = []
    for view_id in torch.randperm(num_views, generator=generator).tolist():
        count = int(torch.randint(0, num_gaussians + 1, (1,), generator=generator))
        ids = torch.randperm(num_gaussians, generator=generator)[:count]
        weights = torch.rand(count, generator=generator) * 0.9 + 0.1
        pixels = torch.randint(0, 640 * 480, (count,), generator=generator)
        views.append((view_id, SimpleNamespace(gaussian_ids=ids, weights=weights, pixels=pixels)))
    return views


def reference_sets(num_gaussians, views):
    """Plain per-Gaussian lists, sorted by view id: the oracle."""
    table = {n: [] for n in range(num_gaussians)}
    for view_id, h in views:
        for g, w, p in zip(h.gaussian_ids.tolist(), h.weights.tolist(), h.pixels.tolist(), strict=True):
            table[g].append((view_id, w, p))
    return {n: sorted(entries) for n, entries in table.items()}


def test_random_hits_match_reference():
    views = random_views(60, 25)
    sets = aggregate_hits(60, views)
    reference = reference_sets(60, views)
    for n in range(60):
        assert per_gaussian(sets, n) == reference[n]
        expected_psi = sum(w for _, w, _ in reference[n]) / len(reference[n]) if reference[n] else 0.0
        assert float(sets.psi[n]) == pytest.approx(expected_psi, rel=1e-6)


@pytest.mark.parametrize("as_mask", [False, True])
def test_select_reindexes(as_mask):
    views = random_views(40, 12, seed=3)
    sets = aggregate_hits(40, views)
    reference = reference_sets(40, views)
    chosen = torch.tensor([31, 2, 17, 5, 39]) if not as_mask else torch.tensor([2, 5, 17, 31, 39])
    index = torch.zeros(40, dtype=torch.bool).index_fill_(0, chosen, True) if as_mask else chosen
    sub = sets.select(index)
    assert len(sub) == 5 and sub.num_entries == sum(len(reference[int(n)]) for n in chosen)
    for row, n in enumerate(chosen.tolist()):
        assert per_gaussian(sub, row) == reference[n]
        assert float(sub.psi[row]) == float(sets.psi[n]) and int(sub.counts[row]) == len(reference[n])


def test_parent_scores_count_empty_children_as_zero():
    psi_children = torch.tensor([0.3, 0.6, 0.0, 0.0, 0.0, 0.0, 0.9, 0.3, 0.6])
    torch.testing.assert_close(parent_scores(psi_children, 3), torch.tensor([0.3, 0.0, 0.6]))
    with pytest.raises(ValueError, match="three children"):
        parent_scores(psi_children, 4)


def test_no_views_gives_empty_sets():
    sets = aggregate_hits(3, [])
    assert sets.offsets.tolist() == [0, 0, 0, 0] and sets.num_entries == 0
    assert sets.psi.tolist() == [0.0, 0.0, 0.0] and sets.mean_set_size == 0.0


def test_large_image_keeps_int64_pixels():
    sets = aggregate_hits(2, [(0, hits([1], [0.5], [2**31 + 5]))])
    assert sets.pixels.dtype == torch.int64 and sets.pixels.tolist() == [2**31 + 5]


@pytest.mark.parametrize(
    ("views", "message"),
    [
        ([(0, hits([0, 0], [0.5, 0.5], [1, 2]))], "more than once"),
        ([(0, hits([0], [0.5], [1])), (0, hits([1], [0.5], [1]))], "occurs twice"),
        ([(0, hits([3], [0.5], [1]))], "outside"),
        ([(0, hits([0], [float("nan")], [1]))], "not finite"),
        ([(0, hits([0], [0.5], [-1]))], "negative pixel"),
        ([(0, hits([0, 1], [0.5], [1, 2]))], "one entry per hit"),
    ],
)
def test_bad_hits_are_errors(views, message):
    with pytest.raises(ValueError, match=message):
        aggregate_hits(3, views)


def test_aggregate_weights_two_gaussians_occluding_each_other():
    """Rasterizer + aggregation on a 16x16 view: A (front, wide) half-hides B (behind, narrow) on the axis.

    Both project onto the centre of pixel (8, 8). A is in front, so its weight there is its opacity 0.6;
    B's is 0.5 * (1 - 0.6) = 0.2, its largest (A is nearly flat around it, B falls off fast). A second view
    looks away and sees neither.
    """
    gaussians = Gaussians(
        means=torch.tensor([[0.0, 0.0, 2.0], [0.0, 0.0, 4.0]]),
        quats=torch.tensor([[1.0, 0.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0]]),
        log_scales=torch.log(torch.tensor([[0.8, 0.8, 0.8], [1e-3, 1e-3, 1e-3]])),
        opacity_logits=torch.tensor([math.log(0.6 / 0.4), 0.0]),
        sh=torch.zeros(2, 1, 3),
    )
    K = np.array([[10.0, 0.0, 8.5], [0.0, 10.0, 8.5], [0.0, 0.0, 1.0]])
    away = np.diag([-1.0, 1.0, -1.0, 1.0])  # turned 180 degrees about y: both Gaussians behind the camera
    views = [View("front", Path("front.png"), K, np.eye(4), 16, 16), View("away", Path("away.png"), K, away, 16, 16)]

    sets = aggregate_weights(gaussians, views, tau=0.1, backend="torch")
    assert sets.offsets.tolist() == [0, 1, 2]
    assert sets.view_ids.tolist() == [0, 0]
    assert sets.pixels.tolist() == [8 * 16 + 8, 8 * 16 + 8]
    torch.testing.assert_close(sets.weights, torch.tensor([0.6, 0.2]), rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(sets.psi, torch.tensor([0.6, 0.2]), rtol=1e-5, atol=1e-6)

    # With tau above B's weight only A is left.
    sets = aggregate_weights(gaussians, views, tau=0.25, backend="torch")
    assert sets.counts.tolist() == [1, 0] and float(sets.psi[1]) == 0.0
