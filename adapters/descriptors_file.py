"""``descriptors.h5``, what ``gsff localize`` loads of a map folder: one layout per descriptor codec (``codec``).

Attrs ``format_version``, ``extractor``, ``max_size``, and ``codec`` (absent: ``float16``, every map written
before the codecs). Datasets:
- ``float16``: ``point3D_ids (M,) int64``, ``xyz (M,3) float64``, ``descriptors (M,D) float16``,
  ``scores (M,) float32``, ``parent_ids (M,) int64``, ``rgb (M,3) uint8``.
- ``pqN``: ``codes (M,N) uint8``, ``codebooks (N,256,D/N) float16`` (``codec.Encoding``), ``origin (3,) float64``,
  and gzip-compressed: ``xyz_offsets (M,3) float32`` (positions = origin + offsets), losslessly narrowed
  ``point3D_ids (M,) uint32`` and ``parent_ids (M,) int32`` (int64 where the values need it), ``scores (M,)
  float32``, ``rgb (M,3) uint8``.
- either layout, when the map has an inverted-file index (``query.coarse.CoarseQuantizer``): ``ivf_centroids (L,D)
  float32`` and gzip-compressed ``ivf_lists (M,) int32``.
"""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np

from ..codec import FLOAT16, Encoding, check_codec, unit_rows
from ..errors import MapFormatError
from ..gsff_map import GSFFMap
from ..query.coarse import CoarseQuantizer

PER_POINT = ("point3D_ids", "scores", "parent_ids", "rgb")
"""Datasets of one row per point in every layout, beside positions and descriptors."""
PACKED = {"compression": "gzip", "compression_opts": 9, "shuffle": True}
"""h5py filters (lossless) of a pqN layout's per-point datasets and of ``ivf_lists``, each stored as one chunk
(``_packed``)."""


def _narrow(values: np.ndarray, dtype) -> np.ndarray:
    """``values`` as ``dtype`` when that holds every one of them exactly, else unchanged."""
    info = np.iinfo(dtype)
    fits = not len(values) or (values.min() >= info.min and values.max() <= info.max)
    return values.astype(dtype) if fits else values


def _packed(f: h5py.File, name: str, data: np.ndarray) -> None:
    """``data`` as dataset ``name`` of ``f``, one chunk, ``PACKED``."""
    f.create_dataset(name, data=data, chunks=data.shape if data.size else None, **PACKED)


def write_descriptors(path: Path, gsff_map: GSFFMap, format_version: int) -> None:
    """Write ``gsff_map``'s points to ``path`` in the layout of its codec (module docstring)."""
    encoding = gsff_map.encoding
    with h5py.File(path, "w") as f:
        if encoding is None:
            f.create_dataset("point3D_ids", data=gsff_map.point_ids)
            f.create_dataset("xyz", data=gsff_map.xyz)
            f.create_dataset("descriptors", data=gsff_map.descriptors.astype(np.float16))
            f.create_dataset("scores", data=gsff_map.scores)
            f.create_dataset("parent_ids", data=gsff_map.parent_ids)
            f.create_dataset("rgb", data=gsff_map.rgb)
        else:
            f.attrs["codec"] = encoding.codec
            f.create_dataset("codes", data=encoding.codes)
            f.create_dataset("codebooks", data=encoding.codebooks)
            f.create_dataset("origin", data=encoding.origin)
            _packed(f, "xyz_offsets", encoding.offsets(gsff_map.xyz))
            _packed(f, "point3D_ids", _narrow(gsff_map.point_ids, np.uint32))
            _packed(f, "parent_ids", _narrow(gsff_map.parent_ids, np.int32))
            _packed(f, "scores", gsff_map.scores)
            _packed(f, "rgb", gsff_map.rgb)
        if gsff_map.coarse is not None:
            f.create_dataset("ivf_centroids", data=gsff_map.coarse.centroids)
            _packed(f, "ivf_lists", gsff_map.coarse.lists)
        f.attrs["format_version"] = format_version
        f.attrs["extractor"] = gsff_map.extractor
        f.attrs["max_size"] = gsff_map.max_size


def read_coarse(f: h5py.File, path: Path) -> CoarseQuantizer | None:
    """The inverted-file index stored in the open ``descriptors.h5`` ``f``, or None; one that does not hold
    together raises MapFormatError."""
    if "ivf_centroids" not in f and "ivf_lists" not in f:
        return None
    try:
        if "ivf_centroids" not in f or "ivf_lists" not in f:
            raise MapFormatError("inverted-file index: ivf_centroids and ivf_lists must both be stored")
        return CoarseQuantizer(f["ivf_centroids"][()], f["ivf_lists"][()])
    except MapFormatError as error:
        raise MapFormatError(f"{path}: {error}; write the map again with gsff compress (--ivf-lists N to index it, "
                             f"0 to drop the index)") from error


def read_descriptors(f: h5py.File, path: Path) -> tuple[dict, Encoding | None]:
    """The open ``descriptors.h5`` ``f`` at ``path`` as ``(arrays, encoding)``: ``arrays`` holds ``point3D_ids``,
    ``scores``, ``parent_ids``, ``rgb`` as stored, ``xyz (M,3) float64``, ``descriptors (M,D) float32`` unit
    rows (decoded for a pqN codec) and ``coarse`` (``read_coarse``). An unknown codec, codebooks that do not fit
    the codes, or a wrong shape raise MapFormatError; a missing dataset KeyError."""
    codec = f.attrs.get("codec", FLOAT16)
    codec = codec.decode() if isinstance(codec, bytes) else str(codec)
    check_codec(codec, f"{path}: codec")
    arrays = {name: f[name][()] for name in PER_POINT}
    arrays["coarse"] = read_coarse(f, path)
    if codec == FLOAT16:
        return {**arrays, "xyz": f["xyz"][()], "descriptors": unit_rows(f["descriptors"][()])}, None
    try:
        encoding = Encoding(codec, f["codes"][()], f["codebooks"][()], f["origin"][()])
    except MapFormatError as error:
        raise MapFormatError(f"{path}: {error}") from error
    offsets = f["xyz_offsets"][()]
    if offsets.shape != (len(encoding), 3):
        raise MapFormatError(f"{path}: xyz_offsets of shape {offsets.shape}, the codes hold {len(encoding)} points")
    return {**arrays, "xyz": encoding.positions(offsets), "descriptors": encoding.decode()}, encoding
