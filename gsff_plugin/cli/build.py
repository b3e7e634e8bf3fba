"""``gsff build``: build a SplitGS-Loc / PlugGS-Loc map folder from a COLMAP model, its images and a 3DGS."""

from __future__ import annotations

import argparse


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
    parser.add_argument("--out", required=True, help="map folder to write (must not exist unless --overwrite)")
    parser.add_argument("--method", default="split", choices=["split", "plug", "split-fast", "plug-fast"],
                        help="split = SplitGS-Loc (default), plug = PlugGS-Loc")
    parser.add_argument("--features", dest="extractor",
                        help="feature extractor: disk (default), aliked-n16, aliked-t16, aliked-n32")
    parser.add_argument("--device", default="auto", help="auto | cpu | cuda (default auto)")
    parser.add_argument("--max-size", type=int, help="longest image edge of the working resolution (640)")
    parser.add_argument("--tau", type=float, help="composition-weight threshold (0.1)")
    parser.add_argument("--beta", type=float, help="split offset in major-axis scales, in (0, sqrt 3) (1.4)")
    parser.add_argument("--anchors", type=int, help="sampling anchors (plug 16384, split 32768)")
    parser.add_argument("--k", type=int, help="Gaussians per anchor group (32)")
    parser.add_argument("--seed", type=int, help="seed of the anchor draw (0)")
    parser.add_argument("--sample-at", choices=["auto", "centre", "argmax"],
                        help="where each view's feature is sampled: the projected Gaussian centre, the paper's "
                             "argmax pixel, or auto (default: centre with DISK, whose maps get refined, else argmax)")
    parser.add_argument("--refine-points", action=argparse.BooleanOptionalAction, default=None,
                        help="move each map point to where its descriptor is found in its training views "
                             "(feature-metric triangulation; needs dense descriptors, DISK)")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing map folder")
    parser.set_defaults(func=run)


def run(args) -> int:
    from ..build import build_map

    build_map(
        args.colmap, args.images, args.gaussians, args.out, method=args.method, device=args.device,
        overwrite=args.overwrite, extractor=args.extractor, max_size=args.max_size, tau=args.tau, beta=args.beta,
        anchors=args.anchors, k=args.k, seed=args.seed, sample_at=args.sample_at,
        refine_points=args.refine_points,
    )
    return 0
