"""``gsff synth``: write a synthetic scene with exact ground truth (COLMAP model, images, 3DGS, query list)."""

from __future__ import annotations


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "synth",
        help="write a synthetic 3DGS scene with exact ground truth (for tests, benchmarks and a first run)",
        description="Make a synthetic scene (textured surfaces covered by Gaussians, with the artefacts of "
        "photometric training), render its training and query views, and write OUT/sparse (COLMAP model of the "
        "training views), OUT/images, OUT/gaussians.ply, OUT/queries_with_intrinsics.txt and the ground truth "
        "OUT/gt (COLMAP model of all views) and OUT/queries_gt.txt.",
    )
    parser.add_argument("--out", required=True, help="folder to write (must not exist unless --overwrite)")
    parser.add_argument(
        "--preset",
        default="tiny",
        choices=["tiny", "demo", "indoor", "outdoor"],
        help="tiny: small room for tests; demo: that room at 640x480 (gsff demo); indoor: 7Scenes-like room; "
             "outdoor: Cambridge-like facade (default tiny)",
    )
    parser.add_argument("--seed", type=int, default=0, help="seed of every random choice (default 0)")
    parser.add_argument("--num-train", type=int, help="training views (default: the preset's)")
    parser.add_argument("--num-query", type=int, help="query views (default: the preset's)")
    parser.add_argument("--size", type=int, nargs=2, metavar=("W", "H"), help="image size (default: the preset's)")
    parser.add_argument("--num-gaussians", type=int, help="surface Gaussians before artefacts (default: the preset's)")
    parser.add_argument(
        "--texture-images",
        nargs="+",
        default=(),
        metavar="IMAGE",
        help="photos to use as textures on posters and on every third surface",
    )
    parser.add_argument("--no-artefacts", action="store_true", help="only clean surface Gaussians")
    parser.add_argument("--device", default="cpu", help="where to render: cpu | cuda (default cpu)")
    parser.set_defaults(func=run, add_settings=add_settings)


def add_settings(parser) -> None:
    """``--overwrite`` (``common``)."""
    from .common import add_overwrite_argument

    add_overwrite_argument(parser, "a synthetic scene folder (one holding synthetic.json)")


def run(args) -> int:
    from .. import logger
    from ..adapters.images import load_texture_images
    from ..adapters.outputs import check_output
    from ..adapters.synthetic_io import SCENE_MARKER, write_scene
    from ..devices import resolve_device
    from ..synthetic import make_scene

    device = resolve_device(args.device)
    check_output(args.out, args.overwrite, marker=SCENE_MARKER, kind="synthetic scene folder")

    logger.info("making the %r scene (seed %d) and rendering its views", args.preset, args.seed)
    scene = make_scene(
        args.preset,
        args.seed,
        num_train=args.num_train,
        num_query=args.num_query,
        size=tuple(args.size) if args.size else None,
        num_gaussians=args.num_gaussians,
        texture_images=load_texture_images(args.texture_images) if args.texture_images else (),
        artefacts=not args.no_artefacts,
        device=device,
    )
    out = write_scene(scene, args.out, overwrite=args.overwrite)
    logger.info(
        "wrote %s: %d Gaussians, %d training views, %d queries, %d points3D",
        out,
        len(scene.gaussians),
        len(scene.train_views),
        len(scene.query_views),
        len(scene.points_xyz),
    )
    return 0
