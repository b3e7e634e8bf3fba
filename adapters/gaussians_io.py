"""``load_gaussians``: one entry point for every 3DGS file this package reads, chosen from its content."""

from __future__ import annotations

from pathlib import Path

from gsff_plugin.errors import InputFileError
from gsff_plugin.gaussians import Gaussians

from .gsplat import read_gsplat
from .input_files import regular_file
from .nerfstudio import find_dataparser_transforms, missing_transforms_error, read_nerfstudio
from .ply import gaussians_from_ply, is_nerfstudio_ply, read_ply_data

FORMATS = ("auto", "inria", "gsplat", "nerfstudio")
_EXPECTED = "an Inria/nerfstudio 3DGS PLY or a gsplat checkpoint (torch.save of a dict with 'splats')"


def sniff_format(path: str | Path) -> str:
    """ "ply" or "torch" from the first bytes (PLY magic; torch zip archive or legacy pickle)."""
    path = regular_file(path, _EXPECTED)
    with path.open("rb") as stream:
        head = stream.read(8)
    if head.startswith((b"ply\n", b"ply\r\n")):
        return "ply"
    if head.startswith(b"PK\x03\x04") or head[:1] == b"\x80":
        return "torch"
    kind = "an empty file" if not head else f"a file starting with {head!r}"
    raise InputFileError(f"{path}: {kind}, of unknown format; expected {_EXPECTED}")


def load_gaussians(path: str | Path, format: str = "auto", transforms: str | Path | None = None) -> Gaussians:
    """Read and validate the Gaussians of ``path`` in the COLMAP frame.

    ``format``: "auto" (from the file: a PLY is a nerfstudio export when ``transforms`` is given or a
    ``dataparser_transforms.json`` lies beside it, an Inria PLY otherwise; a PLY with nerfstudio's header
    comment but no transforms is an error), "inria", "gsplat" or "nerfstudio". ``transforms``: nerfstudio's
    dataparser_transforms.json. Raises InputFileError (unknown, truncated, inconsistent file) or
    InvalidGaussiansError (non-finite values, zero quaternions), each naming ``path``.
    """
    if format not in FORMATS:
        raise ValueError(f"format must be one of {FORMATS}, got {format!r}")
    if transforms is not None and format not in ("auto", "nerfstudio"):
        raise ValueError(f"transforms applies to nerfstudio exports only, not to format {format!r}")
    kind = sniff_format(path)
    expected_kind = {"inria": "ply", "nerfstudio": "ply", "gsplat": "torch"}.get(format, kind)
    if kind != expected_kind:
        raise InputFileError(f"{path}: a {kind} file, but format={format!r} expects a {expected_kind} file")
    if kind == "torch":
        gaussians = read_gsplat(path)
    elif format == "nerfstudio" or transforms is not None:
        gaussians = read_nerfstudio(path, transforms)
    elif format == "auto" and find_dataparser_transforms(path) is not None:
        gaussians = read_nerfstudio(path)
    else:
        ply = read_ply_data(path)
        if format == "auto" and is_nerfstudio_ply(ply):
            raise missing_transforms_error(path)
        gaussians = gaussians_from_ply(ply, path)
    return gaussians.validate(source=str(path))
