"""Size checks of a binary COLMAP model, before pycolmap reads it.

pycolmap trusts the record counts of ``cameras.bin``, ``images.bin`` and ``points3D.bin``: an empty or
truncated file makes it reserve memory for a garbage count (gigabytes) or read past the end. Here every
record is walked with its own lengths (little-endian, COLMAP's layout), so a count, a 2D-point count or a
track length that the file's size cannot hold is an ``InputFileError`` naming the file. Memory: the file is
memory-mapped, nothing is decoded but the lengths (about 1 s per million points3D).

Records (bytes): cameras ``u32 id, i32 model, u64 width, u64 height, f64 params[n(model)]``; images
``u32 id, f64 q[4], f64 t[3], u32 camera_id, name NUL-terminated, u64 n2d, (f64 x, f64 y, i64 point3D_id)[n2d]``;
points3D ``u64 id, f64 xyz[3], u8 rgb[3], f64 error, u64 length, (u32 image_id, u32 point2D_idx)[length]``.
"""

from __future__ import annotations

import mmap
import struct
from collections.abc import Callable
from pathlib import Path

from gsff_plugin.errors import InputFileError

CAMERA_PARAMS = {0: 3, 1: 4, 2: 4, 3: 5, 4: 8, 5: 8, 6: 12, 7: 5, 8: 4, 9: 5, 10: 12, 11: 16}
"""COLMAP camera model id -> number of parameters (SIMPLE_PINHOLE 0 ... RAD_TAN_THIN_PRISM_FISHEYE 11)."""
_U64 = struct.Struct("<Q")
_CAMERA = struct.Struct("<IiQQ")
_IMAGE_FIXED = 4 + 7 * 8 + 4
_POINT_FIXED = 8 + 3 * 8 + 3 + 8


class _Truncated(Exception):
    """Raised by a walker: (index of the record that does not fit, what was read there)."""


def _walk_cameras(data: mmap.mmap, count: int) -> int:
    offset = 8
    for index in range(count):
        if offset + _CAMERA.size > len(data):
            raise _Truncated(index, "camera")
        _, model, width, height = _CAMERA.unpack_from(data, offset)
        if model not in CAMERA_PARAMS or not 0 < width < 1 << 20 or not 0 < height < 1 << 20:
            raise _Truncated(index, f"camera with model id {model} and size {width}x{height}")
        offset += _CAMERA.size + 8 * CAMERA_PARAMS[model]
        if offset > len(data):
            raise _Truncated(index, f"camera with {CAMERA_PARAMS[model]} parameters")
    return offset


def _walk_images(data: mmap.mmap, count: int) -> int:
    offset = 8
    for index in range(count):
        end = data.find(b"\0", offset + _IMAGE_FIXED)
        if end < 0 or end + 1 + 8 > len(data):
            raise _Truncated(index, "image")
        (num_points2d,) = _U64.unpack_from(data, end + 1)
        offset = end + 1 + 8 + 24 * num_points2d
        if offset > len(data):
            raise _Truncated(index, f"image with {num_points2d} 2D points")
    return offset


def _walk_points(data: mmap.mmap, count: int) -> int:
    offset, size = 8, len(data)
    for index in range(count):
        if offset + _POINT_FIXED + 8 > size:
            raise _Truncated(index, "point")
        (length,) = _U64.unpack_from(data, offset + _POINT_FIXED)
        offset += _POINT_FIXED + 8 + 8 * length
        if offset > size:
            raise _Truncated(index, f"point with a track of {length} elements")
    return offset


_WALKERS: dict[str, tuple[str, Callable[[mmap.mmap, int], int]]] = {
    "cameras.bin": ("cameras", _walk_cameras),
    "images.bin": ("images", _walk_images),
    "points3D.bin": ("points3D", _walk_points),
}


def check_binary_file(path: str | Path) -> int:
    """Walk one of ``cameras.bin``, ``images.bin``, ``points3D.bin`` (by name); returns its record count.

    InputFileError naming the file when it is empty, shorter than its records, or longer than them.
    """
    path = Path(path)
    what, walker = _WALKERS[path.name]
    fix = "re-export the model (e.g. colmap model_converter) or copy it again"
    size = path.stat().st_size
    if size < 8:
        raise InputFileError(
            f"{path}: {size} bytes, too short for a COLMAP {path.name} (8-byte count of {what}, then the "
            f"records); the file is empty or truncated: {fix}"
        )
    with path.open("rb") as handle, mmap.mmap(handle.fileno(), 0, access=mmap.ACCESS_READ) as data:
        (count,) = _U64.unpack_from(data, 0)
        try:
            end = walker(data, count)
        except _Truncated as error:
            index, record = error.args
            raise InputFileError(
                f"{path}: truncated or corrupt COLMAP file: the header announces {count} {what}, but "
                f"record {index} ({record}) does not fit in the file's {size} bytes; {fix}"
            ) from None
    if end != size:
        raise InputFileError(
            f"{path}: corrupt COLMAP file: {size - end} bytes after the {count} {what} its header "
            f"announces; {fix}"
        )
    return count


def check_binary_model(colmap_dir: str | Path) -> None:
    """``check_binary_file`` on each of the three binary model files present in ``colmap_dir``."""
    for name in _WALKERS:
        path = Path(colmap_dir) / name
        if path.is_file():
            check_binary_file(path)
