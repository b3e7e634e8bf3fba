"""Flags shared by the subcommands: the run settings' (``config.RunSettings``), added in a subcommand's
``add_settings`` (``config`` imports torch), the one ``RunSettings`` a command builds from them, and the presets'
helps."""

from __future__ import annotations

import argparse
import dataclasses

PRESET_HELP = "build preset: split = SplitGS-Loc (default), plug = PlugGS-Loc, -fast: lighter features"
"""The help of ``--preset`` in every command that builds a map."""
LOCALIZER_PRESET_HELP = ("localizer preset: default: STDLoc's matching and PnP, then 2 rounds of dense refinement; "
                         "sparse: without the refinement; fast: threshold 0.5, 100..1000 RANSAC trials, no refinement")
"""The help of the localizer preset flag: ``--preset`` of ``gsff localize``, ``--localizer-preset`` where a command
also builds."""


def add_run_arguments(parser: argparse.ArgumentParser, overwrite: str | None = None, distributed: bool = True,
                      ray_note: str = "") -> None:
    """``--device``; with ``distributed`` ``--workers N`` / ``--ray-address ADDRESS`` (one of them; docs/
    DISTRIBUTED.md; ``ray_note`` says what runs as Ray tasks); with ``overwrite`` ``--overwrite``
    (:func:`add_overwrite_argument`). The helps are the fields' ``metadata["help"]``."""
    from ..config import RunSettings

    meta = {field.name: field.metadata for field in dataclasses.fields(RunSettings)}
    parser.add_argument("--device", default="auto", help=meta["device"]["help"])
    if distributed:
        group = parser.add_mutually_exclusive_group()
        for name in ("workers", "ray_address"):
            group.add_argument("--" + name.replace("_", "-"), type=int if name == "workers" else str,
                               metavar=meta[name]["metavar"], help=meta[name]["help"] + ray_note)
    if overwrite is not None:
        add_overwrite_argument(parser, overwrite)


def add_overwrite_argument(parser: argparse.ArgumentParser, output: str) -> None:
    """``--overwrite``, with the help of ``RunSettings.overwrite`` followed by ``output``: what this command's own
    earlier output is, in words."""
    from ..config import RunSettings

    help_text = next(f.metadata["help"] for f in dataclasses.fields(RunSettings) if f.name == "overwrite")
    parser.add_argument("--overwrite", action="store_true", help=f"{help_text}: {output}")


def run_settings(args: argparse.Namespace):
    """The ``config.RunSettings`` of the parsed flags (those a command lacks take their defaults)."""
    from ..config import RunSettings

    return RunSettings(device=args.device, workers=getattr(args, "workers", None),
                       ray_address=getattr(args, "ray_address", None), overwrite=getattr(args, "overwrite", False))
