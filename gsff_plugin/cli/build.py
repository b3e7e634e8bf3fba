"""``gsff build``: build a SplitGS-Loc / PlugGS-Loc map folder from a COLMAP model, its images and a 3DGS."""

from __future__ import annotations

from .common import PRESET_HELP, add_run_arguments, run_settings


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "build", help="build a localization map from a COLMAP model, its images and a trained 3DGS",
        description="Split (SplitGS-Loc) or keep (PlugGS-Loc) the Gaussians, aggregate their composition weights "
                    "over the training views, sample salient ones, register one descriptor each and write a map "
                    "folder (COLMAP sparse/, descriptors.h5, features.h5, build.json).",
    )
    parser.add_argument("--colmap", required=True, help="COLMAP model folder (cameras, images, points3D)")
    parser.add_argument("--images", required=True, help="folder the COLMAP image names are relative to")
    parser.add_argument("--gaussians", required=True, help="3DGS: Inria PLY, gsplat checkpoint or nerfstudio PLY")
    parser.add_argument("--transforms", help="nerfstudio's dataparser_transforms.json for a splatfacto PLY "
                        "(default: the one beside the PLY)")
    parser.add_argument("--out", required=True, help="map folder to write (must not exist unless --overwrite)")
    parser.set_defaults(func=run, add_settings=add_settings)


def add_settings(parser) -> None:
    """The run flags (``common``), ``--preset`` (a preset of ``config.PRESETS``) and one flag per ``BuildConfig``
    knob (``cli.options``)."""
    from ..config import PRESETS, BuildConfig
    from .options import add_config_arguments

    add_run_arguments(parser, overwrite="a map folder (one holding build.json)")
    parser.add_argument("--preset", default="split", choices=list(PRESETS), help=PRESET_HELP)
    add_config_arguments(parser, BuildConfig, skip=("method",))


def run(args) -> int:
    from ..config import BuildConfig
    from ..pipelines.build import build_map
    from .options import config_arguments

    config = BuildConfig.preset(args.preset, **config_arguments(args, BuildConfig, skip=("method",)))
    build_map(args.colmap, args.images, args.gaussians, args.out, config=config, run=run_settings(args),
              transforms=args.transforms)
    return 0
