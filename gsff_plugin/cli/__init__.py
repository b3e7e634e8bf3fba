"""The ``gsff`` command line. Each subcommand lives in its own module of this package.

A subcommand module defines ``register(subparsers)``, which adds its parser and sets ``func`` (a callable
taking the parsed arguments and returning an exit code). Heavy imports happen inside ``func`` so that
``gsff --help`` stays fast.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

from .. import __version__, logger
from ..errors import GSFFError
from ..threads import apply_thread_policy

SUBCOMMAND_MODULES = [
    "demo",
    "build",
    "localize",
    "eval",
    "datasets",
    "synth",
]
"""Module names (in this package) of the subcommands, in the order ``gsff --help`` lists them."""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="gsff",
        description="SplitGS-Loc / PlugGS-Loc: localization maps from trained 3D Gaussian Splatting.",
    )
    parser.add_argument("--version", action="version", version=f"gsff-plugin {__version__}")
    parser.add_argument("--quiet", action="store_true", help="only warnings and errors, no progress bars")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in SUBCOMMAND_MODULES:
        importlib.import_module(f"{__name__}.{name}").register(subparsers)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 0
    if args.quiet:
        logger.setLevel(logging.WARNING)
    apply_thread_policy()
    try:
        return int(args.func(args) or 0)
    except GSFFError as error:
        logger.error("%s", error)
        return 2


if __name__ == "__main__":
    sys.exit(main())
