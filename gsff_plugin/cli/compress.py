"""``gsff compress``: a map folder re-stored in another descriptor codec, without rebuilding."""

from __future__ import annotations

from .common import add_overwrite_argument


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "compress", help="store a map folder's descriptors in another codec (e.g. pq16), without rebuilding",
        description="Read a map folder, train the descriptor codec on its descriptors and write a complete map "
                    "folder with descriptors.h5 in that codec (sparse/ and features.h5 copied unchanged, or with "
                    "--track-views N re-written with each point's N strongest views).",
    )
    parser.add_argument("map", metavar="MAP", help="map folder written by `gsff build` or `gsff compress`")
    parser.add_argument("--out", required=True, help="map folder to write (must not exist unless --overwrite)")
    parser.set_defaults(func=run, add_settings=add_settings)


def add_settings(parser) -> None:
    """``--descriptors`` (``codec.CODECS``), ``--seed``, ``--ivf-lists``, ``--track-views`` and ``--overwrite``."""
    from ..codec import CODECS

    parser.add_argument("--descriptors", required=True, choices=CODECS,
                        help="codec to store the descriptors in: float16 (2 bytes per component) or pqN (a product "
                             "quantizer of N bytes per descriptor, trained on the map's descriptors)")
    parser.add_argument("--seed", type=int, help="seed of the codec's k-means (default: the map's select.seed)")
    parser.add_argument("--ivf-lists", type=int, default=0, metavar="N",
                        help="also store an inverted-file index of N lists for gsff localize --matcher ivf "
                             "(0: none; about 4 sqrt(points))")
    parser.add_argument("--track-views", type=int, default=0, metavar="N",
                        help="keep each map point's N views of largest weight in sparse/ and features.h5, as gsff "
                             "build --track-views N does (0: the map's export as it is; a map built with a smaller "
                             "N is refused)")
    add_overwrite_argument(parser, "a map folder (one holding build.json)")


def run(args) -> int:
    from ..pipelines.compress import compress_folder

    compress_folder(args.map, args.out, args.descriptors, seed=args.seed, overwrite=args.overwrite,
                    ivf_lists=args.ivf_lists, track_views=args.track_views)
    return 0
