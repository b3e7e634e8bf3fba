"""gsplat checkpoints: a ``torch.save``d dict whose ``"splats"`` entry (or the dict itself) holds the tensors
``means (N,3)``, ``quats (N,4)`` w x y z, ``scales (N,3)`` log, ``opacities (N,)`` logit, ``sh0 (N,1,3)`` and
``shN (N,K-1,3)`` (the layout of gsplat's simple trainer, in the COLMAP frame of its data).
"""

from __future__ import annotations

import pickle
import zipfile
from collections.abc import Mapping
from pathlib import Path

import torch

from gsff_plugin.errors import InputFileError
from gsff_plugin.gaussians import Gaussians

SPLAT_KEYS = ("means", "quats", "scales", "opacities", "sh0")


def read_gsplat(path: str | Path) -> Gaussians:
    """Gaussians from a gsplat checkpoint, loaded with ``torch.load(weights_only=True)`` on the CPU."""
    try:
        checkpoint = torch.load(path, map_location="cpu", weights_only=True)
    except (pickle.UnpicklingError, RuntimeError, EOFError, zipfile.BadZipFile, OSError) as error:
        raise InputFileError(
            f"{path}: cannot load as a torch checkpoint ({str(error).splitlines()[0]}); expected a gsplat "
            "checkpoint (torch.save of a dict of tensors with 'splats'); a truncated copy gives this "
            "error too"
        ) from error
    return gaussians_from_splats(checkpoint, path)


def gaussians_from_splats(checkpoint: object, path: str | Path = "checkpoint") -> Gaussians:
    """Gaussians from a checkpoint dict with ``"splats"``, or from the splats dict itself."""
    splats = checkpoint.get("splats", checkpoint) if isinstance(checkpoint, Mapping) else None
    if not isinstance(splats, Mapping):
        raise InputFileError(
            f"{path}: expected a dict with 'splats' (a gsplat checkpoint), got {type(checkpoint)}"
        )
    missing = [key for key in SPLAT_KEYS if not isinstance(splats.get(key), torch.Tensor)]
    if missing:
        raise InputFileError(
            f"{path}: gsplat splats lack the tensors {missing} (found keys {sorted(splats)}); expected "
            f"{list(SPLAT_KEYS) + ['shN']} as gsplat's simple trainer saves them (appearance-model "
            "checkpoints with 'features'/'colors' instead of SH are not supported)"
        )
    sh_parts = [splats["sh0"].detach().float()]
    if isinstance(splats.get("shN"), torch.Tensor):
        sh_parts.append(splats["shN"].detach().float())
    if any(part.ndim != 3 for part in sh_parts) or len({(p.shape[0], p.shape[2]) for p in sh_parts}) != 1:
        raise InputFileError(
            f"{path}: gsplat 'sh0'/'shN' have shapes {[tuple(p.shape) for p in sh_parts]}; expected "
            "(N, 1, 3) and (N, K-1, 3)"
        )
    return Gaussians(
        means=splats["means"].detach().float(),
        quats=splats["quats"].detach().float(),
        log_scales=splats["scales"].detach().float(),
        opacity_logits=splats["opacities"].detach().float(),
        sh=torch.cat(sh_parts, dim=1),
    )
