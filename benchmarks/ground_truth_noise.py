"""How much of two localizations' errors is the ground truth's own, and what their query-by-query count can decide.

Reads two hloc results files A and B of the same queries and the ground truth, takes the queries all three
hold (minus ``--exclude``), and prints the three-cornered hat over the camera centres
(``gsff_plugin.eval.noise``): the rms distances between A, B and the ground truth, the rms error of each that
they imply, and, for errors of those sizes, how often A should have the lower error against the ground truth
and how likely at least ``--min-wins`` of the queries are, beside what a perfect A would get. Error that A and
B share (the same hard query misleading both) counts as the ground truth's: on a synthetic scene with exact
ground truth two DISK localizations gave it 2 cm (docs/RESULTS.md). Distances are printed in cm (0.01 model
units, the unit of docs/RESULTS.md).

    python -m benchmarks.ground_truth_noise --gt ../shared/data/real/snowmiku_colmap/sparse \\
        --a split=RESULTS_A.txt --b sfm=RESULTS_B.txt [--exclude NAME] [--min-wins 9]

Its smallest setting is its inputs' size with ``--trials 1000`` (``tests/test_benchmarks.py`` makes the three
files).
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np
from gsff_plugin.eval.metrics import camera_centers
from gsff_plugin.eval.noise import three_cornered_hat, win_probability
from gsff_plugin.eval.readers import read_gt, read_results

CM = 100.0
"""Printed distances: model units x 100 (cm for the snowmiku models, whose unit is the metre)."""
TARGET_RATE = 9 / 13
"""Default ``--min-wins`` as a share of the queries: the 9 of 13 that docs/RESULTS.md's snowmiku target asks."""


def labelled(text: str) -> tuple[str, Path]:
    label, _, path = text.partition("=")
    if not label or not path:
        raise argparse.ArgumentTypeError(f"expected LABEL=RESULTS, got {text!r}")
    return label, Path(path)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--gt", type=Path, required=True, help="ground truth (any format gsff eval reads)")
    parser.add_argument("--gt-format", default="auto", help="auto, colmap, pgt, cambridge or hloc")
    parser.add_argument("--a", type=labelled, required=True, help="LABEL=RESULTS of the first localization")
    parser.add_argument("--b", type=labelled, required=True, help="LABEL=RESULTS of the second localization")
    parser.add_argument("--exclude", action="append", default=[], help="a query name to leave out (repeat)")
    parser.add_argument("--min-wins", type=int, help="wins of A to ask about (default: 9 of 13 as a share)")
    parser.add_argument("--plain", action="store_true",
                        help="mean squared distances instead of the median-based (robust) estimate")
    parser.add_argument("--trials", type=int, default=100_000, help="Monte Carlo trials")
    args = parser.parse_args()

    gt = read_gt(args.gt, args.gt_format)
    (label_a, path_a), (label_b, path_b) = args.a, args.b
    a, b = read_results(path_a), read_results(path_b)
    names = sorted(set(gt) & set(a) & set(b) - set(args.exclude))
    left_out = sorted((set(a) | set(b)) - set(names))
    if len(names) < 2:
        raise SystemExit(f"only {len(names)} queries are in the ground truth and both results files")
    centres = [camera_centers(np.stack([poses[n] for n in names])) for poses in (gt, a, b)]
    hat = three_cornered_hat(*centres, robust=not args.plain)
    errors_a = np.linalg.norm(centres[1] - centres[0], axis=1)
    errors_b = np.linalg.norm(centres[2] - centres[0], axis=1)
    min_wins = args.min_wins if args.min_wins is not None else math.ceil(TARGET_RATE * len(names))

    print(f"{len(names)} queries" + (f" ({len(left_out)} left out: {', '.join(left_out)})" if left_out else ""))
    how = "means" if args.plain else "from the medians"
    print(f"rms distance cm ({how}): ground truth - {label_a} {CM * hat.distance_gt_a:.3f}, ground truth - {label_b} "
          f"{CM * hat.distance_gt_b:.3f}, {label_a} - {label_b} {CM * hat.distance_a_b:.3f}")
    print(f"implied rms error cm: ground truth {CM * hat.rms_gt:.3f}, {label_a} {CM * hat.rms_a:.3f}, "
          f"{label_b} {CM * hat.rms_b:.3f} (variances x1e4: {CM**2 * hat.variance_gt:.3f}, "
          f"{CM**2 * hat.variance_a:.3f}, {CM**2 * hat.variance_b:.3f}); error {label_a} and {label_b} share counts "
          "as the ground truth's: its figure is an upper bound")
    print(f"measured: median centre error cm {label_a} {CM * np.median(errors_a):.3f}, {label_b} "
          f"{CM * np.median(errors_b):.3f}; {label_a} lower on {int((errors_a < errors_b).sum())} of {len(names)}")
    for what, rms_a in ((label_a, hat.rms_a), (f"a perfect {label_a}", 0.0)):
        rate, enough = win_probability(hat.rms_gt, rms_a, hat.rms_b, len(names), min_wins, trials=args.trials)
        print(f"expected for {what} (rms {CM * rms_a:.3f} cm): lower than {label_b} on {100 * rate:.1f} % of "
              f"queries, on at least {min_wins} of {len(names)} with probability {enough:.2f}")


if __name__ == "__main__":
    main()
