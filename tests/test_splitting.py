import math

import pytest
import torch

from gsff_plugin.build.split import split_gaussians
from gsff_plugin.gaussians import Gaussians


def random_gaussians(num: int, seed: int = 0, dtype=torch.float64) -> Gaussians:
    generator = torch.Generator().manual_seed(seed)
    return Gaussians(
        means=torch.randn(num, 3, generator=generator, dtype=dtype) * 5,
        quats=torch.randn(num, 4, generator=generator, dtype=dtype),
        log_scales=torch.randn(num, 3, generator=generator, dtype=dtype) - 1.0,
        opacity_logits=torch.randn(num, generator=generator, dtype=dtype) * 3,
        sh=torch.randn(num, 16, 3, generator=generator, dtype=dtype),
    )


def mixture_weights(parents: Gaussians, children: Gaussians) -> torch.Tensor:
    """(N,3) lambda_k = child opacity / parent opacity."""
    return children.opacities.reshape(-1, 3) / parents.opacities[:, None]


@pytest.mark.parametrize("beta", [0.3, 1.0, 1.4, 1.7])
def test_moments_along_major_axis_match_parent(beta):
    parents = random_gaussians(200)
    children, _ = split_gaussians(parents, beta)
    # Major axis of each parent in world coordinates, from the parent's own covariance (independent oracle).
    eigenvalues, eigenvectors = torch.linalg.eigh(parents.covariances)
    direction = eigenvectors[:, :, -1]  # (N,3) largest eigenvalue's eigenvector
    parent_var = eigenvalues[:, -1]
    lam = mixture_weights(parents, children)
    offsets = children.means.reshape(-1, 3, 3) - parents.means[:, None, :]
    m = (offsets * direction[:, None, :]).sum(-1)  # (N,3) child means along the axis
    v = torch.einsum("ni,nkij,nj->nk", direction, children.covariances.reshape(-1, 3, 3, 3), direction)
    second = (lam * (v + m**2)).sum(1)
    fourth = (lam * (3 * v**2 + 6 * v * m**2 + m**4)).sum(1)
    first = (lam * m).sum(1)
    third = (lam * (m**3 + 3 * m * v)).sum(1)
    torch.testing.assert_close(second, parent_var, rtol=1e-10, atol=0)
    torch.testing.assert_close(fourth, 3 * parent_var**2, rtol=1e-10, atol=0)
    assert first.abs().max() < 1e-10 * parent_var.sqrt().max()
    assert third.abs().max() < 1e-10 * (parent_var**1.5).max()


def test_mixture_covariance_and_mean_equal_parent():
    parents = random_gaussians(300, seed=1)
    children, _ = split_gaussians(parents, 1.4)
    lam = mixture_weights(parents, children)
    child_means = children.means.reshape(-1, 3, 3)
    mean = (lam[..., None] * child_means).sum(1)
    torch.testing.assert_close(mean, parents.means, rtol=0, atol=1e-12)
    d = child_means - parents.means[:, None, :]
    child_covs = children.covariances.reshape(-1, 3, 3, 3)
    mixture_cov = (lam[..., None, None] * (child_covs + d[..., :, None] * d[..., None, :])).sum(1)
    torch.testing.assert_close(mixture_cov, parents.covariances, rtol=1e-10, atol=1e-14)


def test_weights_and_unchanged_fields():
    parents = random_gaussians(50, seed=2)
    # near-1 and near-0 opacities must stay exact too
    parents.opacity_logits[:2] = torch.tensor([25.0, -25.0], dtype=torch.float64)
    children, parent_ids = split_gaussians(parents)
    lam = mixture_weights(parents, children)
    expected = torch.tensor([1 / 6, 2 / 3, 1 / 6], dtype=torch.float64).expand_as(lam)
    torch.testing.assert_close(lam, expected, rtol=1e-12, atol=0)
    assert torch.equal(parent_ids, torch.arange(50).repeat_interleave(3))
    assert torch.equal(children.quats, parents.quats.repeat_interleave(3, 0))
    assert torch.equal(children.sh, parents.sh.repeat_interleave(3, 0))


def test_hand_case_row_order_and_major_axis():
    # Identity rotation, largest scale along y: children sit at mu -/+ beta * s_y * (0,1,0) in rows 0, 1, 2.
    parent = Gaussians(
        means=torch.tensor([[1.0, 2.0, 3.0]]),
        quats=torch.tensor([[1.0, 0.0, 0.0, 0.0]]),
        log_scales=torch.log(torch.tensor([[0.1, 0.5, 0.2]])),
        opacity_logits=torch.tensor([0.0]),
        sh=torch.zeros(1, 1, 3),
    )
    children, _ = split_gaussians(parent, 1.4)
    expected_means = torch.tensor([[1.0, 2.0 - 0.7, 3.0], [1.0, 2.0, 3.0], [1.0, 2.0 + 0.7, 3.0]])
    torch.testing.assert_close(children.means, expected_means)
    expected_scales = torch.tensor([0.1, 0.5 * math.sqrt(1 - 1.4**2 / 3), 0.2]).expand(3, 3)
    torch.testing.assert_close(children.scales, expected_scales)
    torch.testing.assert_close(children.opacities, torch.tensor([0.5 / 6, 0.5 * 2 / 3, 0.5 / 6]))


def test_rotated_major_axis_and_dtype_kept():
    # 90 degrees about z maps the Gaussian's x axis (its largest scale) to world y.
    half = math.sqrt(0.5)
    parent = Gaussians(
        means=torch.zeros(1, 3, dtype=torch.float32),
        quats=torch.tensor([[half, 0.0, 0.0, half]]),
        log_scales=torch.log(torch.tensor([[2.0, 0.5, 0.5]])),
        opacity_logits=torch.tensor([1.0]),
        sh=torch.zeros(1, 4, 3),
    )
    children, _ = split_gaussians(parent, 1.0)
    torch.testing.assert_close(children.means[0], torch.tensor([0.0, -2.0, 0.0]), atol=1e-6, rtol=0)
    torch.testing.assert_close(children.means[2], torch.tensor([0.0, 2.0, 0.0]), atol=1e-6, rtol=0)
    assert children.means.dtype == torch.float32 and len(children) == 3


@pytest.mark.parametrize("beta", [0.0, -0.5, math.sqrt(3.0), 2.0, float("nan")])
def test_beta_outside_range_is_an_error(beta):
    with pytest.raises(ValueError, match="beta"):
        split_gaussians(random_gaussians(3), beta)


def test_empty_input():
    children, parent_ids = split_gaussians(random_gaussians(0))
    assert len(children) == 0 and parent_ids.shape == (0,)
