"""Command-line flags generated from the settings dataclasses (``BuildConfig``, ``LocalizerConfig``).

Each field gives one flag ``--field-name`` (or its metadata's ``flag``; a bool, or a field whose metadata has
``bool``, also ``--no-field-name``) whose default is None, meaning the preset's value; the type comes from the
field's default, the help from the metadata's ``help`` plus the field's default (or its ``default_text``), the
choices from the metadata's ``choices`` (a callable is a registry, asked when the parser is made).
A subcommand adds its generated flags in ``add_settings(parser)``, which ``gsff`` runs only for the subcommand
being run (the registries import torch; ``gsff --help`` stays fast).
"""

from __future__ import annotations

import argparse
import dataclasses
from typing import Any


def add_config_arguments(parser: argparse.ArgumentParser, config_class: type, skip: tuple[str, ...] = ()) -> None:
    """One flag per field of the dataclass ``config_class`` but those in ``skip``, in a group of its own."""
    group = parser.add_argument_group(f"settings ({config_class.__name__}; not given: the preset's value)")
    for field in dataclasses.fields(config_class):
        if field.name in skip:
            continue
        meta = field.metadata
        choices = meta.get("choices")
        text = f"{meta.get('help', field.name)} (default {meta.get('default_text', field.default)})"
        text = text.replace("%", "%%")
        flag = meta.get("flag", "--" + field.name.replace("_", "-"))
        if isinstance(field.default, bool) or meta.get("bool"):
            group.add_argument(flag, dest=field.name, action=argparse.BooleanOptionalAction, default=None, help=text)
        else:
            group.add_argument(flag, dest=field.name, type=type(field.default), default=None, help=text,
                               choices=list(choices() if callable(choices) else choices) if choices else None)


def config_arguments(args: argparse.Namespace, config_class: type, skip: tuple[str, ...] = ()) -> dict[str, Any]:
    """The fields of ``config_class`` but those in ``skip`` given on the command line (name -> value)."""
    return {f.name: getattr(args, f.name) for f in dataclasses.fields(config_class)
            if f.name not in skip and getattr(args, f.name, None) is not None}
