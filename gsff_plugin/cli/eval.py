"""``gsff eval``: score hloc-format results against ground truth (COLMAP model, 7Scenes pGT, Cambridge)."""

from __future__ import annotations

import argparse
from pathlib import Path

from .. import logger

INPUTS = {"results": "results file", "gt": "ground truth", "queries": "query list"}
"""The input settings of ``gsff eval``, as its messages name them."""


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
        "world-to-camera; numeric columns after the pose, as DSAC* and ACE write, are ignored) against ground "
        "truth. A result named by the end of one ground-truth name (hloc's base names) is matched to it. Several "
        "results files (one per scene) give a per-scene table and the average row.",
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
    parser.add_argument(
        "--queries",
        type=Path,
        nargs="+",
        metavar="LIST",
        help="score only these queries: an hloc query list (name MODEL w h params...) or one name a line; one for "
        "all results files or one per file. Listed queries without a result count as failures, other ground "
        "truth is ignored (default: every pose of the ground truth, which for a COLMAP model includes the "
        "training views)",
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
    from ..errors import InvalidConfigError

    labels = args.names or [path.stem for path in args.results]
    if len(labels) != len(args.results):
        raise InvalidConfigError(f"gsff eval: {len(labels)} --names for {len(args.results)} --results files")
    if len(set(labels)) != len(labels):
        raise InvalidConfigError("gsff eval: two results files have the same name; label them with --names")
    return labels


def _per_results(paths: list[Path] | None, option: str, count: int) -> list[Path | None]:
    """``paths`` repeated for each of ``count`` results files (one given) or as given (one per file)."""
    from ..errors import InvalidConfigError

    if paths is None:
        return [None] * count
    if len(paths) not in (1, count):
        raise InvalidConfigError(
            f"gsff eval: give one {option} for all results files or one per file ({count}), not {len(paths)}"
        )
    return paths * count if len(paths) == 1 else list(paths)


def _plot_paths(plot: Path, labels: list[str]) -> dict[str, Path]:
    """``{label: trajectory plot}`` and ``{"": cumulative curves}`` written for ``--plot``."""
    several = len(labels) > 1
    paths = {label: plot.with_name(f"{plot.stem}_{label}.png") if several else plot for label in labels}
    paths[""] = plot.with_name(f"{plot.stem}_cumulative.png")
    return paths


def _check_outputs(args, labels: list[str]) -> None:
    """Every output differs from every input and can be written, before anything is read."""
    from ..adapters.outputs import check_output_files

    outputs = [(f"--{option}", getattr(args, option)) for option in ("json", "csv") if getattr(args, option)]
    if args.plot:
        outputs += [("--plot", path) for path in _plot_paths(args.plot, labels).values()]
    inputs = [(f"{what} (--{option})", path) for option, what in INPUTS.items() for path in getattr(args, option) or []]
    check_output_files(outputs, inputs)


def _scored_gt(readers, gt: dict, gt_path: Path, queries_path: Path | None) -> dict:
    """The ground truth to score: the listed queries' poses (all must have one), else every pose."""
    from ..errors import NameMismatchError

    if queries_path is None:
        return gt
    names = readers.read_query_names(queries_path)
    missing = [name for name in names if name not in gt]
    if missing:
        raise NameMismatchError(
            f"{queries_path}: {len(missing)} of the {len(names)} listed queries have no pose in the ground truth "
            f"{gt_path} (e.g. {missing[0]!r}); give the ground truth of these queries"
        )
    return {name: gt[name] for name in names}


def run(args) -> int:
    from ..errors import InputFileError
    from ..eval import metrics, plots, readers, report

    count = len(args.results)
    gt_paths = _per_results(args.gt, "--gt", count)
    query_paths = _per_results(args.queries, "--queries", count)
    labels = _labels(args)
    _check_outputs(args, labels)
    gt_cache: dict[Path, tuple[dict, str]] = {}
    warned: set[Path] = set()  # COLMAP models scored whole, warned about once
    scored, estimates, errors, summaries = {}, {}, {}, {}
    for label, results_path, gt_path, queries_path in zip(labels, args.results, gt_paths, query_paths, strict=True):
        if gt_path not in gt_cache:
            gt_format = readers.detect_gt_format(gt_path) if args.gt_format == "auto" else args.gt_format
            gt_cache[gt_path] = readers.read_gt(gt_path, gt_format), gt_format
        gt, gt_format = gt_cache[gt_path]
        found = readers.read_results(results_path)
        if queries_path is None and gt_format == "colmap":
            if not found:
                raise InputFileError(
                    f"{results_path}: holds no pose, and the COLMAP model {gt_path} does not tell the queries; "
                    "pass --queries LIST to score them all as not localized"
                )
            if gt_path not in warned:
                logger.warning(
                    "%s: scoring all %d registered images of this COLMAP model, training views included; pass "
                    "--queries LIST to score only the queries",
                    gt_path,
                    len(gt),
                )
                warned.add(gt_path)
        scored[label] = _scored_gt(readers, gt, gt_path, queries_path)
        estimates[label] = readers.match_suffix_names(found, scored[label], results_path)
        errors[label] = metrics.compute_errors(scored[label], estimates[label], label=label)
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
        plot_paths = _plot_paths(args.plot, labels)
        for label in labels:
            plots.plot_trajectory(scored[label], estimates[label], errors[label], plot_paths[label], title=label)
            logger.info("wrote %s", plot_paths[label])
        plots.plot_cumulative(errors, plot_paths[""])
        logger.info("wrote %s", plot_paths[""])
    return 0
