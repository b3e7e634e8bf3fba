"""How much of a pose error is the ground truth's own: the three-cornered hat over camera centres.

Two localizations A and B of the same queries and the ground truth G are three estimates of each camera centre.
If their errors against the unknown true centres are independent and zero-mean, the mean squared distances
between them add up: ``E|A-G|^2 = s_A + s_G``, ``E|B-G|^2 = s_B + s_G``, ``E|A-B|^2 = s_A + s_B``,
``s_X`` being X's mean squared 3D error. Solving the three gives each one's own error, the ground truth's
included (the "three-cornered hat" of clock comparisons). Errors A and B share (the same query image, the same
features, a hard query misleading both the same way) make ``E|A-B|^2`` smaller and the ground truth's share
larger: read ``rms_gt`` as an upper bound.
By default (``robust``) each mean squared distance is estimated from the median squared distance as a Gaussian's
(``|X-Y|^2`` is then ``E|X-Y|^2 / 3`` times a chi-square of 3 degrees of freedom, for isotropic errors), so that
the few queries whose pose is far off (a wrong pose, a failed refinement) do not decide it.

``win_probability`` then says what a per-query comparison against G can decide: how often A's error against G
is below B's, and how likely at least ``min_wins`` of ``num_queries`` such wins are, for errors with those rms
values. Units are the model's (camera centres as the files give them); rms values are of the 3D error.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

CHI2_3_MEDIAN = 2.365973884375338
"""Median of a chi-square variable of 3 degrees of freedom (mean 3)."""
TRIALS_PER_BLOCK = 8192
"""Monte Carlo trials drawn at once (``TRIALS_PER_BLOCK * num_queries * 9`` floats)."""


@dataclass(frozen=True)
class HatEstimate:
    """The three-cornered hat over ``num_queries`` camera centres, in model units.

    ``distance_gt_a``, ``distance_gt_b``, ``distance_a_b``: rms distances between the estimates;
    ``variance_gt``, ``variance_a``, ``variance_b``: the mean squared 3D errors they imply (a negative one means
    the assumptions do not hold for that set, or the queries are too few); ``rms_*``: their square roots, 0
    where negative.
    """

    num_queries: int
    distance_gt_a: float
    distance_gt_b: float
    distance_a_b: float
    variance_gt: float
    variance_a: float
    variance_b: float

    @property
    def rms_gt(self) -> float:
        return float(np.sqrt(max(self.variance_gt, 0.0)))

    @property
    def rms_a(self) -> float:
        return float(np.sqrt(max(self.variance_a, 0.0)))

    @property
    def rms_b(self) -> float:
        return float(np.sqrt(max(self.variance_b, 0.0)))


def three_cornered_hat(gt_centres: np.ndarray, a_centres: np.ndarray, b_centres: np.ndarray,
                       robust: bool = True) -> HatEstimate:
    """The hat of three ``(N, 3)`` arrays of camera centres of the same N queries, row by row; ``robust``: mean
    squared distances from the median ones (module docstring), else the plain means."""
    centres = [np.asarray(c, dtype=np.float64) for c in (gt_centres, a_centres, b_centres)]
    if any(c.ndim != 2 or c.shape[1] != 3 for c in centres) or len({len(c) for c in centres}) != 1:
        raise ValueError(f"expected three (N, 3) arrays of the same N, got {[c.shape for c in centres]}")
    if len(centres[0]) < 2:
        raise ValueError(f"the hat needs at least 2 queries, got {len(centres[0])}")
    gt, a, b = centres
    squared = [np.sum((x - y) ** 2, axis=1) for x, y in ((gt, a), (gt, b), (a, b))]
    gt_a, gt_b, a_b = (float(np.median(d) * 3 / CHI2_3_MEDIAN if robust else np.mean(d)) for d in squared)
    return HatEstimate(
        num_queries=len(gt), distance_gt_a=np.sqrt(gt_a), distance_gt_b=np.sqrt(gt_b), distance_a_b=np.sqrt(a_b),
        variance_gt=(gt_a + gt_b - a_b) / 2, variance_a=(gt_a + a_b - gt_b) / 2, variance_b=(gt_b + a_b - gt_a) / 2,
    )


def win_probability(rms_gt: float, rms_a: float, rms_b: float, num_queries: int, min_wins: int,
                    trials: int = 100_000, seed: int = 0) -> tuple[float, float]:
    """``(p, p_enough)``: the chance that A's centre error against the ground truth is below B's on one query,
    and that it is on at least ``min_wins`` of ``num_queries``, when the true centres are offset by independent
    isotropic Gaussian errors of 3D rms ``rms_gt``, ``rms_a``, ``rms_b`` (Monte Carlo over ``trials`` sets of
    ``num_queries`` queries, seeded)."""
    if min(rms_gt, rms_a, rms_b) < 0 or num_queries < 1 or trials < 1:
        raise ValueError("rms values must be >= 0, num_queries and trials >= 1")
    rng = np.random.default_rng(seed)
    scale = np.array([rms_gt, rms_a, rms_b]) / np.sqrt(3)  # per axis
    wins_per_query, enough = 0, 0
    for start in range(0, trials, TRIALS_PER_BLOCK):
        count = min(TRIALS_PER_BLOCK, trials - start)
        gt, a, b = rng.normal(size=(3, count, num_queries, 3)) * scale[:, None, None, None]
        wins = np.linalg.norm(a - gt, axis=2) < np.linalg.norm(b - gt, axis=2)
        wins_per_query += int(wins.sum())
        enough += int((wins.sum(axis=1) >= min_wins).sum())
    return wins_per_query / (trials * num_queries), enough / trials
