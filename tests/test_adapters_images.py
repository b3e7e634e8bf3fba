"""Image sizes from the file header, against the arrays written; the pixel limit and special files."""

import os
import re
import struct
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest
from gsff_plugin.adapters.gaussians_io import load_gaussians
from gsff_plugin.adapters.images import image_size, read_rgb

from gsff_plugin.errors import InputFileError, InvalidConfigError


@pytest.mark.parametrize("suffix", [".png", ".jpg", ".bmp"])
def test_size_of_written_images(tmp_path, suffix):
    path = tmp_path / f"image{suffix}"
    assert cv2.imwrite(str(path), np.zeros((21, 37, 3), np.uint8))
    assert image_size(path) == (37, 21)


def test_missing_or_broken_files_are_a_clear_error(tmp_path):
    (tmp_path / "broken.png").write_bytes(b"not an image")
    for path in (tmp_path / "absent.png", tmp_path / "broken.png"):
        with pytest.raises(InputFileError, match=r"no such file|cannot decode the image"):
            image_size(path)


def _chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))


def _png_header(width: int, height: int) -> bytes:
    """The signature and IHDR chunk of an 8-bit RGB PNG of ``width x height``."""
    return b"\x89PNG\r\n\x1a\n" + _chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0))


def test_an_image_over_the_pixel_limit_is_refused_from_its_header(tmp_path):
    # 30000 x 20000 px would decode to 1.8 GB; only its header is read (no pixel data here at all)
    path = tmp_path / "bomb.png"
    path.write_bytes(_png_header(30000, 20000) + _chunk(b"IDAT", zlib.compress(b"\x00" * 4096)) + _chunk(b"IEND", b""))
    with pytest.raises(InputFileError, match=r"bomb.png: Image size \(600000000 pixels\) exceeds .*; not decoded"):
        read_rgb(path)
    # under Pillow's own limit, the project's (100 M pixels by default) speaks
    path.write_bytes(_png_header(12000, 9000) + _chunk(b"IDAT", zlib.compress(b"\x00" * 4096)) + _chunk(b"IEND", b""))
    with pytest.raises(InputFileError, match=r"12000x9000 is 108 M pixels, over the limit of 100 M; not decoded"):
        read_rgb(path)


def test_the_pixel_limit_is_a_setting(tmp_path, monkeypatch):
    path = tmp_path / "wide.png"
    assert cv2.imwrite(str(path), np.full((40, 50, 3), 7, np.uint8))
    monkeypatch.setenv("GSFF_MAX_IMAGE_PIXELS", "1999")
    with pytest.raises(InputFileError, match=r"50x40 .* over the limit .*GSFF_MAX_IMAGE_PIXELS"):
        read_rgb(path)
    monkeypatch.setenv("GSFF_MAX_IMAGE_PIXELS", "2000")
    assert read_rgb(path).shape == (40, 50, 3) and int(read_rgb(path)[0, 0, 0]) == 7
    monkeypatch.setenv("GSFF_MAX_IMAGE_PIXELS", "many")
    with pytest.raises(InvalidConfigError, match="GSFF_MAX_IMAGE_PIXELS='many' must be an integer >= 1"):
        read_rgb(path)


@pytest.mark.skipif(not hasattr(os, "mkfifo"), reason="named pipes need a POSIX system")
def test_special_files_are_named_before_any_read(tmp_path):
    # a pipe would block the read and a device would read without end: both are refused from their mode
    pipe = tmp_path / "query.png"
    os.mkfifo(pipe)
    (tmp_path / "a.png").symlink_to(tmp_path / "b.png")
    (tmp_path / "b.png").symlink_to(tmp_path / "a.png")
    (tmp_path / "gone.png").symlink_to(tmp_path / "nothing.png")
    (tmp_path / "folder.png").mkdir()
    cases = {pipe: "a named pipe, not an image file", tmp_path / "a.png": "a symbolic link loop; expected an image",
             tmp_path / "gone.png": "a dangling symbolic link", tmp_path / "folder.png": "a folder, not an image",
             tmp_path / "absent.png": "no such file; expected an image file"}
    if Path("/dev/zero").exists():
        cases[Path("/dev/zero")] = "a character device, not an image file"
    for path, message in cases.items():
        for read in (read_rgb, image_size):
            with pytest.raises(InputFileError, match=re.escape(f"{path}: {message}")):
                read(path)


def test_a_device_is_not_read_as_gaussians():
    if not Path("/dev/zero").exists():
        pytest.skip("no /dev/zero here")
    with pytest.raises(InputFileError, match=r"/dev/zero: a character device, not an Inria/nerfstudio 3DGS PLY"):
        load_gaussians("/dev/zero")
