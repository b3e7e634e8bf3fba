"""A dataset scene's COLMAP files made ready for a build and for localization (the dataset pipelines,
``gsff_plugin.pipelines.cambridge`` / ``sevenscenes``): cameras rescaled to the size of the image files, a
training model limited to some images, missing images named.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

import pycolmap

from gsff_plugin.errors import InputFileError, NameMismatchError, UnsupportedCameraError

from .atomic import atomic_folder
from .colmap import read_reconstruction
from .images import image_size


def scaled_camera(camera: pycolmap.Camera, width: int, height: int, where: str = "") -> pycolmap.Camera:
    """A copy of ``camera`` for its images resized to ``width`` x ``height``: focal lengths and principal point
    scaled (COLMAP pixel convention, corner at 0), distortion unchanged. The aspect ratio must be kept (within one
    pixel), as hloc's Cambridge pipeline requires."""
    if abs(height - camera.height * width / camera.width) > 1.0:
        raise UnsupportedCameraError(
            f"{where}: the image is {width}x{height} but its camera is {camera.width}x{camera.height} (another "
            "aspect ratio); give the images the camera model was made for"
        )
    scaled = pycolmap.Camera(camera.todict())
    if (width, height) != (camera.width, camera.height):
        scaled.rescale(width, height)
    return scaled


def missing_images(images_dir: Path, names: Iterable[str]) -> list[str]:
    """The names with no file under ``images_dir``."""
    return [name for name in names if not (images_dir / name).is_file()]


def require_images(images_dir: Path, names: list[str], what: str) -> None:
    """InputFileError listing the ``what`` images missing from ``images_dir``."""
    missing = missing_images(images_dir, names)
    if missing:
        raise InputFileError(
            f"{images_dir}: {len(missing)} of {len(names)} {what} images are missing, e.g. {missing[:5]}; "
            "give the scene folder of the dataset in its original layout"
        )


def write_training_model(
    source_dir: str | Path, images_dir: str | Path, out_dir: str | Path, keep: Iterable[str] | None = None
) -> int:
    """Write the registered images of the COLMAP model ``source_dir`` named in ``keep`` (all if None) to
    ``out_dir``, cameras rescaled to the size of their image files (:func:`scaled_camera`). The other images are
    de-registered as COLMAP does (their observations leave the tracks; points left with fewer than two go), so
    they are not written. ``out_dir`` is replaced atomically. Returns the number of images written."""

    reconstruction = read_reconstruction(source_dir)
    registered = {image.name: image for image in reconstruction.images.values() if image.has_pose}
    names = sorted(registered) if keep is None else sorted(set(keep))
    unknown = [name for name in names if name not in registered]
    if unknown:
        raise NameMismatchError(
            f"{source_dir}: {len(unknown)} training images are not registered in this COLMAP model, e.g. "
            f"{unknown[:5]}; give the model of this scene's training images"
        )
    kept = set(names)
    for name, image in registered.items():
        if name not in kept:
            reconstruction.deregister_frame(image.frame_id)
    images_dir = Path(images_dir)
    require_images(images_dir, names, "training")
    sizes: dict[int, tuple[tuple[int, int], str]] = {}
    for name in names:
        camera_id, size = registered[name].camera_id, image_size(images_dir / name)
        first = sizes.setdefault(camera_id, (size, name))
        if first[0] != size:
            raise InputFileError(
                f"{images_dir}: {name} is {size[0]}x{size[1]} but {first[1]}, of the same camera {camera_id}, is "
                f"{first[0][0]}x{first[0][1]}; images of one camera must have one size"
            )
    for camera_id, ((width, height), name) in sizes.items():
        camera = reconstruction.cameras[camera_id]
        scaled = scaled_camera(camera, width, height, where=str(images_dir / name))
        camera.width, camera.height, camera.params = scaled.width, scaled.height, scaled.params
    write_reconstruction(reconstruction, out_dir)
    return len(names)


def write_reconstruction(reconstruction: pycolmap.Reconstruction, out_dir: str | Path) -> None:
    """Write a COLMAP model (binary) to ``out_dir``, replacing it atomically."""
    with atomic_folder(out_dir, overwrite=True) as tmp:
        reconstruction.write(str(tmp))
