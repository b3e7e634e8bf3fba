"""Query-by-query comparison of two methods on the same queries: wins, losses and the sign test.

A query a method did not localize counts as an infinite error, so it loses against any pose; ties (equal errors,
both failed included) are left out of the test, as the sign test does.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


def sign_test(wins: int, losses: int) -> float:
    """Two-sided exact sign test: the probability, under a fair coin, of a split at least as uneven as
    ``wins : losses`` (1.0 when both are 0)."""
    num, low = wins + losses, min(wins, losses)
    if num == 0:
        return 1.0
    tail = sum(math.comb(num, k) for k in range(low + 1)) / 2.0**num
    return min(1.0, 2.0 * tail)


@dataclass(frozen=True)
class PairedComparison:
    """``errors_b`` against ``errors_a`` over the same queries: ``wins`` where b is lower, ``losses`` where it is
    higher, the sign test's ``p_value`` and the median per-query log ratio b / a over the queries both localized."""

    wins: int
    losses: int
    p_value: float
    median_log_ratio: float

    def line(self, label_b: str, label_a: str, what: str = "translation error") -> str:
        """One sentence: '{b} against {a} ({n} queries): lower {what} on W, higher on L (sign test p = ...)'."""
        return (f"{label_b} against {label_a}: lower {what} on {self.wins}, higher on {self.losses} "
                f"(sign test p = {self.p_value:.3g}); median per-query log ratio {self.median_log_ratio:+.3f}")


def compare_paired(errors_a, errors_b) -> PairedComparison:
    """Compare two (N,) arrays of per-query errors (inf = not localized), query by query."""
    a, b = np.asarray(errors_a, dtype=np.float64), np.asarray(errors_b, dtype=np.float64)
    if a.shape != b.shape or a.ndim != 1:
        raise ValueError(f"compare_paired: errors of shapes {a.shape} and {b.shape}; give one error per query each")
    wins, losses = int((b < a).sum()), int((b > a).sum())
    both = np.isfinite(a) & np.isfinite(b) & (a > 0) & (b > 0)
    ratio = float(np.median(np.log(b[both] / a[both]))) if both.any() else float("nan")
    return PairedComparison(wins, losses, sign_test(wins, losses), ratio)
