"""The extractor registry: names -> factories, and the loaded models (one per name, device, arithmetic and
backend).

``register_extractor("name")`` registers a factory ``factory(device: torch.device, precision: str) -> Extractor``
(``precision``: one of ``base.PRECISIONS``); ``get_extractor`` makes the extractor once, puts it on its backend
(``Extractor.use_backend``) and keeps it.
"""

from __future__ import annotations

import threading
from collections.abc import Callable

import torch

from ..errors import ExtractorError
from .base import Extractor

DEFAULT_EXTRACTOR = "disk"
"""The extractor whose maps localize real photos best (docs/FEATURES.md has the comparison)."""

_FACTORIES: dict[str, Callable[[torch.device, str], Extractor]] = {}
_CACHE: dict[tuple[str, str, str, str], Extractor] = {}
_LOCK = threading.Lock()


def register_extractor(name: str) -> Callable:
    """Decorator: register ``factory(device, precision) -> Extractor`` as ``name`` (a name can be used once)."""

    def decorate(factory: Callable[[torch.device, str], Extractor]) -> Callable[[torch.device, str], Extractor]:
        if name in _FACTORIES:
            raise ValueError(f"feature extractor {name!r} is already registered")
        _FACTORIES[name] = factory
        return factory

    return decorate


def available_extractors() -> list[str]:
    """Registered extractor names, sorted."""
    return sorted(_FACTORIES)


def _resolve_device(device: str | torch.device) -> torch.device:
    if str(device) == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    device = torch.device(device)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ExtractorError(f"device {str(device)!r} was asked for but torch sees no CUDA device; use 'cpu'")
    if device.type == "cuda" and device.index is None:
        device = torch.device("cuda", torch.cuda.current_device())
    return device


def get_extractor(name: str, device: str | torch.device = "cpu", precision: str = "float32",
                  backend: str = "torch") -> Extractor:
    """The extractor registered as ``name`` on ``device`` ("cpu", "cuda", "cuda:1" or "auto") in ``precision``
    (``PRECISIONS``; "auto": bfloat16 where the extractor offers it on an AMX CPU), its network run by ``backend``
    (``BACKENDS``; ``Extractor.use_backend``), loaded once."""
    if name not in _FACTORIES:
        raise ExtractorError(
            f"unknown feature extractor {name!r}; available: {', '.join(available_extractors())} "
            "(pass one of these, e.g. --extractor " + DEFAULT_EXTRACTOR + ")"
        )
    device = _resolve_device(device)
    key = (name, str(device), precision, backend)
    with _LOCK:
        if key not in _CACHE:
            extractor = _FACTORIES[name](device, precision)
            extractor.use_backend(backend)
            # one model per arithmetic and backend: "auto" shares the model of the one it resolved to
            resolved = (name, str(device), extractor.precision, extractor.backend)
            _CACHE[key] = _CACHE.setdefault(resolved, extractor)
        return _CACHE[key]


def clear_cache() -> None:
    """Forget the loaded models (the next ``get_extractor`` loads them again)."""
    with _LOCK:
        _CACHE.clear()
