import math
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from gsff_plugin.build.aggregate import aggregate_hits
from gsff_plugin.build.register import register_descriptors, softmax_weights
from gsff_plugin.errors import InputFileError
from gsff_plugin.views import View

WIDTH, HEIGHT = 8, 6


def view(name):
    return View(name, Path(f"/images/{name}.png"), np.eye(3), np.eye(4), WIDTH, HEIGHT)


def hits(ids, weights, pixels):
    return SimpleNamespace(
        gaussian_ids=torch.tensor(ids), weights=torch.tensor(weights), pixels=torch.tensor(pixels)
    )


def load_image(v):
    """A constant image whose value is the view's number + 1."""
    return torch.full((3, HEIGHT, WIDTH), float(v.name[1:]) + 1)


def describe(image, points):
    """Feature = (x, y, image value, 1): not unit length, so the registration must normalise it."""
    value = image[0, 0, 0].expand(points.shape[0], 1)
    return torch.cat([points, value, torch.ones_like(value)], dim=1)


def unit(v):
    n = math.sqrt(sum(x * x for x in v))
    return [x / n for x in v]


def test_gaussian_seen_in_three_views_by_hand():
    # Gaussian 0: weights 0.2 (view 0, pixel (3,1)), 0.5 (view 2, pixel (0,5)), 0.9 (view 3, pixel (7,0)).
    # Gaussian 1: only view 2 at pixel (4,2). View 1 sees nothing and must not be loaded.
    views = [view("v0"), view("v1"), view("v2"), view("v3")]
    sets = aggregate_hits(
        2,
        [
            (0, hits([0], [0.2], [1 * WIDTH + 3])),
            (2, hits([1, 0], [0.7, 0.5], [2 * WIDTH + 4, 5 * WIDTH + 0])),
            (3, hits([0], [0.9], [0 * WIDTH + 7])),
        ],
    )
    loaded, described = [], []

    def load(v):
        loaded.append(v.name)
        return load_image(v)

    def describe_recorded(image, points):
        described.append(points.tolist())
        return describe(image, points)

    z = register_descriptors(sets, describe_recorded, load, views)

    assert loaded == ["v0", "v2", "v3"]
    assert described == [[[3.5, 1.5]], [[0.5, 5.5], [4.5, 2.5]], [[7.5, 0.5]]]  # pixel centres, by Gaussian
    weights = [0.2, 0.5, 0.9]
    soft = [math.exp(w) / sum(math.exp(u) for u in weights) for w in weights]
    features = [unit([3.5, 1.5, 1, 1]), unit([0.5, 5.5, 3, 1]), unit([7.5, 0.5, 4, 1])]
    expected = unit([sum(s * f[d] for s, f in zip(soft, features, strict=True)) for d in range(4)])
    torch.testing.assert_close(z[0], torch.tensor(expected))
    torch.testing.assert_close(z[1], torch.tensor(unit([4.5, 2.5, 3, 1])))
    assert z.dtype == torch.float32 and z.shape == (2, 4)


def test_softmax_is_per_gaussian():
    sets = aggregate_hits(3, [(0, hits([0, 2], [0.1, 0.4], [0, 1])), (1, hits([0, 2], [0.3, 0.4], [2, 3]))])
    e1, e3 = math.exp(0.1), math.exp(0.3)
    torch.testing.assert_close(softmax_weights(sets), torch.tensor([e1 / (e1 + e3), e3 / (e1 + e3), 0.5, 0.5]))


def test_wrong_image_size_is_a_clear_error():
    sets = aggregate_hits(1, [(0, hits([0], [0.5], [3]))])
    with pytest.raises(InputFileError, match="v0.png.*working resolution"):
        register_descriptors(sets, describe, lambda v: torch.zeros(3, HEIGHT + 1, WIDTH), [view("v0")])


def test_centre_sampling_describes_each_view_at_the_projected_centre():
    """Two Gaussians seen in two views with their own K and pose: the describe points are K (R X + t) / z."""
    K0 = np.array([[4.0, 0, 4.0], [0, 4.0, 3.0], [0, 0, 1]])
    K1 = np.array([[2.0, 0, 3.5], [0, 3.0, 2.5], [0, 0, 1]])
    pose1 = np.eye(4)
    pose1[:3, :3] = [[0, -1, 0], [1, 0, 0], [0, 0, 1]]  # 90 degrees about z
    pose1[:3, 3] = [0.5, 0.0, 1.0]
    views = [View("v0", Path("/images/v0.png"), K0, np.eye(4), WIDTH, HEIGHT),
             View("v1", Path("/images/v1.png"), K1, pose1, WIDTH, HEIGHT)]
    means = torch.tensor([[0.25, -0.5, 2.0], [-1.0, 0.25, 1.0]], dtype=torch.float64)
    sets = aggregate_hits(2, [(0, hits([0, 1], [0.3, 0.6], [0, 1])), (1, hits([0], [0.8], [5]))])
    described = []

    def describe_recorded(image, points):
        described.append(points.tolist())
        return describe(image, points)

    z = register_descriptors(sets, describe_recorded, load_image, views, sample_at="centre", means=means)

    # View 0 (identity pose): (4*0.25/2 + 4, 4*-0.5/2 + 3) = (4.5, 2.0); (4*-1/1 + 4, 4*0.25/1 + 3) = (0, 4).
    # View 1: R X + t = (0.5 + 0.5, 0.25, 3.0) -> (2*1/3 + 3.5, 3*0.25/3 + 2.5) = (4.1667, 2.75).
    np.testing.assert_allclose(described[0], [[4.5, 2.0], [0.0, 4.0]], atol=1e-6)
    np.testing.assert_allclose(described[1], [[2 / 3 + 3.5, 2.75]], atol=1e-6)
    weights = [0.3, 0.8]
    soft = [math.exp(w) / sum(math.exp(u) for u in weights) for w in weights]
    features = [unit([4.5, 2.0, 1, 1]), unit([2 / 3 + 3.5, 2.75, 2, 1])]
    expected = unit([sum(s * f[d] for s, f in zip(soft, features, strict=True)) for d in range(4)])
    torch.testing.assert_close(z[0], torch.tensor(expected))
    with pytest.raises(ValueError, match="means"):
        register_descriptors(sets, describe, load_image, views, sample_at="centre")
    with pytest.raises(ValueError, match="sample_at"):
        register_descriptors(sets, describe, load_image, views, sample_at="corner")
