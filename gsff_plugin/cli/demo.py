"""``gsff demo``: the whole pipeline on a small built-in synthetic scene (CPU, no downloads)."""

from __future__ import annotations

from .common import PRESET_HELP, add_run_arguments, run_settings


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "demo", help="make a small synthetic scene, build a SplitGS-Loc map, localize its queries and score them",
        description="Runs synth -> build -> localize -> eval on a built-in scene and prints a short table.",
    )
    parser.add_argument("--out", default="gsff_demo", help="output folder (default ./gsff_demo)")
    parser.add_argument("--scene", default="demo", help="synthetic scene preset (default demo: a small room)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the synthetic scene (default 0)")
    parser.set_defaults(func=run, add_settings=add_settings)


def add_settings(parser) -> None:
    """``--preset`` (a build preset of ``config.PRESETS``) and the run flags (``common``; no Ray)."""
    from ..config import PRESETS

    parser.add_argument("--preset", default="split", choices=list(PRESETS), help=PRESET_HELP)
    add_run_arguments(parser, overwrite="a demo folder (one holding gsff_demo.json)", distributed=False)


def run(args) -> int:
    from ..config import BuildConfig
    from ..pipelines.demo import run_demo

    summary = run_demo(args.out, config=BuildConfig.preset(args.preset), run=run_settings(args),
                       scene_preset=args.scene, seed=args.seed)
    return 0 if summary["num_localized"] > 0 else 1
