"""``gsff localize``: localize hloc-listed query images against a map folder."""

from __future__ import annotations

from .common import distributed_options


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "localize", help="localize query images against a map (hloc results + per-query statistics)",
        description="Match query keypoints to a GSFF map and estimate poses with pycolmap. Writes RESULTS "
                    "(hloc format, world-to-camera), RESULTS_stats.jsonl and RESULTS_summary.json.",
    )
    parser.add_argument("--map", required=True, help="map folder written by `gsff build`")
    parser.add_argument("--queries", required=True, help="hloc query list with intrinsics: name MODEL w h params...")
    parser.add_argument("--images", required=True, help="folder the query names are relative to")
    parser.add_argument("--out", required=True, help="results file to write")
    parser.add_argument("--device", default="auto", help="auto | cpu | cuda (default auto)")
    parser.add_argument("--preset", default="default", choices=["default", "sparse", "fast"],
                        help="default: STDLoc's matching and PnP, then 2 rounds of dense refinement; sparse: "
                             "without the refinement; fast: threshold 0.5, 100..1000 RANSAC trials, no refinement")
    parser.add_argument("--num-keypoints", type=int, help="query keypoints (default 2048)")
    parser.add_argument("--match-threshold", type=float, help="minimum cosine of a match (default 0; fast 0.5)")
    parser.add_argument("--mutual", action="store_true", default=None, help="keep mutual nearest neighbours only")
    parser.add_argument("--ransac-max-error", type=float, help="RANSAC threshold in px at a 640 px longest edge (12)")
    parser.add_argument("--seed", type=int, help="RANSAC seed (default 0)")
    parser.add_argument("--refine-iterations", type=int,
                        help="rounds of dense refinement after the first pose (default 2; 0 = none; needs DISK)")
    distributed_options(parser)
    parser.set_defaults(func=run)


def run(args) -> int:
    from ..localize import LocalizerConfig, localize

    config = LocalizerConfig.preset(
        args.preset, num_keypoints=args.num_keypoints, match_threshold=args.match_threshold, mutual=args.mutual,
        ransac_max_error=args.ransac_max_error, seed=args.seed, refine_iterations=args.refine_iterations,
    )
    results = localize(args.map, args.queries, args.images, args.out, config=config, device=args.device,
                       workers=args.workers, ray_address=args.ray_address)
    return 0 if any(r.success for r in results) else 1
