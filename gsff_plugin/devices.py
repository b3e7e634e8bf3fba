"""Choice of torch device from a user's ``--device`` flag."""

from __future__ import annotations

import torch

from .errors import GSFFError


def resolve_device(device: str) -> str:
    """``auto`` -> ``cuda`` when torch sees a GPU, else ``cpu``; ``cuda`` without a GPU is an error."""
    if device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise GSFFError("--device cuda was asked for but torch sees no CUDA device; use --device cpu or auto")
    if device != "cpu" and not device.startswith("cuda"):
        raise GSFFError(f"unknown device {device!r}; use auto, cpu or cuda")
    return device
