"""Options shared by several subcommands."""

from __future__ import annotations


def distributed_options(parser) -> None:
    """``--workers N`` / ``--ray-address ADDRESS``: run on Ray (docs/DISTRIBUTED.md); the result is unchanged."""
    group = parser.add_mutually_exclusive_group()
    group.add_argument("--workers", type=int, metavar="N",
                       help="run on a local Ray with N worker processes (needs gsff-plugin[distributed])")
    group.add_argument("--ray-address", metavar="ADDRESS",
                       help="run on the Ray cluster at ADDRESS (e.g. auto, or ray://head:10001); every worker "
                            "needs this package and the inputs on a path it can read")
