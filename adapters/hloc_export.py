"""The map folder's hloc export: ``sparse/`` (a COLMAP binary model) and ``features.h5`` (hloc's layout), the
layouts in ``map_io``'s docstring. ``write_export`` writes them from a map's points and tracks, ``read_tracks``
reads the tracks back, ``read_export`` the map they hold (``gsff compress --track-views`` re-writes it with
shorter tracks).

Keypoint i of a view is the view's i-th track entry in map-row order; the export holds the points before any
descriptor codec: float64 positions and float16 descriptors.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import h5py
import numpy as np
import pycolmap

from ..errors import MapFormatError
from ..gsff_map import GSFFMap, Observations
from ..views import View

SPARSE_DIR = "sparse"
FEATURES_FILE = "features.h5"
HLOC_OFFSET = 0.5
"""hloc keypoint = COLMAP pixel coordinate - 0.5."""


def _keypoint_indices(observations: Observations, num_views: int) -> tuple[np.ndarray, np.ndarray]:
    """Per entry, its index among its view's keypoints (ordered by map row), and each view's entry order."""
    order = np.argsort(observations.view_ids, kind="stable")
    counts = np.bincount(observations.view_ids, minlength=num_views)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    index = np.empty(len(observations), dtype=np.int64)
    index[order] = np.arange(len(observations)) - np.repeat(starts, counts)
    return index, np.split(order, np.cumsum(counts)[:-1])


def _pinhole_params(view: View) -> tuple[float, float, float, float]:
    K = np.asarray(view.K, dtype=np.float64)
    if K[0, 1] != 0 or np.any(K[1, :1] != 0) or np.any(K[2] != (0, 0, 1)):
        raise MapFormatError(
            f"view {view.name}: K {K.tolist()} is not a pinhole matrix (no skew, last row 0 0 1)"
        )
    return float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])


def _build_reconstruction(
    gsff_map: GSFFMap, kp_index: np.ndarray, view_entries: list, poses: list[pycolmap.Rigid3d]
) -> pycolmap.Reconstruction:
    obs = gsff_map.observations
    rec = pycolmap.Reconstruction()
    camera_ids: dict[tuple, int] = {}
    for image_id, (view, entries, pose) in enumerate(zip(gsff_map.views, view_entries, poses, strict=True), start=1):
        key = (*_pinhole_params(view), view.width, view.height)
        if key not in camera_ids:
            camera = pycolmap.Camera(model="PINHOLE", width=view.width, height=view.height, params=key[:4])
            camera.camera_id = camera_ids[key] = len(camera_ids) + 1
            rec.add_camera_with_trivial_rig(camera)
        image = pycolmap.Image(
            name=view.name, camera_id=camera_ids[key], image_id=image_id, keypoints=obs.pixels_xy[entries]
        )
        rec.add_image_with_trivial_frame(image, pose)
    image_ids = (obs.view_ids + 1).tolist()
    kp_list = kp_index.tolist()
    offsets = obs.offsets.tolist()
    for row, point_id in enumerate(gsff_map.point_ids.tolist()):
        track = pycolmap.Track(
            [pycolmap.TrackElement(image_ids[e], kp_list[e]) for e in range(offsets[row], offsets[row + 1])]
        )
        point = pycolmap.Point3D(xyz=gsff_map.xyz[row], track=track, color=gsff_map.rgb[row])
        rec.add_point3D_with_id(point_id, point)
    return rec


def _write_features(path: Path, gsff_map: GSFFMap, view_entries: list) -> None:
    obs = gsff_map.observations
    rows = obs.point_rows
    with h5py.File(path, "w") as f:
        for view, entries in zip(gsff_map.views, view_entries, strict=True):
            group = f.create_group(view.name)
            group.create_dataset("keypoints", data=(obs.pixels_xy[entries] - HLOC_OFFSET).astype(np.float32))
            group.create_dataset("descriptors", data=gsff_map.descriptors[rows[entries]].T.astype(np.float16))
            group.create_dataset("scores", data=obs.weights[entries])
            group.create_dataset("image_size", data=np.array([view.width, view.height], dtype=np.int64))


def write_export(folder: Path, export_map: GSFFMap, poses: list[pycolmap.Rigid3d] | None = None) -> None:
    """Write ``folder/sparse/`` and ``folder/features.h5`` of ``export_map``'s points, views and tracks (every
    point with at least one observation). ``poses``: each view's world-to-camera pose as COLMAP stores it (default:
    from the views' ``cam_from_world``)."""
    kp_index, view_entries = _keypoint_indices(export_map.observations, len(export_map.views))
    if poses is None:
        poses = [pycolmap.Rigid3d(np.asarray(view.cam_from_world)[:3, :4]) for view in export_map.views]
    rec = _build_reconstruction(export_map, kp_index, view_entries, poses)
    (folder / SPARSE_DIR).mkdir()
    rec.write(folder / SPARSE_DIR)
    _write_features(folder / FEATURES_FILE, export_map, view_entries)


def read_tracks(
    rec: pycolmap.Reconstruction, features_path: Path, point_ids: np.ndarray
) -> Observations:
    """Tracks from the COLMAP images' points2D (xy, point3D id), weights from features.h5 ``scores``."""
    id_order = np.argsort(point_ids)
    rows, view_ids, pixels, weights = [], [], [], []
    with h5py.File(features_path, "r") as f:
        for view_index, image_id in enumerate(sorted(rec.images)):
            image = rec.image(image_id)
            pairs = [(p.xy, p.point3D_id if p.has_point3D() else -1) for p in image.points2D]
            xy = np.array([p[0] for p in pairs], dtype=np.float64).reshape(-1, 2)
            ids = np.array([p[1] for p in pairs], dtype=np.int64)
            key = f"{image.name}/scores"
            if key not in f or len(f[key]) != len(ids):
                raise MapFormatError(
                    f"{features_path}: no scores matching the {len(ids)} keypoints of {image.name}"
                )
            found = np.searchsorted(point_ids, ids, sorter=id_order).clip(max=len(point_ids) - 1)
            if len(ids) and not np.array_equal(point_ids[id_order[found]], ids):
                raise MapFormatError(
                    f"{features_path.parent}: {image.name} has keypoints of unknown point3D ids"
                )
            rows.append(id_order[found])
            view_ids.append(np.full(len(ids), view_index))
            pixels.append(xy)
            weights.append(np.asarray(f[key], dtype=np.float32))
    rows, view_ids = (
        np.concatenate(rows or [[]]).astype(np.int64),
        np.concatenate(view_ids or [[]]).astype(np.int64),
    )
    order = np.lexsort((view_ids, rows))
    offsets = np.concatenate([[0], np.cumsum(np.bincount(rows, minlength=len(point_ids)))])
    return Observations(
        offsets,
        view_ids[order],
        np.concatenate(pixels or [np.zeros((0, 2))])[order],
        np.concatenate(weights or [[]])[order],
    )


def read_export(folder: Path, gsff_map: GSFFMap) -> tuple[GSFFMap, list[pycolmap.Rigid3d]]:
    """The map the hloc export of the map folder ``folder`` holds, and its views' poses as stored: ``gsff_map``
    (``folder``'s map read with its tracks: point order, views, tracks) with the export's float64 positions,
    colours and float16 descriptors (a pqN map's own are the decoded ones). ``write_export`` of the two writes the
    same files again."""
    rec = pycolmap.Reconstruction(folder / SPARSE_DIR)
    obs = gsff_map.observations
    _, view_entries = _keypoint_indices(obs, len(gsff_map.views))
    rows = obs.point_rows
    descriptors = np.empty((len(gsff_map), gsff_map.descriptor_dim), dtype=np.float32)
    with h5py.File(folder / FEATURES_FILE, "r") as f:
        for view, entries in zip(gsff_map.views, view_entries, strict=True):
            descriptors[rows[entries]] = np.asarray(f[view.name]["descriptors"], dtype=np.float32).T
    points = [rec.points3D[point_id] for point_id in gsff_map.point_ids.tolist()]
    export_map = dataclasses.replace(
        gsff_map, xyz=np.array([p.xyz for p in points]).reshape(-1, 3),
        rgb=np.array([p.color for p in points]).reshape(-1, 3), descriptors=descriptors, encoding=None, coarse=None)
    return export_map, [rec.image(image_id).cam_from_world() for image_id in sorted(rec.images)]
