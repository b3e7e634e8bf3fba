"""``gsff demo``: the whole pipeline on a small built-in synthetic scene (CPU, no downloads)."""

from __future__ import annotations


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "demo", help="make a small synthetic scene, build a SplitGS-Loc map, localize its queries and score them",
        description="Runs synth -> build -> localize -> eval on a built-in scene and prints a short table.",
    )
    parser.add_argument("--out", default="gsff_demo", help="output folder (default ./gsff_demo)")
    parser.add_argument("--preset", default="demo", help="synthetic scene preset (default demo: a small room)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--method", default="split", choices=["split", "plug"])
    parser.add_argument("--device", default="auto", help="auto | cpu | cuda (default auto)")
    parser.add_argument("--overwrite", action="store_true", help="replace the scene and map of an earlier run")
    parser.set_defaults(func=run)


def run(args) -> int:
    from ..pipelines.demo import run_demo

    summary = run_demo(args.out, preset=args.preset, seed=args.seed, method=args.method, device=args.device,
                       overwrite=args.overwrite)
    return 0 if summary["num_localized"] > 0 else 1
