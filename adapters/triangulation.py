"""Points from matched keypoints at known poses: COLMAP's point triangulator through pycolmap 4.2.1.

The views' poses and pinhole intrinsics are fixed; keypoints and verified matches go into a temporary COLMAP
database (as ``colmap point_triangulator`` reads them), and ``pycolmap.triangulate_points`` builds the tracks
(merging and completing them across pairs), filters them (reprojection error, triangulation angle, COLMAP's
defaults: 4 px, 1.5 deg, two-view tracks dropped) and refines the points with the poses held constant.

Keypoints are in COLMAP's pixel convention (centre of pixel (x, y) at (x + 0.5, y + 0.5)), which is also the
convention of COLMAP's database.
"""

from __future__ import annotations

import contextlib
import tempfile
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pycolmap

from gsff_plugin.views import View


@dataclass(frozen=True)
class Tracks:
    """T triangulated points and their tracks (CSR over the points).

    ``xyz (T,3) float64`` world points; ``errors (T,)`` mean reprojection error in px; entries
    ``offsets[t]:offsets[t+1]`` belong to point t, sorted by view, at most one per view: ``view_ids (E,)`` and
    ``keypoint_ids (E,)`` int64 index the views and each view's keypoints.
    """

    xyz: np.ndarray
    errors: np.ndarray
    offsets: np.ndarray
    view_ids: np.ndarray
    keypoint_ids: np.ndarray

    def __len__(self) -> int:
        return int(self.xyz.shape[0])

    @property
    def lengths(self) -> np.ndarray:
        """(T,) number of views per track."""
        return np.diff(self.offsets)


@contextlib.contextmanager
def _quiet_colmap():
    level = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = 2  # warnings and errors only
    try:
        yield
    finally:
        pycolmap.logging.minloglevel = level


def triangulate_known_poses(
    views: Sequence[View],
    keypoints: Sequence[np.ndarray],
    matches: Mapping[tuple[int, int], np.ndarray],
    min_angle_deg: float = 1.5,
    max_reprojection_error: float = 4.0,
    ignore_two_view_tracks: bool = True,
) -> Tracks:
    """Triangulate ``keypoints[i] (N_i,2)`` of ``views[i]`` linked by ``matches[(i, j)] (K,2)`` index pairs.

    Every match given is taken as verified (geometric verification is the caller's). ``min_angle_deg``,
    ``max_reprojection_error`` (px) and ``ignore_two_view_tracks`` are COLMAP's triangulation and filtering
    settings. Poses are not changed.
    """
    if len(keypoints) != len(views):
        raise ValueError(f"{len(keypoints)} keypoint arrays for {len(views)} views: give one per view")
    options = pycolmap.IncrementalPipelineOptions()
    options.triangulation.min_angle = float(min_angle_deg)
    options.triangulation.ignore_two_view_tracks = bool(ignore_two_view_tracks)
    options.mapper.filter_min_tri_angle = float(min_angle_deg)
    options.mapper.filter_max_reproj_error = float(max_reprojection_error)
    options.triangulation.merge_max_reproj_error = float(max_reprojection_error)
    options.triangulation.complete_max_reproj_error = float(max_reprojection_error)
    options.extract_colors = False
    options.num_threads = 1

    with tempfile.TemporaryDirectory(prefix="gsff-triangulation-") as tmp, _quiet_colmap():
        tmp = Path(tmp)
        reconstruction = _posed_reconstruction(views)
        _write_database(tmp / "database.db", reconstruction, keypoints, matches)
        (tmp / "model").mkdir()
        result = pycolmap.triangulate_points(
            reconstruction, tmp / "database.db", tmp, tmp / "model", clear_points=True, options=options,
            refine_intrinsics=False,
        )
    return _tracks(result, len(views))


def _posed_reconstruction(views: Sequence[View]):
    """A pycolmap Reconstruction with one PINHOLE camera per view (id = index + 1) at its pose."""

    reconstruction = pycolmap.Reconstruction()
    for index, view in enumerate(views):
        K = np.asarray(view.K, dtype=np.float64)
        camera = pycolmap.Camera(
            model="PINHOLE", width=view.width, height=view.height,
            params=[K[0, 0], K[1, 1], K[0, 2], K[1, 2]], camera_id=index + 1,
        )
        reconstruction.add_camera_with_trivial_rig(camera)
        image = pycolmap.Image(name=view.name, camera_id=index + 1, image_id=index + 1)
        reconstruction.add_image_with_trivial_frame(
            image, pycolmap.Rigid3d(np.asarray(view.cam_from_world, dtype=np.float64)[:3, :4])
        )
    return reconstruction


def _write_database(path: Path, reconstruction, keypoints, matches) -> None:
    """The COLMAP database the triangulator reads: rigs, cameras, frames, images, keypoints, inlier matches."""

    database = pycolmap.Database.open(str(path))
    try:
        for camera in reconstruction.cameras.values():
            database.write_camera(camera, use_camera_id=True)
        for rig in reconstruction.rigs.values():
            database.write_rig(rig, use_rig_id=True)
        for frame in reconstruction.frames.values():
            database.write_frame(frame, use_frame_id=True)
        for image_id, image in reconstruction.images.items():
            record = pycolmap.Image(name=image.name, camera_id=image.camera_id, image_id=image_id)
            record.frame_id = image.frame_id
            database.write_image(record, use_image_id=True)
            points = np.asarray(keypoints[image_id - 1], dtype=np.float32).reshape(-1, 2)
            database.write_keypoints(image_id, points)
        for (i, j), pairs in matches.items():
            pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
            if i == j:
                raise ValueError(f"matches of view {i} with itself; pairs must join two different views")
            if i > j:
                i, j, pairs = j, i, pairs[:, ::-1]
            pairs = np.ascontiguousarray(pairs, dtype=np.uint32)
            database.write_matches(i + 1, j + 1, pairs)
            geometry = pycolmap.TwoViewGeometry()
            geometry.config = pycolmap.TwoViewGeometryConfiguration.CALIBRATED
            geometry.inlier_matches = pairs
            database.write_two_view_geometry(i + 1, j + 1, geometry)
    finally:
        database.close()


def _tracks(reconstruction, num_views: int) -> Tracks:
    """The points of a triangulated reconstruction as ``Tracks`` (ordered by point3D id)."""
    points = [reconstruction.points3D[i] for i in sorted(reconstruction.points3D)]
    xyz = np.array([p.xyz for p in points], dtype=np.float64).reshape(-1, 3)
    errors = np.array([p.error for p in points], dtype=np.float64)
    rows, view_ids, keypoint_ids = [], [], []
    for row, point in enumerate(points):
        for element in point.track.elements:
            rows.append(row)
            view_ids.append(element.image_id - 1)
            keypoint_ids.append(element.point2D_idx)
    rows, view_ids, keypoint_ids = (np.asarray(a, dtype=np.int64) for a in (rows, view_ids, keypoint_ids))
    order = np.lexsort((view_ids, rows))
    rows, view_ids, keypoint_ids = rows[order], view_ids[order], keypoint_ids[order]
    first = np.ones(len(rows), dtype=bool)
    first[1:] = (rows[1:] != rows[:-1]) | (view_ids[1:] != view_ids[:-1])  # one element per view
    rows, view_ids, keypoint_ids = rows[first], view_ids[first], keypoint_ids[first]
    offsets = np.concatenate([[0], np.cumsum(np.bincount(rows, minlength=len(points)))]).astype(np.int64)
    if len(view_ids) and view_ids.max() >= num_views:
        raise RuntimeError("triangulation returned an image id outside the views; pycolmap changed the ids")
    return Tracks(xyz=xyz, errors=errors, offsets=offsets, view_ids=view_ids, keypoint_ids=keypoint_ids)
