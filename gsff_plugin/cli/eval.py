"""``gsff eval``: score hloc-format results against ground truth (COLMAP model, 7Scenes pGT, Cambridge)."""

from __future__ import annotations

import argparse
from pathlib import Path

from .. import logger


def _threshold(text: str):
    from ..eval.metrics import parse_threshold

    try:
        return parse_threshold(text)
    except ValueError as error:
        raise argparse.ArgumentTypeError(str(error)) from None


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "eval",
        help="score localization results against ground truth",
        description="Median errors and recall of hloc-format results (name qw qx qy qz tx ty tz, "
        "world-to-camera) against ground truth. Several results files (one per scene) give a per-scene table "
        "and the average row.",
    )
    parser.add_argument(
        "--results",
        type=Path,
        nargs="+",
        required=True,
        metavar="FILE",
        help="results file(s), one per scene",
    )
    parser.add_argument(
        "--gt",
        type=Path,
        nargs="+",
        required=True,
        metavar="PATH",
        help="ground truth: one for all results files or one per results file (a COLMAP model "
        "folder, a 7Scenes pGT file or a Cambridge dataset_test.txt)",
    )
    parser.add_argument(
        "--names",
        nargs="+",
        metavar="NAME",
        help="scene labels, one per results file (default: the results file names)",
    )
    parser.add_argument(
        "--thresholds",
        type=_threshold,
        nargs="+",
        default=[],
        metavar="T",
        help="extra recall thresholds besides hloc's, e.g. 10cm,1deg 0.5m,5deg",
    )
    parser.add_argument("--json", type=Path, metavar="OUT", help="write the summary as JSON")
    parser.add_argument("--csv", type=Path, metavar="OUT", help="write per-query errors as CSV")
    parser.add_argument(
        "--plot",
        type=Path,
        metavar="OUT.png",
        help="write the trajectory plot(s) and OUT_cumulative.png (error curves)",
    )
    parser.set_defaults(func=run, add_settings=_formats)


def _formats(parser: argparse.ArgumentParser) -> None:
    """``--gt-format``, with the formats of ``eval.readers.GT_FORMATS``."""
    from ..eval.readers import GT_FORMATS

    parser.add_argument("--gt-format", choices=("auto", *GT_FORMATS), default="auto",
                        help="ground-truth format (default: recognised from the path)")


def _labels(args) -> list[str]:
    labels = args.names or [path.stem for path in args.results]
    if len(labels) != len(args.results):
        raise SystemExit(f"gsff eval: {len(labels)} --names for {len(args.results)} --results files")
    if len(set(labels)) != len(labels):
        raise SystemExit("gsff eval: two results files have the same name; label them with --names")
    return labels


def run(args) -> int:
    from ..eval import metrics, plots, readers, report

    if len(args.gt) not in (1, len(args.results)):
        raise SystemExit(
            f"gsff eval: give one --gt for all results files or one per file "
            f"({len(args.results)}), not {len(args.gt)}"
        )
    labels = _labels(args)
    gt_paths = args.gt * len(args.results) if len(args.gt) == 1 else args.gt
    gt_cache: dict[Path, dict] = {}
    estimates, errors, summaries = {}, {}, {}
    for label, results_path, gt_path in zip(labels, args.results, gt_paths, strict=True):
        if gt_path not in gt_cache:
            gt_cache[gt_path] = readers.read_gt(gt_path, args.gt_format)
        estimates[label] = readers.read_results(results_path)
        errors[label] = metrics.compute_errors(gt_cache[gt_path], estimates[label], label=label)
        summaries[label] = metrics.summarize(errors[label], args.thresholds)

    several = len(summaries) > 1
    average = metrics.average(summaries) if several else None
    if several:
        print(report.paper_row(summaries, average, label="median (cm/°)") + "\n")
    print(report.scenes_table(summaries, average))

    if args.json:
        report.write_json(
            {"scenes": summaries, "average": average} if several else summaries[labels[0]], args.json
        )
        logger.info("wrote %s", args.json)
    if args.csv:
        report.write_csv(errors, args.csv)
        logger.info("wrote %s", args.csv)
    if args.plot:
        for label, gt_path in zip(labels, gt_paths, strict=True):
            out = args.plot.with_name(f"{args.plot.stem}_{label}.png") if several else args.plot
            plots.plot_trajectory(gt_cache[gt_path], estimates[label], errors[label], out, title=label)
            logger.info("wrote %s", out)
        curves = args.plot.with_name(f"{args.plot.stem}_cumulative.png")
        plots.plot_cumulative(errors, curves)
        logger.info("wrote %s", curves)
    return 0
