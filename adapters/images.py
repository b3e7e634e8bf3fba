"""Images for a ``View``: read, resized to the working resolution and undistorted to the view's pinhole ``K``.

Order: the file is resized (cv2.INTER_AREA) to ``view.width x view.height``, then, for a camera with
distortion, resampled (bilinear, black outside) through ``cv2.initUndistortRectifyMap`` with the view's
coefficients and ``K`` as both the distorted camera's and the new camera's matrix. Distortion acts on
normalised coordinates, so the coefficients hold at any resolution. OpenCV puts pixel centres at integers,
COLMAP at +0.5: the matrices handed to OpenCV have their principal point moved by -0.5.
"""

from __future__ import annotations

import functools
import os
import warnings
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import cv2
import numpy as np
import PIL.Image
import torch

from gsff_plugin.errors import InputFileError, InvalidConfigError
from gsff_plugin.progress import progress
from gsff_plugin.views import View

from .input_files import regular_file

PNG_END = b"\x00\x00\x00\x00IEND\xaeB`\x82"
"""The IEND chunk every complete PNG ends with."""
MAX_PIXELS = 100_000_000
"""Most pixels (width x height) of an image that is decoded; ``GSFF_MAX_IMAGE_PIXELS`` raises or lowers it."""
MAX_PIXELS_VARIABLE = "GSFF_MAX_IMAGE_PIXELS"


def max_pixels() -> int:
    """The pixel limit of decoded images: ``$GSFF_MAX_IMAGE_PIXELS`` if set (an integer >= 1), else MAX_PIXELS."""
    text = os.environ.get(MAX_PIXELS_VARIABLE)
    if text is None:
        return MAX_PIXELS
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise InvalidConfigError(f"{MAX_PIXELS_VARIABLE}={text!r} must be an integer >= 1 (pixels)")
    return value


def _header_size(path: Path) -> tuple[int, int] | None:
    """(width, height) from the file's header (Pillow, nothing decoded), or None for a file Pillow cannot
    identify. Pillow refuses by itself a header of more than twice ``PIL.Image.MAX_IMAGE_PIXELS`` pixels (about
    179 M): that is an InputFileError too, whatever ``max_pixels()`` says."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", PIL.Image.DecompressionBombWarning)
            with PIL.Image.open(path) as image:
                return image.size
    except PIL.UnidentifiedImageError:
        return None
    except PIL.Image.DecompressionBombError as error:
        raise InputFileError(f"{path}: {error}; not decoded") from None
    except OSError as error:
        raise InputFileError(f"{path}: cannot read the image ({error})") from None


def check_pixels(path: Path, width: int, height: int) -> None:
    """InputFileError when a ``width x height`` image is over the pixel limit (``max_pixels``)."""
    limit = max_pixels()
    if width * height > limit:
        raise InputFileError(
            f"{path}: {width}x{height} is {width * height / 1e6:.0f} M pixels, over the limit of {limit / 1e6:g} M; "
            f"not decoded (set {MAX_PIXELS_VARIABLE} to a larger number of pixels to read it)"
        )


def truncation(data: bytes) -> str | None:
    """Why the bytes of a JPEG or PNG file are cut short (OpenCV decodes those silently as grey), else None.

    JPEG: the last end-of-image marker (FF D9) must follow the last start-of-scan (FF DA; entropy-coded data
    never holds either, a thumbnail's pair comes earlier); PNG: the file must end with its IEND chunk.
    """
    if data.startswith(b"\xff\xd8") and data.rfind(b"\xff\xd9") < data.rfind(b"\xff\xda"):
        return "a truncated JPEG (no end-of-image marker after its last scan)"
    if data.startswith(b"\x89PNG") and not data.endswith(PNG_END):
        return "a truncated PNG (it does not end with the IEND chunk)"
    return None


def read_rgb(path: str | Path) -> np.ndarray:
    """(H,W,3) uint8 RGB of an image file as stored (EXIF orientation ignored, like COLMAP).

    InputFileError for a missing, empty, truncated (``truncation``) or undecodable file, one that is not a
    regular file (``input_files.regular_file``), or one whose header gives more than ``max_pixels()`` pixels.
    """
    path = regular_file(path, "an image file")
    size = _header_size(path)
    if size is not None:
        check_pixels(path, *size)
    try:
        data = path.read_bytes()
    except OSError as error:
        raise InputFileError(f"{path}: cannot read the image ({error.strerror})") from None
    reason = "an empty file" if not data else truncation(data)
    image = None if reason else cv2.imdecode(
        np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION
    )
    if image is None:
        raise InputFileError(
            f"{path}: cannot decode the image ({reason or 'not an image file OpenCV reads'}); copy or export "
            "it again"
        )
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def image_size(path: str | Path) -> tuple[int, int]:
    """(width, height) of an image file as stored (EXIF orientation ignored), from its header (Pillow) without
    decoding it; files Pillow cannot identify are decoded (``read_rgb``). The errors of ``read_rgb``."""
    size = _header_size(regular_file(path, "an image file"))
    if size is None:
        height, width = read_rgb(path).shape[:2]
        return width, height
    return size


def check_size(view: View, width: int, height: int) -> None:
    """InputFileError when a ``width x height`` image has another aspect ratio than ``view``'s camera."""
    reference = view.source_size or (view.width, view.height)
    if abs(width * reference[1] - height * reference[0]) > 0.01 * width * reference[1]:
        raise InputFileError(
            f"{view.image_path}: image is {width}x{height} but its camera is {reference[0]}x{reference[1]} "
            "(different aspect ratio): wrong images folder, or images rotated (EXIF orientation)?"
        )


def check_images(views: Sequence[View], threads: int = 4) -> None:
    """Decode every view's image (``read_rgb``) and check its size (``check_size``), before a build's work.

    One InputFileError listing every bad image (at most 10 named). Decoding runs in ``threads`` threads.
    """
    def problem(view: View) -> str | None:
        try:
            image = read_rgb(view.image_path)
            check_size(view, image.shape[1], image.shape[0])
        except InputFileError as error:
            return str(error)
        return None

    with ThreadPoolExecutor(threads) as pool:
        found = [p for p in progress(pool.map(problem, views), "checking images", len(views), "image") if p]
    if found:
        more = f"; and {len(found) - 10} more" if len(found) > 10 else ""
        raise InputFileError(f"{len(found)} of {len(views)} training images are bad: " + "; ".join(found[:10]) + more)


def to_tensor(image: np.ndarray) -> torch.Tensor:
    """(H,W,3) uint8 RGB -> (3,H,W) float32 in [0, 1]."""
    return torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1).float().div_(255.0)


def read_image(path: str | Path) -> torch.Tensor:
    """(3,H,W) float32 RGB in [0, 1] of an image file as stored (no resize): a query image."""
    return to_tensor(read_rgb(path))


def load_image(view: View) -> torch.Tensor:
    """(3, view.height, view.width) float32 RGB in [0, 1] matching ``view.K`` (see the module docstring)."""
    image = read_rgb(view.image_path)
    height, width = image.shape[:2]
    check_size(view, width, height)
    if (width, height) != (view.width, view.height):
        image = cv2.resize(image, (view.width, view.height), interpolation=cv2.INTER_AREA)
    if view.distortion:
        map_x, map_y = undistortion_maps(view)
        image = cv2.remap(
            image, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0
        )
    return to_tensor(image)


def undistortion_maps(view: View) -> tuple[np.ndarray, np.ndarray]:
    """(H,W) float32 maps: the distorted image position (OpenCV convention, centres at integers) that each
    pixel of the undistorted working-resolution image samples."""
    K = np.asarray(view.K, dtype=np.float64)
    return _maps(tuple(K.ravel().tolist()), tuple(view.distortion), view.width, view.height)


@functools.lru_cache(maxsize=8)
def _maps(
    K: tuple[float, ...], distortion: tuple[float, ...], width: int, height: int
) -> tuple[np.ndarray, ...]:
    matrix = np.asarray(K).reshape(3, 3) - np.array([[0, 0, 0.5], [0, 0, 0.5], [0, 0, 0]])
    map_x, map_y = cv2.initUndistortRectifyMap(
        matrix, np.asarray(distortion), None, matrix, (width, height), cv2.CV_32FC1
    )
    map_x.setflags(write=False)
    map_y.setflags(write=False)
    return map_x, map_y


def load_texture_images(paths: Sequence[str | Path], max_size: int = 1024) -> list[torch.Tensor]:
    """Read photos to ``(3, H, W)`` float32 RGB textures in [0, 1], longest edge at most ``max_size``."""
    textures = []
    for path in paths:
        bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if bgr is None:
            raise InputFileError(f"{path}: cannot read it as an image; give PNG or JPEG files as texture_images")
        h, w = bgr.shape[:2]
        scale = min(1.0, max_size / max(h, w))
        if scale < 1.0:
            bgr = cv2.resize(bgr, (max(1, round(w * scale)), max(1, round(h * scale))), interpolation=cv2.INTER_AREA)
        rgb = torch.from_numpy(bgr[..., ::-1].copy()).permute(2, 0, 1).float() / 255.0
        textures.append(rgb.contiguous())
    return textures
