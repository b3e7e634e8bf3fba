"""Progress bars that follow the package logger's level (``--quiet`` hides them)."""

from __future__ import annotations

import logging
from collections.abc import Iterable, Iterator
from typing import TypeVar

from tqdm.auto import tqdm

from . import logger

T = TypeVar("T")


def progress(items: Iterable[T], desc: str, total: int | None = None, unit: str = "it") -> Iterator[T]:
    """Wrap ``items`` in a tqdm bar on stderr, disabled when the package logger is above INFO."""
    return iter(tqdm(items, desc=desc, total=total, unit=unit, disable=logger.level > logging.INFO, leave=False))
