"""``gsff cambridge`` and ``gsff 7scenes``: the paper's benchmarks end to end (``gsff_plugin.pipelines.cambridge`` /
``sevenscenes``): prepare the COLMAP model and query list per scene, build the map, localize, print the table."""

from __future__ import annotations

import argparse
from pathlib import Path

from .common import distributed_options


def _override(text: str) -> tuple[str, object]:
    from ..pipelines.datasets import parse_override

    try:
        return parse_override(text)
    except ValueError as error:
        raise argparse.ArgumentTypeError(str(error)) from None


def _common(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--dataset", type=Path, required=True, help="dataset root in the original layout")
    parser.add_argument("--gaussians", required=True, metavar="PATH",
                        help="trained 3DGS of each scene: a path with {scene} where the scene name goes")
    parser.add_argument("--outputs", type=Path, required=True, help="folder for models, maps, results and the table")
    parser.add_argument("--scenes", nargs="+", metavar="SCENE",
                        help="scene folder names to run (default: every scene of the dataset found under --dataset)")
    parser.add_argument("--set", dest="overrides", type=_override, nargs="+", default=[], metavar="KEY=VALUE",
                        help="build settings by their dotted names, e.g. select.anchors=4096 aggregate.tau=0.1 "
                             "register.extractor=aliked-n16")
    parser.add_argument("--device", default="auto", help="auto | cpu | cuda (default auto)")
    parser.add_argument("--overwrite", action="store_true", help="rebuild maps that exist (default: reuse them)")
    distributed_options(parser)  # here: one Ray task per scene
    parser.set_defaults(add_settings=_presets)


def _presets(parser: argparse.ArgumentParser) -> None:
    """``--method`` and ``--localizer``, with the presets of ``config.PRESETS`` and ``config.LOCALIZER_PRESETS``."""
    from ..config import LOCALIZER_PRESETS, PRESETS

    parser.add_argument("--method", default="split", choices=list(PRESETS),
                        help="build preset: split (SplitGS-Loc), plug (PlugGS-Loc), split-fast, plug-fast")
    parser.add_argument("--localizer", default="default", choices=list(LOCALIZER_PRESETS), help="localizer preset")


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


def _localizer(args):
    from ..config import LocalizerConfig

    return LocalizerConfig.preset(args.localizer)


def run_cambridge(args) -> int:
    from ..pipelines.cambridge import pipeline as cambridge

    cambridge.run(args.dataset, args.gaussians, args.outputs, scenes=args.scenes, gt_dir=args.gt_dir,
                  gt_source=args.gt_source, method=args.method, device=args.device, overwrite=args.overwrite,
                  localizer_config=_localizer(args), workers=args.workers,
                  ray_address=args.ray_address, **dict(args.overrides))
    return 0


def run_sevenscenes(args) -> int:
    from ..pipelines.sevenscenes import pipeline as sevenscenes

    sevenscenes.run(args.dataset, args.pgt, args.gaussians, args.outputs, scenes=args.scenes,
                    train_poses=args.train_poses, train_model=args.train_model, train_stride=args.train_stride,
                    method=args.method, device=args.device, overwrite=args.overwrite,
                    localizer_config=_localizer(args), workers=args.workers,
                    ray_address=args.ray_address, **dict(args.overrides))
    return 0
