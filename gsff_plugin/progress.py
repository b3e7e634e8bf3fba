"""Progress bars that follow the package logger's level (``--quiet`` hides them), and the hooks run at each step.

Every loop over views or queries goes through ``progress``; a hook added with ``on_step`` runs before each of its
items (the command line's thread policy re-checks the cores there, ``cli.threads``). The library adds none.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterable, Iterator
from typing import TypeVar

from tqdm.auto import tqdm

from . import logger

T = TypeVar("T")

_STEP_HOOKS: list[Callable[[], None]] = []


def on_step(hook: Callable[[], None]) -> Callable[[], None]:
    """Run ``hook()`` before each item of every ``progress`` loop from now on; returns ``hook`` (for
    ``remove_step_hook``)."""
    _STEP_HOOKS.append(hook)
    return hook


def remove_step_hook(hook: Callable[[], None]) -> None:
    """Stop running ``hook`` (added with ``on_step``); nothing happens if it is not there."""
    if hook in _STEP_HOOKS:
        _STEP_HOOKS.remove(hook)


def progress(items: Iterable[T], desc: str, total: int | None = None, unit: str = "it") -> Iterator[T]:
    """Wrap ``items`` in a tqdm bar on stderr, disabled when the package logger is above INFO; the ``on_step``
    hooks run before each item."""
    bar = tqdm(items, desc=desc, total=total, unit=unit, disable=logger.level > logging.INFO, leave=False)
    return _with_hooks(bar) if _STEP_HOOKS else iter(bar)


def _with_hooks(items: Iterable[T]) -> Iterator[T]:
    for item in items:
        for hook in tuple(_STEP_HOOKS):
            hook()
        yield item
