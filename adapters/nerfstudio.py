"""nerfstudio splatfacto exports: an Inria-layout PLY in nerfstudio's normalised world.

nerfstudio maps the COLMAP world point ``x`` to ``x_ns = s * (R x + t)`` with ``[R | t]`` the 3x4
``transform`` and ``s`` the ``scale`` of its ``dataparser_transforms.json`` (saved in the training output
folder, e.g. ``outputs/<data>/splatfacto/<timestamp>/``). Reading inverts that map: means
``x = R^T (x_ns / s - t)``, rotations ``R^T R_n``, log-scales ``- log s``. Higher-order SH coefficients are
kept as they are (not rotated: only the view-independent DC colour is exact in the COLMAP frame).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import torch

from gsff_plugin.errors import InputFileError
from gsff_plugin.gaussians import Gaussians, matrix_to_quaternion

from .ply import gaussians_from_ply, read_ply_data

TRANSFORMS_NAME = "dataparser_transforms.json"


def find_dataparser_transforms(ply_path: str | Path) -> Path | None:
    """``dataparser_transforms.json`` in the PLY's folder, or None."""
    candidate = Path(ply_path).parent / TRANSFORMS_NAME
    return candidate if candidate.is_file() else None


def missing_transforms_error(ply_path: str | Path) -> InputFileError:
    """The error for a nerfstudio PLY whose dataparser_transforms.json was not found."""
    return InputFileError(
        f"{ply_path}: a nerfstudio export, whose Gaussians are in nerfstudio's normalised frame, not the "
        f"COLMAP frame; no {TRANSFORMS_NAME} beside it. Copy it next to the PLY or pass it explicitly "
        f"(transforms=... / --transforms); nerfstudio writes it into the training output folder "
        f"(outputs/<data>/splatfacto/<timestamp>/{TRANSFORMS_NAME})"
    )


def read_dataparser_transforms(path: str | Path) -> tuple[np.ndarray, np.ndarray, float]:
    """``(R (3,3), t (3,), s)`` float64 of a dataparser_transforms.json (``x_ns = s * (R x + t)``)."""
    try:
        data = json.loads(Path(path).read_text(encoding="utf-8"))
        matrix = np.asarray(data["transform"], dtype=np.float64)
        scale = float(data["scale"])
    except (OSError, ValueError, KeyError, TypeError) as error:
        raise InputFileError(
            f"{path}: cannot read nerfstudio's dataparser transforms ({error!r}); expected JSON with "
            '"transform" (3x4 list) and "scale" (number)'
        ) from error
    if matrix.shape not in ((3, 4), (4, 4)) or not np.isfinite(matrix).all():
        raise InputFileError(
            f"{path}: 'transform' has shape {matrix.shape} or non-finite values; expected 3x4"
        )
    rotation, translation = matrix[:3, :3], matrix[:3, 3]
    if np.abs(rotation.T @ rotation - np.eye(3)).max() > 1e-4 or np.linalg.det(rotation) < 0:
        raise InputFileError(f"{path}: 'transform'[:3, :3] is not a rotation (orthonormal, det +1)")
    if not (math.isfinite(scale) and scale > 0):
        raise InputFileError(f"{path}: 'scale' is {scale}; expected a positive number")
    return rotation, translation, scale


def read_nerfstudio(path: str | Path, transforms: str | Path | None = None) -> Gaussians:
    """Gaussians of a splatfacto PLY mapped back to the COLMAP frame (not validated: see ``load_gaussians``).

    ``transforms`` is the dataparser_transforms.json; by default the one beside the PLY.
    """
    transforms = transforms if transforms is not None else find_dataparser_transforms(path)
    if transforms is None:
        raise missing_transforms_error(path)
    rotation, translation, scale = read_dataparser_transforms(transforms)
    gaussians = gaussians_from_ply(read_ply_data(path), path)
    return similarity_transform(gaussians, 1.0 / scale, rotation.T, -rotation.T @ translation)


def similarity_transform(
    gaussians: Gaussians, scale: float, rotation: np.ndarray, translation: np.ndarray
) -> Gaussians:
    """Gaussians moved by ``x -> scale * rotation @ x + translation`` (computed in float64).

    Quaternions are left-multiplied by the rotation's (norms kept), log-scales shifted by ``log(scale)``;
    opacities and SH coefficients are unchanged.
    """
    r = torch.as_tensor(np.asarray(rotation, dtype=np.float64))
    t = torch.as_tensor(np.asarray(translation, dtype=np.float64))
    dtype = gaussians.means.dtype
    means = scale * gaussians.means.double() @ r.T + t
    quats = quaternion_multiply(matrix_to_quaternion(r[None])[0], gaussians.quats.double())
    return Gaussians(
        means=means.to(dtype),
        quats=quats.to(dtype),
        log_scales=(gaussians.log_scales.double() + math.log(scale)).to(dtype),
        opacity_logits=gaussians.opacity_logits.clone(),
        sh=gaussians.sh.clone(),
    )


def quaternion_multiply(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Hamilton product ``a * b`` of quaternions w, x, y, z (broadcasting over leading dimensions)."""
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        dim=-1,
    )
