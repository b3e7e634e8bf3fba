"""``gsff localize``: localize hloc-listed query images against a map folder."""

from __future__ import annotations

from .common import LOCALIZER_PRESET_HELP, add_run_arguments, run_settings


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "localize", help="localize query images against a map (hloc results + per-query statistics)",
        description="Match query keypoints to a GSFF map and estimate poses with pycolmap. Writes RESULTS "
                    "(hloc format, world-to-camera), RESULTS_stats.jsonl and RESULTS_summary.json, line by line "
                    "as queries finish; a pose below the confidence gate is a failure (low_confidence).",
    )
    parser.add_argument("--map", required=True, help="map folder written by `gsff build`")
    parser.add_argument("--queries", required=True, help="hloc query list with intrinsics: name MODEL w h params...")
    parser.add_argument("--images", required=True, help="folder the query names are relative to")
    parser.add_argument("--out", required=True, help="results file to write")
    parser.add_argument("--resume", action="store_true",
                        help="keep the queries that --out's statistics already hold (a batch that was stopped) and "
                             "run only the others, with the same settings")
    parser.set_defaults(func=run, add_settings=add_settings)


def add_settings(parser) -> None:
    """The run flags (``common``; no ``--overwrite``: the results are always replaced, never an input),
    ``--preset`` (``config.LOCALIZER_PRESETS``) and one flag per ``LocalizerConfig`` setting."""
    from ..config import LOCALIZER_PRESETS, LocalizerConfig
    from .options import add_config_arguments

    add_run_arguments(parser)
    parser.add_argument("--preset", default="default", choices=list(LOCALIZER_PRESETS), help=LOCALIZER_PRESET_HELP)
    add_config_arguments(parser, LocalizerConfig)


def run(args) -> int:
    from ..config import LocalizerConfig
    from ..pipelines.localize import localize
    from .options import config_arguments

    config = LocalizerConfig.preset(args.preset, **config_arguments(args, LocalizerConfig))
    try:
        results = localize(args.map, args.queries, args.images, args.out, config=config, run=run_settings(args),
                           resume=args.resume)
    except KeyboardInterrupt as stop:  # localize has said what it kept
        from . import EXIT_INTERRUPTED, EXIT_TERMINATED, Terminated

        return EXIT_TERMINATED if isinstance(stop, Terminated) else EXIT_INTERRUPTED
    return 0 if any(r.success for r in results) else 1
