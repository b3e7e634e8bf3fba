"""What every settings dataclass shares: the value checks, and the dotted names of nested settings.

A settings dataclass is frozen; each field's ``metadata["help"]`` is one line saying what it sets (the help of
its command-line flag, ``cli.options``). A field whose default is made by a dataclass (``default_factory``) holds
a nested settings object (a build stage's, ``config.BuildConfig``): its knobs are named ``"stage.knob"``.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

from .errors import InvalidConfigError


def check_integers(config: Any, low: dict[str, int | None]) -> None:
    """Raise InvalidConfigError unless each named field of ``config`` is an int (not a bool, not 2.5) and, where
    ``low[name]`` is not None, at least that. The one integer check of every settings dataclass."""
    for name, minimum in low.items():
        value = getattr(config, name)
        if isinstance(value, bool) or not isinstance(value, int):
            raise InvalidConfigError(f"{type(config).__name__}.{name} = {value!r} must be an integer")
        if minimum is not None and value < minimum:
            raise InvalidConfigError(f"{type(config).__name__}.{name} = {value!r} must be an integer >= {minimum}")


def check_number(config: Any, name: str, low: float, high: float, what: str, above_low: bool = False) -> None:
    """Raise InvalidConfigError unless the field ``name`` of ``config`` is a finite number (not a bool) in
    [low, high], or in (low, high] with ``above_low``; ``what`` says the range in the message. The one number
    check of every settings dataclass, beside ``check_integers``."""
    value = getattr(config, name)
    if (isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value)
            or not low <= value <= high or (above_low and value == low)):
        raise InvalidConfigError(f"{name} = {value!r} must be {what}")


def check_choice(config: Any, name: str, choices: tuple[str, ...] | list[str]) -> None:
    """Raise InvalidConfigError unless the field ``name`` of ``config`` is one of ``choices``."""
    value = getattr(config, name)
    if value not in choices:
        raise InvalidConfigError(f"{name} = {value!r} is unknown; use one of {', '.join(choices)}")


def nested_class(field: dataclasses.Field) -> type | None:
    """The settings dataclass a field holds (its ``default_factory``), or None for a plain field."""
    factory = field.default_factory
    return factory if isinstance(factory, type) and dataclasses.is_dataclass(factory) else None


def knobs(cls: type) -> list[tuple[str, dataclasses.Field]]:
    """``(name, field)`` of every knob of the settings dataclass ``cls``, in field order: a plain field by its
    name, the fields of a nested settings object as ``"stage.knob"``."""
    found = []
    for field in dataclasses.fields(cls):
        inner = nested_class(field)
        if inner is None:
            found.append((field.name, field))
        else:
            found += [(f"{field.name}.{name}", knob) for name, knob in knobs(inner)]
    return found


def replace_knobs(config: Any, overrides: dict[str, Any], prefix: str = "") -> Any:
    """``config`` with some knobs replaced. A key is a plain field (``"method"``), a nested knob
    (``"select.anchors"``), or a stage (``"select"``) given a dict of its knobs (the stage's others kept) or a
    whole settings object. InvalidConfigError for a name ``config`` does not have (named with ``prefix``, the
    stage's name and a dot where ``config`` is a stage's settings)."""
    fields = {f.name: f for f in dataclasses.fields(config)}
    plain, stages = {}, {}
    for key, value in overrides.items():
        stage, dot, knob = key.partition(".")
        field = fields.get(stage)
        inner = nested_class(field) if field is not None else None
        if field is None or (dot and inner is None):
            known = ", ".join(prefix + name for name, _ in knobs(type(config)))
            raise InvalidConfigError(
                f"{type(config).__name__} has no setting {prefix + key!r}; known settings: {known}")
        if dot:
            stages.setdefault(stage, {})[knob] = value
        elif inner is not None and isinstance(value, dict):
            stages.setdefault(stage, {}).update(value)
        else:
            plain[stage] = value
    for stage, values in stages.items():
        plain[stage] = replace_knobs(plain.get(stage, getattr(config, stage)), values, f"{prefix}{stage}.")
    return dataclasses.replace(config, **plain)
