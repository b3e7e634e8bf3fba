"""SplitGS-Loc's mixture-of-Gaussians splitting (paper Sec. "Mixture-of-Gaussians-based splitting", App. A).

Each Gaussian N(mu, R S S^T R^T) becomes three children along its major axis e (the axis of its largest
scale s): means mu - beta s R e, mu, mu + beta s R e; every child takes the standard deviation
sqrt(1 - beta^2/3) s along e and keeps the other two scales, the rotation and the SH; the opacities are
lambda * alpha with lambda = 1/6, 2/3, 1/6. This matches the mixture's moments up to the fourth to the
parent's along e (and its full covariance), for any beta in (0, sqrt 3).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch

from ..errors import InvalidConfigError
from ..gaussians import Gaussians

SIDE_WEIGHT = 1.0 / 6.0
CENTRE_WEIGHT = 2.0 / 3.0
MAX_BETA = math.sqrt(3.0)


def check_beta(beta: float) -> float:
    """``beta`` as a float if it lies in the open interval (0, sqrt 3), else InvalidConfigError."""
    beta = float(beta)
    if not 0.0 < beta < MAX_BETA:
        raise InvalidConfigError(
            f"beta = {beta} is outside (0, sqrt 3 = {MAX_BETA:.4f}): the children's variance "
            "(1 - beta^2/3) s^2 must be positive; use a value such as the paper's 1.4"
        )
    return beta


@dataclass(frozen=True)
class SplitSettings:
    """The split stage's settings (SplitGS-Loc only)."""

    beta: float = field(default=1.4, metadata={
        "help": "side offset of the split children in major-axis scales, in (0, sqrt 3)"})

    def __post_init__(self) -> None:
        check_beta(self.beta)


def split_gaussians(gaussians: Gaussians, beta: float = 1.4) -> tuple[Gaussians, torch.Tensor]:
    """Split every Gaussian into three children along its major axis.

    Returns ``(children, parent_ids)``: ``3N`` Gaussians where rows ``3n, 3n+1, 3n+2`` are the minus, centre
    and plus children of parent ``n``, and ``parent_ids (3N,) int64`` (``= row // 3``), on the input's device.
    """
    beta = check_beta(beta)
    n = len(gaussians)
    device = gaussians.device
    axis = gaussians.log_scales.argmax(dim=1)  # (N,) index of the major axis
    rows = torch.arange(n, device=device)
    major_log_scale = gaussians.log_scales[rows, axis]
    direction = gaussians.rotations[rows, :, axis]  # (N,3) R e: the column of R for the major axis
    offset = direction * (beta * torch.exp(major_log_scale))[:, None]

    means = torch.stack([gaussians.means - offset, gaussians.means, gaussians.means + offset], dim=1)
    means = means.reshape(3 * n, 3)

    log_scales = gaussians.log_scales.clone()
    log_scales[rows, axis] = major_log_scale + 0.5 * math.log1p(-beta * beta / 3.0)

    # logit(lambda sigmoid(x)) = log(lambda) + logsigmoid(x) - log(1 - lambda sigmoid(x)), stable for any x.
    log_alpha = torch.nn.functional.logsigmoid(gaussians.opacity_logits)
    alpha = torch.sigmoid(gaussians.opacity_logits)
    side = math.log(SIDE_WEIGHT) + log_alpha - torch.log1p(-SIDE_WEIGHT * alpha)
    centre = math.log(CENTRE_WEIGHT) + log_alpha - torch.log1p(-CENTRE_WEIGHT * alpha)
    opacity_logits = torch.stack([side, centre, side], dim=1).reshape(3 * n)

    children = Gaussians(
        means=means,
        quats=_repeat3(gaussians.quats),
        log_scales=_repeat3(log_scales),
        opacity_logits=opacity_logits,
        sh=_repeat3(gaussians.sh),
    )
    parent_ids = torch.arange(n, device=device).repeat_interleave(3)
    return children, parent_ids


def _repeat3(values: torch.Tensor) -> torch.Tensor:
    """Each row three times in a row: (N, ...) -> (3N, ...)."""
    n, rest = values.shape[0], values.shape[1:]
    return values.unsqueeze(1).expand(n, 3, *rest).reshape(3 * n, *rest)
