"""COLMAP models (through pycolmap 4.2.1) to and from ``View`` lists.

Cameras: SIMPLE_PINHOLE and PINHOLE are used as they are. SIMPLE_RADIAL, RADIAL and OPENCV are
undistorted to the pinhole camera with the same focal length(s) and principal point: the View keeps that
pinhole ``K`` and the OpenCV coefficients ``(k1, k2, p1, p2)`` in ``View.distortion``;
``images.load_image`` resamples each image with ``cv2.initUndistortRectifyMap`` / ``cv2.remap`` so that it
matches ``K``. Other models raise UnsupportedCameraError.
"""

from __future__ import annotations

import shutil
import tempfile
from collections import Counter
from collections.abc import Iterable
from pathlib import Path

import numpy as np
import pycolmap

from gsff_plugin import logger
from gsff_plugin.errors import InputFileError, NameMismatchError, UnsupportedCameraError
from gsff_plugin.views import View, scale_intrinsics, working_size

from .atomic import atomic_folder
from .colmap_files import check_binary_file, check_binary_model

# Model name -> indices of (k1, k2, p1, p2) in the camera's params (None: that coefficient is 0).
_DISTORTION_PARAMS = {
    "SIMPLE_PINHOLE": (None, None, None, None),
    "PINHOLE": (None, None, None, None),
    "SIMPLE_RADIAL": (3, None, None, None),
    "RADIAL": (3, 4, None, None),
    "OPENCV": (4, 5, 6, 7),
}
SUPPORTED_CAMERA_MODELS = tuple(_DISTORTION_PARAMS)


def pose_matrix(rigid: pycolmap.Rigid3d) -> np.ndarray:
    """The (4,4) float64 matrix of a pycolmap ``Rigid3d`` (an image's ``cam_from_world()``: world-to-camera)."""
    matrix = np.eye(4)
    matrix[:3] = rigid.matrix()
    return matrix


def pinhole_and_distortion(camera: pycolmap.Camera) -> tuple[np.ndarray, tuple[float, ...]]:
    """``(K (3,3) float64, (k1, k2, p1, p2) or ())`` of a camera at its own resolution."""
    if camera.model_name not in _DISTORTION_PARAMS:
        raise UnsupportedCameraError(
            f"camera {camera.camera_id}: model {camera.model_name} is not supported; use one of "
            f"{SUPPORTED_CAMERA_MODELS} (undistort the images first, e.g. with `colmap image_undistorter`)"
        )
    params = np.asarray(camera.params, dtype=np.float64)
    coefficients = tuple(
        0.0 if i is None else float(params[i]) for i in _DISTORTION_PARAMS[camera.model_name]
    )
    return np.asarray(camera.calibration_matrix(), dtype=np.float64), coefficients if any(
        coefficients
    ) else ()


def read_cameras(path: str | Path) -> dict[int, pycolmap.Camera]:
    """Camera id -> camera of a COLMAP ``cameras.bin`` or ``cameras.txt`` read on its own (a folder without
    ``images``, as some datasets ship it). pycolmap reads whole models only: the file is read beside the other
    files of an empty model in a temporary folder. InputFileError if it is missing, truncated or unreadable."""
    path = Path(path)
    if path.name not in ("cameras.bin", "cameras.txt") or not path.is_file():
        raise InputFileError(f"{path}: expected a COLMAP cameras.bin or cameras.txt file")
    if path.suffix == ".bin":
        check_binary_file(path)
    with tempfile.TemporaryDirectory(prefix="gsff-cameras-") as tmp:
        empty = pycolmap.Reconstruction()
        if path.suffix == ".bin":
            empty.write_binary(tmp)
        else:
            empty.write_text(tmp)
        shutil.copyfile(path, Path(tmp) / path.name)
        try:
            cameras = pycolmap.Reconstruction(tmp).cameras
        except (ValueError, RuntimeError) as error:
            raise InputFileError(f"{path}: cannot read the COLMAP cameras ({error})") from error
        return {camera_id: pycolmap.Camera(camera.todict()) for camera_id, camera in cameras.items()}


def read_reconstruction(colmap_dir: str | Path) -> pycolmap.Reconstruction:
    """A COLMAP model (binary or text) from a folder; InputFileError if the folder holds no model or a binary
    file whose record counts its size cannot hold (``colmap_files``: checked before pycolmap reads it)."""
    colmap_dir = Path(colmap_dir)
    if not any((colmap_dir / f"images.{ext}").is_file() for ext in ("bin", "txt")):
        hint = [
            str(p.parent)
            for p in sorted(colmap_dir.glob("*/images.*")) + sorted(colmap_dir.glob("*/*/images.*"))
        ]
        raise InputFileError(
            f"{colmap_dir}: no COLMAP model here (no images.bin or images.txt); expected the folder "
            "that holds cameras, images and points3D (.bin or .txt)" + (f", e.g. {hint[0]}" if hint else "")
        )
    check_binary_model(colmap_dir)
    try:
        return pycolmap.Reconstruction(str(colmap_dir))
    except (ValueError, RuntimeError) as error:
        raise InputFileError(f"{colmap_dir}: cannot read the COLMAP model ({error})") from error


def views_from_reconstruction(
    reconstruction: pycolmap.Reconstruction,
    images_dir: str | Path,
    max_size: int = 640,
    names: Iterable[str] | None = None,
) -> list[View]:
    """Views of the registered images (all, or those in ``names``), sorted by name; image files not checked.
    NameMismatchError when two registered images have one name.

    ``K`` is the (undistorted) pinhole camera scaled to the working size (longest edge ``max_size``).
    """
    registered = [image for image in reconstruction.images.values() if image.has_pose]
    names_seen = Counter(image.name for image in registered)
    repeated = sorted(name for name, count in names_seen.items() if count > 1)
    if repeated:
        raise NameMismatchError(
            f"{len(repeated)} image names stand more than once among the registered images of the COLMAP model, "
            f"e.g. {repeated[:5]}: each image file has one pose; remove the duplicates (a merged model?)"
        )
    images = {image.name: image for image in registered}
    skipped = reconstruction.num_images() - len(images)
    if skipped:
        logger.info("%d images of the COLMAP model have no pose and are skipped", skipped)
    if names is not None:
        names = sorted(set(names))
        unknown = [name for name in names if name not in images]
        if unknown:
            raise NameMismatchError(
                f"{len(unknown)} requested images are not registered in the COLMAP model: {unknown[:10]}"
                + (" ..." if len(unknown) > 10 else "")
            )
        images = {name: images[name] for name in names}
    intrinsics = {
        camera_id: pinhole_and_distortion(reconstruction.cameras[camera_id])
        for camera_id in {image.camera_id for image in images.values()}
    }
    views = []
    for name in sorted(images):
        image = images[name]
        camera = reconstruction.cameras[image.camera_id]
        K, distortion = intrinsics[image.camera_id]
        source_size = (int(camera.width), int(camera.height))
        size = working_size(*source_size, max_size)
        cam_from_world = pose_matrix(image.cam_from_world())
        views.append(
            View(
                name=name,
                image_path=Path(images_dir) / name,
                K=scale_intrinsics(K, source_size, size),
                cam_from_world=cam_from_world,
                width=size[0],
                height=size[1],
                source_size=source_size,
                distortion=distortion,
            )
        )
    return views


def load_views(
    colmap_dir: str | Path, images_dir: str | Path, max_size: int = 640, names: Iterable[str] | None = None
) -> list[View]:
    """The registered views of a COLMAP model, sorted by name, at the working resolution ``max_size``.

    Raises InputFileError for a folder without a model or for missing image files (one error listing them),
    UnsupportedCameraError for a camera model outside ``SUPPORTED_CAMERA_MODELS``.
    """
    views = views_from_reconstruction(read_reconstruction(colmap_dir), images_dir, max_size, names)
    missing = [view.name for view in views if not view.image_path.is_file()]
    if missing:
        raise InputFileError(
            f"{images_dir}: {len(missing)} of {len(views)} images of the COLMAP model {colmap_dir} "
            "are missing: "
            f"{missing[:10]}"
            + (f" and {len(missing) - 10} more" if len(missing) > 10 else "")
            + "; image names in the model are paths relative to the images folder"
        )
    return views


def write_colmap_model(
    out_dir: str | Path,
    views: list[View],
    points_xyz: np.ndarray | None = None,
    points_rgb: np.ndarray | None = None,
    overwrite: bool = False,
    camera: pycolmap.Camera | None = None,
) -> pycolmap.Reconstruction:
    """Write views as a binary COLMAP model: PINHOLE cameras (``K``, width, height of each view; views with
    equal intrinsics share a camera), images with their poses, and optionally ``points_xyz (N,3)`` with
    ``points_rgb (N,3) uint8`` as points3D without tracks. ``camera``: one COLMAP camera (any model, its
    distortion kept) that every image is written with instead, as camera 1; the views' ``K`` are then unused.
    The folder is written atomically; an existing ``out_dir`` raises OutputExistsError unless ``overwrite``
    (then it is replaced as a whole).
    """
    reconstruction = pycolmap.Reconstruction()
    camera_ids: dict[tuple, int] = {}
    if camera is not None:
        shared = pycolmap.Camera(camera.todict())
        shared.camera_id = 1
        reconstruction.add_camera_with_trivial_rig(shared)
    for image_id, view in enumerate(views, start=1):
        K = np.asarray(view.K, dtype=np.float64)
        key = (view.width, view.height, K[0, 0], K[1, 1], K[0, 2], K[1, 2])
        if camera is not None:
            camera_ids[key] = 1
        elif key not in camera_ids:
            camera_ids[key] = len(camera_ids) + 1
            reconstruction.add_camera_with_trivial_rig(
                pycolmap.Camera(
                    model="PINHOLE",
                    width=view.width,
                    height=view.height,
                    params=list(key[2:]),
                    camera_id=camera_ids[key],
                )
            )
        image = pycolmap.Image(name=view.name, camera_id=camera_ids[key], image_id=image_id)
        reconstruction.add_image_with_trivial_frame(
            image, pycolmap.Rigid3d(np.asarray(view.cam_from_world)[:3, :4])
        )
    if points_xyz is not None:
        xyz = np.asarray(points_xyz, dtype=np.float64).reshape(-1, 3)
        rgb = (
            np.full((len(xyz), 3), 128, dtype=np.uint8)
            if points_rgb is None
            else np.asarray(points_rgb, dtype=np.uint8).reshape(len(xyz), 3)
        )
        for point, color in zip(xyz, rgb, strict=True):
            reconstruction.add_point3D(point, pycolmap.Track(), color)
    with atomic_folder(out_dir, overwrite=overwrite) as tmp:
        reconstruction.write(str(tmp))
    return reconstruction
