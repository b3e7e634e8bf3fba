"""``gsff cambridge`` and ``gsff 7scenes``: the paper's benchmarks end to end (``gsff_plugin.pipelines.cambridge`` /
``sevenscenes``): prepare the COLMAP model and query list per scene, build the map, localize, print the table."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from .common import LOCALIZER_PRESET_HELP, PRESET_HELP, add_run_arguments, run_settings


def parse_override(text: str) -> tuple[str, object]:
    """``"select.anchors=4096"`` -> ("select.anchors", 4096): a build knob by its dotted name (``config.BuildConfig``),
    the value as JSON (numbers, true/false) or else as a string."""
    key, sep, value = text.partition("=")
    if not sep or not key.strip():
        raise argparse.ArgumentTypeError(f"{text!r}: write a build setting as KEY=VALUE, e.g. select.anchors=4096")
    try:
        return key.strip(), json.loads(value)
    except json.JSONDecodeError:
        return key.strip(), value


def _common(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--dataset", type=Path, required=True, help="dataset root in the original layout")
    parser.add_argument("--gaussians", required=True, metavar="PATH",
                        help="trained 3DGS of each scene: a path with {scene} where the scene name goes")
    parser.add_argument("--outputs", type=Path, required=True, help="folder for models, maps, results and the table")
    parser.add_argument("--scenes", nargs="+", metavar="SCENE",
                        help="scene folder names to run (default: every scene of the dataset found under --dataset)")
    parser.add_argument("--set", dest="overrides", type=parse_override, nargs="+", default=[], metavar="KEY=VALUE",
                        help="build settings replacing the preset's, by their dotted names, e.g. select.anchors=4096 "
                             "aggregate.tau=0.1 register.extractor=aliked-n16")
    parser.set_defaults(add_settings=add_settings)


def add_settings(parser: argparse.ArgumentParser) -> None:
    """``--preset`` and ``--localizer-preset`` (``config.PRESETS``, ``config.LOCALIZER_PRESETS``) and the run
    flags (``common``)."""
    from ..config import LOCALIZER_PRESETS, PRESETS

    parser.add_argument("--preset", default="split", choices=list(PRESETS), help=PRESET_HELP)
    parser.add_argument("--localizer-preset", default="default", choices=list(LOCALIZER_PRESETS),
                        help=LOCALIZER_PRESET_HELP)
    add_run_arguments(parser, overwrite="the scenes' maps, which are rebuilt (without it an existing map is reused)",
                      ray_note="; here one Ray task per scene")


def register(subparsers) -> None:
    cambridge = subparsers.add_parser(
        "cambridge", help="Cambridge Landmarks benchmark (hloc's ground truth models)",
        description="Per scene: hloc's model_train with cameras rescaled to the image size, the list_query.txt "
                    "queries with their empty_all cameras, build, localize, score; prints the paper's table and "
                    "writes OUTPUTS/benchmark.{md,json} and benchmark_errors.csv.",
    )
    _common(cambridge)
    cambridge.add_argument("--gt-dir", type=Path,
                           help="hloc's CambridgeLandmarks_Colmap_Retriangulated_1024px folder (default: in --dataset)")
    cambridge.add_argument("--gt", dest="gt_source", default="colmap", choices=("colmap", "dataset"),
                           help="score against hloc's empty_all (colmap, default) or dataset_test.txt (dataset)")
    cambridge.set_defaults(func=run_cambridge)

    sevenscenes = subparsers.add_parser(
        "7scenes", help="7Scenes benchmark against pseudo ground truth",
        description="Per scene: the training poses (a COLMAP model or the D-SLAM pose.txt) as a COLMAP model, the "
                    "pGT test images as queries, build, localize, score against the pGT; prints the paper's table "
                    "and writes OUTPUTS/benchmark.{md,json} and benchmark_errors.csv.",
    )
    _common(sevenscenes)
    sevenscenes.add_argument("--pgt", type=Path, required=True, metavar="DIR",
                             help="folder of <scene>_test.txt pGT files, e.g. pgt/sfm/7scenes (the SfM pGT)")
    sevenscenes.add_argument("--train-poses", default="auto", choices=("auto", "colmap", "dslam"),
                             help="training poses: a COLMAP model (colmap), the D-SLAM pose.txt (dslam), or the "
                                  "model when there is one (auto)")
    sevenscenes.add_argument("--train-model", metavar="PATH",
                             help="COLMAP model of the training images, with {scene} (default: "
                                  "DATASET/7scenes_sfm_triangulated/{scene}/triangulated)")
    sevenscenes.add_argument("--train-stride", type=int, default=1, metavar="N",
                             help="keep every N-th training image by name (default 1: all)")
    sevenscenes.set_defaults(func=run_sevenscenes)


def _settings(args) -> dict:
    """The pipelines' ``build``, ``localizer`` and ``run`` settings of the parsed flags (``--set`` replaces fields of
    the build preset; an unknown one is an InvalidConfigError naming the known ones)."""
    from ..config import BuildConfig, LocalizerConfig

    build = BuildConfig.preset(args.preset, **dict(args.overrides))
    return dict(build=build,
                localizer=LocalizerConfig.preset(args.localizer_preset), run=run_settings(args))


def run_cambridge(args) -> int:
    from ..pipelines.cambridge import pipeline as cambridge

    cambridge.run(args.dataset, args.gaussians, args.outputs, scenes=args.scenes, gt_dir=args.gt_dir,
                  gt_source=args.gt_source, **_settings(args))
    return 0


def run_sevenscenes(args) -> int:
    from ..pipelines.sevenscenes import pipeline as sevenscenes

    sevenscenes.run(args.dataset, args.pgt, args.gaussians, args.outputs, scenes=args.scenes,
                    train_poses=args.train_poses, train_model=args.train_model, train_stride=args.train_stride,
                    **_settings(args))
    return 0
