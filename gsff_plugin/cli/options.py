"""Command-line flags generated from the settings dataclasses (``BuildConfig``, ``LocalizerConfig``).

Each knob (``settings.knobs``: a field, or a field of a nested stage's settings) gives one flag whose default is
None, meaning the preset's value: ``--knob-name``, or ``--prefix-knob-name`` for a knob of a stage whose field
has ``metadata["flag_prefix"]`` (that stage's ``enabled`` knob is ``--prefix`` itself); a knob's own
``metadata["flag"]`` names it outright. A bool, or a knob whose metadata has ``bool``, also gets ``--no-...``.
The flag's ``dest`` is the knob's dotted name (``select.anchors``); the type comes from the default, the help
from the metadata's ``help`` plus the default (or its ``default_text``), the choices from the metadata's
``choices`` (a callable is a registry, asked when the parser is made). A subcommand adds its generated flags
in ``add_settings(parser)``, which ``gsff`` runs only for the subcommand being run (the registries import
torch; ``gsff --help`` stays fast).
"""

from __future__ import annotations

import argparse
import dataclasses
from typing import Any

from ..settings import knobs, nested_class


def flag_names(config_class: type) -> dict[str, str]:
    """Knob name (dotted) -> its flag, for every knob of ``config_class``."""
    prefixes = {f.name: f.metadata.get("flag_prefix") for f in dataclasses.fields(config_class) if nested_class(f)}
    flags = {}
    for name, field in knobs(config_class):
        stage, _, knob = name.rpartition(".")
        prefix = prefixes.get(stage)
        words = [prefix] if prefix else []
        if not (prefix and knob == "enabled"):
            words.append((knob or name).replace("_", "-"))
        flags[name] = field.metadata.get("flag") or "--" + "-".join(words)
    return flags


def add_config_arguments(parser: argparse.ArgumentParser, config_class: type, skip: tuple[str, ...] = ()) -> None:
    """One flag per knob of the dataclass ``config_class`` but those in ``skip``, in a group of its own."""
    group = parser.add_argument_group(f"settings ({config_class.__name__}; not given: the preset's value)")
    flags = flag_names(config_class)
    for name, field in knobs(config_class):
        if name in skip:
            continue
        meta = field.metadata
        choices = meta.get("choices")
        text = f"{meta.get('help', name)} (default {meta.get('default_text', field.default)})"
        text = text.replace("%", "%%")
        if isinstance(field.default, bool) or meta.get("bool"):
            group.add_argument(flags[name], dest=name, action=argparse.BooleanOptionalAction, default=None,
                               help=text)
        else:
            group.add_argument(flags[name], dest=name, type=type(field.default), default=None, help=text,
                               metavar=None if choices else name.rpartition(".")[2].upper(),
                               choices=list(choices() if callable(choices) else choices) if choices else None)


def config_arguments(args: argparse.Namespace, config_class: type, skip: tuple[str, ...] = ()) -> dict[str, Any]:
    """The knobs of ``config_class`` but those in ``skip`` given on the command line (dotted name -> value)."""
    return {name: getattr(args, name) for name, _ in knobs(config_class)
            if name not in skip and getattr(args, name, None) is not None}
