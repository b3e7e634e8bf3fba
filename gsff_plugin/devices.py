"""Choice of torch device from a user's ``--device`` flag."""

from __future__ import annotations

import re

import torch

from .errors import InvalidConfigError


def resolve_device(device: str) -> str:
    """``auto`` -> ``cuda`` when torch sees a GPU, else ``cpu``; ``cuda`` (or ``cuda:N``) without that GPU is an
    InvalidConfigError (raised before any work)."""
    if device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if device != "cpu" and not re.fullmatch(r"cuda(:\d+)?", device):
        raise InvalidConfigError(f"--device {device!r} is unknown; use auto, cpu or cuda (or cuda:N)")
    if device.startswith("cuda"):
        count = torch.cuda.device_count() if torch.cuda.is_available() else 0
        index = int(device.partition(":")[2] or 0)
        if index >= count:
            raise InvalidConfigError(
                f"--device {device} was asked for but torch sees {count} CUDA device(s); use --device cpu or auto"
            )
    return device
