"""The ``gsff`` command line. Each subcommand lives in its own module of this package.

A subcommand module defines ``register(subparsers)``, which adds its parser and sets ``func`` (a callable
taking the parsed arguments and returning an exit code) and optionally ``add_settings`` (a callable adding the
flags made from the settings dataclasses: its presets', ``cli.options``' generated ones and the run settings',
``cli.common``). Heavy imports happen inside those two, and
``add_settings`` runs only for the subcommand being run, so that ``gsff --help`` stays fast.

Errors end in one line on stderr, never a traceback (``gsff --debug`` shows it): a :class:`GSFFError` (a mistake
in a setting or an input, the message naming it and the fix), an ``OSError`` on a named path (missing,
unreadable) and a full disk (any ``OSError`` of ``FULL_DISK``, named path or not: h5py's names none) exit with
code 2, Ctrl-C with 130. SIGTERM (what ``kill``, ``timeout``, Slurm and ``docker stop`` send) unwinds like Ctrl-C,
so the same temporaries are removed and a batch keeps what it wrote, and exits with 143. Any other exception is a
bug and keeps its traceback.
"""

from __future__ import annotations

import argparse
import errno
import importlib
import logging
import os
import signal
import sys

from .. import __version__, logger
from ..errors import GSFFError
from .threads import apply_thread_policy, stop_thread_policy

SUBCOMMAND_MODULES = [
    "demo",
    "build",
    "localize",
    "compress",
    "eval",
    "datasets",
    "synth",
]
"""Module names (in this package) of the subcommands, in the order ``gsff --help`` lists them."""


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The ``gsff`` parser, with the generated settings flags of the subcommand ``command`` (if any)."""
    parser = argparse.ArgumentParser(
        prog="gsff",
        description="SplitGS-Loc / PlugGS-Loc: localization maps from trained 3D Gaussian Splatting.",
    )
    parser.add_argument("--version", action="version", version=f"gsff-plugin {__version__}")
    parser.add_argument("--quiet", action="store_true", help="only warnings and errors, no progress bars")
    parser.add_argument("--debug", action="store_true", help="show the traceback of an error or of Ctrl-C")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in SUBCOMMAND_MODULES:
        importlib.import_module(f"{__name__}.{name}").register(subparsers)
    chosen = subparsers.choices.get(command)
    if chosen is not None and chosen.get_default("add_settings") is not None:
        chosen.get_default("add_settings")(chosen)
    return parser


GOMP_SPINCOUNT = 100000
"""Spins of an idle OpenMP thread before it sleeps, for the ``gsff`` process (``main``)."""
EXIT_USER_ERROR = 2
EXIT_INTERRUPTED = 130
EXIT_TERMINATED = 143
"""Exit codes: a user's mistake (also argparse's for bad arguments), Ctrl-C and SIGTERM (128 + the signal's
number, as shells do)."""


FULL_DISK = (errno.ENOSPC, errno.EDQUOT)
"""errno values of a write that found no room: one line saying so, whichever library raised them."""


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised in the main thread where the signal arrives: every handler of Ctrl-C handles it too."""


def _raise_terminated(signum, frame) -> None:
    raise Terminated


def _take_sigterm():
    """Install ``_raise_terminated`` for SIGTERM and return the handler it replaced. pycolmap is imported first:
    importing it installs a native failure handler for SIGTERM that prints a stack dump and exits."""
    import pycolmap  # noqa: F401  (see the docstring)

    return signal.signal(signal.SIGTERM, _raise_terminated)


def main(argv: list[str] | None = None) -> int:
    # How long an idle OpenMP thread spins before it sleeps (GNU OpenMP, torch's on Linux), set for this process
    # before torch loads (the subcommands import it on use); a user's own setting wins, the library sets none.
    # Why this number: docs/RASTER.md.
    os.environ.setdefault("GOMP_SPINCOUNT", str(GOMP_SPINCOUNT))
    argv = sys.argv[1:] if argv is None else list(argv)
    args = None
    try:
        parser = build_parser(next((word for word in argv if not word.startswith("-")), None))
        args = parser.parse_args(argv)
        if args.command is None:
            parser.print_help()
            return 0
        if args.quiet:
            logger.setLevel(logging.WARNING)
        apply_thread_policy()
        previous = _take_sigterm()
        try:
            return int(args.func(args) or 0)
        finally:
            signal.signal(signal.SIGTERM, previous)
    except GSFFError as error:
        if args is not None and args.debug:
            raise
        logger.error("%s", error)
        return EXIT_USER_ERROR
    except OSError as error:
        if args is not None and args.debug:
            raise
        if error.errno in FULL_DISK:
            where = f" writing {error.filename}" if error.filename else ""
            logger.error("the disk is full%s (%s): make room or write the output elsewhere; outputs are written "
                         "whole or not at all, so nothing half-written is left", where, error.strerror or error)
            return EXIT_USER_ERROR
        if error.filename is None:
            raise
        logger.error("%s; check that path (gsff --debug shows where it failed)", error)
        return EXIT_USER_ERROR
    except KeyboardInterrupt as stop:
        if args is not None and args.debug:
            raise
        terminated = isinstance(stop, Terminated)
        logger.error("terminated (SIGTERM)" if terminated else "interrupted")
        return EXIT_TERMINATED if terminated else EXIT_INTERRUPTED
    finally:
        stop_thread_policy()


if __name__ == "__main__":
    sys.exit(main())
