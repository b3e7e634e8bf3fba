"""The three-cornered hat and the win probability against draws with known errors and a closed form."""

import math

import numpy as np
import pytest
from gsff_plugin.eval.noise import three_cornered_hat, win_probability


def _estimates(rms, num_queries=40000, seed=0):
    """True centres and three noisy copies whose 3D errors have the rms values ``rms`` (gt, a, b)."""
    rng = np.random.default_rng(seed)
    truth = rng.uniform(-5, 5, size=(num_queries, 3))
    return [truth + rng.normal(size=truth.shape) * value / math.sqrt(3) for value in rms]


@pytest.mark.parametrize("robust", [True, False])
@pytest.mark.parametrize("rms", [(0.007, 0.005, 0.007), (0.0, 0.01, 0.002), (0.02, 0.0, 0.0)])
def test_hat_recovers_each_estimates_own_error(rms, robust):
    hat = three_cornered_hat(*_estimates(rms), robust=robust)
    assert hat.num_queries == 40000
    for value, expected in ((hat.rms_gt, rms[0]), (hat.rms_a, rms[1]), (hat.rms_b, rms[2])):
        # 40k draws of a 3-dof squared norm: the variance is known to ~1 %; 0 stays near 0 in the sqrt
        assert value == pytest.approx(expected, rel=0.03, abs=0.1 * max(rms))
    assert hat.distance_gt_a == pytest.approx(math.hypot(rms[0], rms[1]), rel=0.02)
    assert hat.distance_a_b == pytest.approx(math.hypot(rms[1], rms[2]), rel=0.02)


def test_robust_hat_is_not_decided_by_a_few_wrong_poses():
    gt, a, b = _estimates((0.007, 0.005, 0.007))
    a[:400] += 0.5  # 1 % of A's poses 50 times its rms off
    robust, plain = three_cornered_hat(gt, a, b), three_cornered_hat(gt, a, b, robust=False)
    assert robust.rms_gt == pytest.approx(0.007, rel=0.05)
    assert robust.rms_a == pytest.approx(0.005, rel=0.1)
    assert plain.rms_a > 0.04


def test_hat_counts_shared_error_as_the_ground_truths():
    """A and B sharing an error: the hat gives it to the ground truth (the docstring's upper bound)."""
    gt, a, b = _estimates((0.004, 0.004, 0.004))
    shared = np.random.default_rng(1).normal(size=a.shape) * 0.005 / math.sqrt(3)
    hat = three_cornered_hat(gt, a + shared, b + shared)
    assert hat.rms_gt == pytest.approx(math.hypot(0.004, 0.005), rel=0.03)
    assert hat.rms_a == pytest.approx(0.004, rel=0.05)


def test_hat_rejects_mismatched_input():
    with pytest.raises(ValueError, match="same N"):
        three_cornered_hat(np.zeros((3, 3)), np.zeros((3, 3)), np.zeros((4, 3)))
    with pytest.raises(ValueError, match="at least 2"):
        three_cornered_hat(np.zeros((1, 3)), np.zeros((1, 3)), np.zeros((1, 3)))


def _closed_form_win_rate(ratio: float) -> float:
    """P(|a| < |b|) for isotropic 3D Gaussians with rms(b) / rms(a) = ratio: the F(3, 3) distribution's CDF at
    ratio^2, a regularised incomplete beta function I_x(3/2, 3/2) with x = ratio^2 / (1 + ratio^2)."""
    x = ratio**2 / (1 + ratio**2)
    return 2 / math.pi * (math.asin(math.sqrt(x)) - (1 - 2 * x) * math.sqrt(x * (1 - x)))


@pytest.mark.parametrize("ratio", [1.0, 1.7, 3.0])
def test_win_probability_against_the_f_distribution(ratio):
    """With an exact ground truth the per-query win rate is the F(3, 3) CDF and the wins are binomial."""
    num_queries, min_wins = 13, 9
    p, p_enough = win_probability(0.0, 0.004, 0.004 * ratio, num_queries, min_wins, trials=40000, seed=3)
    expected = _closed_form_win_rate(ratio)
    assert p == pytest.approx(expected, abs=0.005)
    binomial_tail = sum(math.comb(num_queries, k) * expected**k * (1 - expected) ** (num_queries - k)
                        for k in range(min_wins, num_queries + 1))
    assert p_enough == pytest.approx(binomial_tail, abs=0.01)


def test_win_probability_of_a_perfect_localizer_is_capped_by_the_ground_truth():
    """A perfect A against a B as good as the ground truth wins most queries, far from all of them."""
    p_exact_gt, _ = win_probability(0.0, 0.0, 0.007, 13, 9, trials=20000)
    p_noisy_gt, p_enough = win_probability(0.007, 0.0, 0.007, 13, 9, trials=20000)
    assert p_exact_gt == 1.0
    assert 0.7 < p_noisy_gt < 0.85
    assert p_enough < 0.95


def test_win_probability_rejects_bad_arguments():
    with pytest.raises(ValueError):
        win_probability(-1.0, 0.0, 0.0, 13, 9)
    with pytest.raises(ValueError):
        win_probability(0.0, 0.0, 0.0, 0, 9)
