"""Initial Gaussians from points3D, against a hand case and a brute-force kNN."""

import math

import numpy as np
import pytest
import torch
from gsff_plugin.adapters import gaussians_from_points3d

from gsff_plugin.errors import InputFileError


def test_hand_case():
    xyz = np.array([[0.0, 0, 0], [1, 0, 0], [0, 2, 0], [0, 0, 3]])
    rgb = np.array([[255, 0, 51], [0, 0, 0], [255, 255, 255], [128, 128, 128]], dtype=np.uint8)
    gaussians = gaussians_from_points3d(xyz, rgb, k=2, opacity=0.1).validate()
    s5, s10, s13 = math.sqrt(5), math.sqrt(10), math.sqrt(13)
    # two nearest other points: p0 -> 1, 2; p1 -> 1, sqrt5; p2 -> 2, sqrt5; p3 -> 3, sqrt10
    expected = torch.tensor([1.5, (1 + s5) / 2, (2 + s5) / 2, (3 + s10) / 2])
    assert s13 > s10  # p3's third neighbour is not used
    assert torch.allclose(gaussians.scales, expected[:, None].expand(4, 3), rtol=1e-6)
    assert torch.equal(gaussians.means, torch.from_numpy(xyz).float())
    assert torch.equal(gaussians.quats, torch.tensor([[1.0, 0, 0, 0]]).expand(4, 4))
    assert torch.allclose(gaussians.opacity_logits, torch.full((4,), math.log(1 / 9)))
    assert torch.allclose(gaussians.opacities, torch.full((4,), 0.1))
    # DC = (rgb / 255 - 0.5) / SH_C0 with SH_C0 = 1 / (2 sqrt(pi)): 255 -> sqrt(pi), 0 -> -sqrt(pi)
    sp = math.sqrt(math.pi)
    assert gaussians.sh.shape == (4, 1, 3)
    assert torch.allclose(gaussians.sh[0, 0], torch.tensor([sp, -sp, -0.6 * sp]), rtol=1e-6)
    assert torch.allclose(gaussians.rgb, torch.from_numpy(rgb).float() / 255, atol=1e-6)
    assert torch.allclose(gaussians_from_points3d(xyz, rgb).opacity_logits, torch.zeros(4))


def test_duplicates_and_tiny_inputs():
    xyz = np.array([[1.0, 1, 1], [1, 1, 1], [4, 5, 1]])
    gaussians = gaussians_from_points3d(xyz, np.zeros((3, 3), np.uint8), k=1).validate()
    assert torch.isfinite(gaussians.log_scales).all()
    assert float(gaussians.scales[0, 0]) == pytest.approx(5e-7, rel=1e-3)  # floor: 1e-7 of the diagonal 5
    assert float(gaussians.scales[2, 0]) == pytest.approx(5.0)
    two = gaussians_from_points3d(xyz[1:], np.zeros((2, 3), np.uint8), k=3)  # k capped at N - 1
    assert torch.allclose(two.scales, torch.full((2, 3), 5.0))
    with pytest.raises(InputFileError, match="at least 2 points"):
        gaussians_from_points3d(xyz[:1], np.zeros((1, 3), np.uint8))


def test_scales_against_brute_force():
    # random points with exact duplicates: the mean distance to the 3 nearest other points, by numpy
    rng = np.random.default_rng(0)
    xyz = rng.normal(size=(300, 3))
    xyz[:20] = xyz[20:40]
    gaussians = gaussians_from_points3d(xyz, np.zeros((300, 3), np.uint8), k=3)
    distances = np.linalg.norm(xyz[:, None] - xyz[None], axis=2)
    np.fill_diagonal(distances, np.inf)
    expected = np.sort(distances, axis=1)[:, :3].mean(axis=1)
    floor = 1e-7 * np.linalg.norm(xyz.max(0) - xyz.min(0))
    np.testing.assert_allclose(gaussians.scales[:, 0].double().numpy(), np.maximum(expected, floor), rtol=1e-6)
