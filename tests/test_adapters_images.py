"""Image sizes from the file header, against the arrays written."""

import cv2
import numpy as np
import pytest
from gsff_plugin.adapters.images import image_size

from gsff_plugin.errors import InputFileError


@pytest.mark.parametrize("suffix", [".png", ".jpg", ".bmp"])
def test_size_of_written_images(tmp_path, suffix):
    path = tmp_path / f"image{suffix}"
    assert cv2.imwrite(str(path), np.zeros((21, 37, 3), np.uint8))
    assert image_size(path) == (37, 21)


def test_missing_or_broken_files_are_a_clear_error(tmp_path):
    (tmp_path / "broken.png").write_bytes(b"not an image")
    for path in (tmp_path / "absent.png", tmp_path / "broken.png"):
        with pytest.raises(InputFileError, match=r"cannot (read|decode) the image"):
            image_size(path)
