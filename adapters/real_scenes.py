"""Real-image scenes of the shared data (``<data>/real``) prepared as folders with the layout of a synthetic scene,
and the reading of such folders (prepared or synthetic) for the benchmarks.

Layout (as ``synthetic_io.write_scene`` writes; written atomically)::

    sparse/                       COLMAP binary model of the training views (their camera as stored), points3D
    images -> <data>/images       the photos as stored (a symbolic link: the data is read-only, never copied)
    gaussians.ply                 the 3DGS (Inria PLY layout), or a link to a fitted one
    queries_with_intrinsics.txt   hloc query list of the held-out photos
    queries_gt.txt                hloc results format: their ground-truth poses (world-to-camera)
    scene.json                    name, source, what the Gaussians are, the training and query names

Scenes:
- ``lund_door``: 12 photos with a COLMAP ground-truth model (SIMPLE_RADIAL); one held-out query per fold
  (leave-one-out); points3D = the ground-truth points seen by two or more training photos.
- ``snowmiku``: 97 distorted 640x480 photos; poses from ``cameras.json`` (Inria format), the SIMPLE_RADIAL
  camera from ``distorted_sparse_0/cameras.bin`` scaled to 640x480; every 8th photo by sorted name is a query;
  points3D triangulated from the training photos at their poses by the caller's ``triangulate`` (the benchmarks
  pass ``pipelines.sfm_map.build_sfm_map``).
- ``snowmiku_colmap``: the same photos undistorted (PINHOLE) with the ground-truth model and a photometrically
  fitted 3DGS (``gaussians_fit.ply``, fitted on the non-held-out photos); the same every-8th queries.
For ``lund_door`` and ``snowmiku`` the Gaussians come from the points (``gaussians_from_points3d``) after
isolated points are dropped (``drop_isolated_points``: their neighbour-distance scales would make blobs that
occlude whole views): they are NOT photometrically trained, and ``scene.json`` says so.
"""

from __future__ import annotations

import json
import tempfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pycolmap
import torch

from gsff_plugin import logger
from gsff_plugin.build.select import knn_distances
from gsff_plugin.errors import InputFileError, NameMismatchError
from gsff_plugin.views import View

from .atomic import atomic_folder
from .colmap import (
    load_views,
    pinhole_and_distortion,
    pose_matrix,
    read_cameras,
    read_reconstruction,
    write_colmap_model,
)
from .hloc_io import read_query_list, read_results, write_query_list, write_results
from .ply import write_ply
from .points_init import gaussians_from_points3d

QUERY_EVERY = 8
"""Every 8th photo by sorted name is held out (Inria 3DGS's ``llffhold``: indices 0, 8, 16, ...)."""
NOT_TRAINED = (
    "Gaussians initialised from the COLMAP points3D (gaussians_from_points3d, isolated points dropped), "
    "NOT photometrically trained"
)
ISOLATION_NEIGHBOURS = 8
ISOLATION_RATIO = 2.5
ISOLATION_PASSES = 2
SCENE_FILE = "scene.json"


@dataclass(frozen=True)
class SceneFiles:
    """The files of a prepared (or synthetic) scene folder; ``gaussians_note`` says what the Gaussians are."""

    name: str
    root: Path
    gaussians_note: str
    photometric: bool

    @property
    def colmap_dir(self) -> Path:
        return self.root / "sparse"

    @property
    def images_dir(self) -> Path:
        return self.root / "images"

    @property
    def gaussians(self) -> Path:
        return self.root / "gaussians.ply"

    @property
    def queries(self) -> Path:
        return self.root / "queries_with_intrinsics.txt"

    @property
    def queries_gt(self) -> Path:
        return self.root / "queries_gt.txt"

    def query_list(self) -> list[tuple[str, pycolmap.Camera]]:
        return read_query_list(self.queries)

    def gt_poses(self) -> dict[str, np.ndarray]:
        return read_results(self.queries_gt)

    def info(self) -> dict:
        """The folder's description: ``scene.json`` (prepared here) or ``synthetic.json`` (``write_scene``); both
        name the training views under ``train``."""
        path = self.root / SCENE_FILE
        return json.loads((path if path.is_file() else self.root / "synthetic.json").read_text(encoding="utf-8"))

    def query_kinds(self) -> dict[str, str]:
        """A synthetic scene's query name -> "between" | "away" | "close" (empty for a real scene)."""
        path = self.root / "synthetic.json"
        return json.loads(path.read_text(encoding="utf-8"))["queries"] if path.is_file() else {}


def read_scene(root: str | Path) -> SceneFiles:
    """The scene in ``root``: one prepared here (``scene.json``) or written by ``synthetic_io.write_scene``."""
    root = Path(root)
    if (root / SCENE_FILE).is_file():
        info = json.loads((root / SCENE_FILE).read_text(encoding="utf-8"))
        return SceneFiles(info["name"], root, info["gaussians"], bool(info["photometric"]))
    if (root / "synthetic.json").is_file():
        info = json.loads((root / "synthetic.json").read_text(encoding="utf-8"))
        name = f"synthetic-{info['preset']['name']}-{info['seed']}"
        return SceneFiles(name, root, "synthetic 3DGS (surface splats plus training artefacts)", True)
    raise InputFileError(f"{root}: not a scene folder (no {SCENE_FILE} or synthetic.json); prepare it first")


def held_out(names: Sequence[str], every: int = QUERY_EVERY) -> tuple[list[str], list[str]]:
    """``(train, queries)``: every ``every``-th name of the sorted names (from the first) is a query."""
    names = sorted(names)
    return [n for i, n in enumerate(names) if i % every], [n for i, n in enumerate(names) if i % every == 0]


def poses_from_inria_cameras(path: str | Path, extension: str = ".jpg") -> dict[str, np.ndarray]:
    """World-to-camera 4x4 poses by image name from an Inria 3DGS ``cameras.json``.

    Each entry has ``img_name`` (no extension: ``extension`` is appended), ``rotation`` = the camera-to-world
    rotation and ``position`` = the camera centre, so ``R = rotation^T`` and ``t = -R position``.
    """
    path = Path(path)
    try:
        entries = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as error:
        raise InputFileError(f"{path}: cannot read the Inria cameras.json ({error})") from error
    poses = {}
    for entry in entries:
        try:
            rotation = np.asarray(entry["rotation"], dtype=np.float64).T
            centre = np.asarray(entry["position"], dtype=np.float64)
            name = entry["img_name"] + extension
        except (KeyError, TypeError, ValueError) as error:
            raise InputFileError(f"{path}: entry {entry.get('id', '?')} lacks img_name/rotation/position") from error
        pose = np.eye(4)
        pose[:3, :3], pose[:3, 3] = rotation, -rotation @ centre
        poses[name] = pose
    return poses


def write_model(
    out_dir: Path, camera: pycolmap.Camera, poses: dict[str, np.ndarray], xyz: np.ndarray, rgb: np.ndarray
) -> None:
    """A binary COLMAP model (``colmap.write_colmap_model``): ``camera`` for every image, the images (sorted by
    name, ids from 1) at their world-to-camera 4x4 ``poses``, points3D ``xyz (N,3)`` / ``rgb (N,3) uint8``
    without tracks."""
    K, _ = pinhole_and_distortion(camera)
    views = [View(name, Path(name), K, poses[name], camera.width, camera.height) for name in sorted(poses)]
    write_colmap_model(out_dir, views, xyz, rgb, camera=camera)


def drop_isolated_points(
    xyz: np.ndarray, neighbours: int = ISOLATION_NEIGHBOURS, ratio: float = ISOLATION_RATIO,
    passes: int = ISOLATION_PASSES,
) -> np.ndarray:
    """(N,) bool: points kept after ``passes`` rounds of dropping those whose mean distance to their
    ``neighbours`` nearest others exceeds ``ratio`` times the median of that distance (over the points left)."""
    keep = np.ones(len(xyz), dtype=bool)
    for _ in range(passes):
        rows = np.nonzero(keep)[0]
        if len(rows) <= neighbours:
            break
        points = torch.from_numpy(np.asarray(xyz, dtype=np.float64)[rows])
        distances = knn_distances(points, points, neighbours + 1)[:, 1:].mean(dim=1).numpy()
        keep[rows[distances > ratio * np.median(distances)]] = False
    return keep


def _write_scene(
    tmp: Path, name: str, source: Path, images_dir: Path, camera: pycolmap.Camera,
    train: dict[str, np.ndarray], queries: dict[str, np.ndarray], xyz: np.ndarray, rgb: np.ndarray,
    gaussians_note: str, photometric: bool, gaussians_link: Path | None = None,
) -> None:
    """Everything of the layout into the (temporary) scene folder ``tmp``."""
    write_model(tmp / "sparse", camera, train, xyz, rgb)
    (tmp / "images").symlink_to(images_dir.resolve(), target_is_directory=True)
    if gaussians_link is None:
        kept = drop_isolated_points(xyz)
        write_ply(tmp / "gaussians.ply", gaussians_from_points3d(xyz[kept], rgb[kept]))
        num_gaussians = int(kept.sum())
    else:
        (tmp / "gaussians.ply").symlink_to(gaussians_link.resolve())
        num_gaussians = None
    write_query_list(tmp / "queries_with_intrinsics.txt", [(q, camera) for q in sorted(queries)])
    write_results(tmp / "queries_gt.txt", queries)
    info = {
        "name": name, "source": str(source), "gaussians": gaussians_note, "photometric": photometric,
        "num_points3d": len(xyz), "num_gaussians": num_gaussians, "train": sorted(train), "queries": sorted(queries),
    }
    (tmp / SCENE_FILE).write_text(json.dumps(info, indent=1) + "\n", encoding="utf-8")


def _require(path: Path, what: str) -> Path:
    if not path.exists():
        raise InputFileError(f"{path}: {what} is missing (expected the dataset of shared/data/real, see its README)")
    return path


def prepare_lund_door(
    out_dir: str | Path, query: str | int, data_dir: str | Path, overwrite: bool = False
) -> SceneFiles:
    """One leave-one-out fold of the Lund door: ``query`` (a name or an index into the sorted names) held out,
    the other 11 photos as training views; points3D = ground-truth points seen by >= 2 training photos."""
    data_dir = Path(data_dir)
    reconstruction = read_reconstruction(_require(data_dir / "colmap_ground_truth", "the ground-truth model"))
    images = {image.name: image for image in reconstruction.images.values()}
    names = sorted(images)
    if isinstance(query, int):
        if not 0 <= query < len(names):
            raise NameMismatchError(f"lund_door: query index {query} outside 0..{len(names) - 1}")
        query = names[query]
    if query not in images:
        raise NameMismatchError(f"lund_door: no image {query!r} in the ground truth; names: {names}")
    poses = {}
    for name, image in images.items():
        poses[name] = pose_matrix(image.cam_from_world())
    train_ids = {images[n].image_id for n in names if n != query}
    points = [
        p for p in reconstruction.points3D.values() if sum(e.image_id in train_ids for e in p.track.elements) >= 2
    ]
    xyz = np.array([p.xyz for p in points], dtype=np.float64)
    rgb = np.array([p.color for p in points], dtype=np.uint8)
    cameras = {image.camera_id for image in images.values()}
    if len(cameras) != 1:
        raise InputFileError(f"{data_dir}: expected one camera in the ground-truth model, found {len(cameras)}")
    camera = reconstruction.cameras[cameras.pop()]
    with atomic_folder(out_dir, overwrite=overwrite) as tmp:
        _write_scene(
            tmp, f"lund_door-{Path(query).stem}", data_dir, _require(data_dir / "images", "the photos"), camera,
            {n: poses[n] for n in names if n != query}, {query: poses[query]}, xyz, rgb, NOT_TRAINED, False,
        )
    logger.info("lund_door fold %s: 11 training photos, %d points3D -> %s", query, len(xyz), out_dir)
    return read_scene(out_dir)


def snowmiku_camera(data_dir: str | Path) -> pycolmap.Camera:
    """The SIMPLE_RADIAL camera of the 640x480 snowmiku photos (``distorted_sparse_0/cameras.bin`` rescaled)."""
    cameras = read_cameras(_require(Path(data_dir) / "distorted_sparse_0" / "cameras.bin", "the camera"))
    camera = pycolmap.Camera(next(iter(cameras.values())).todict())
    camera.rescale(640, 480)
    return camera


def prepare_snowmiku(
    out_dir: str | Path, data_dir: str | Path, triangulate: Callable[[list[View]], tuple[np.ndarray, np.ndarray]],
    max_size: int = 640, map_every: int = 1, overwrite: bool = False,
) -> SceneFiles:
    """The distorted snowmiku photos with poses from ``cameras.json``; points3D = ``triangulate(views)``:
    ``(xyz (N,3), rgb (N,3) uint8)`` from the training views (undistorted at ``max_size``, at their poses).
    ``map_every``: only every ``map_every``-th training photo (sorted) goes into the model (lighter maps)."""
    data_dir = Path(data_dir)
    images_dir = _require(data_dir / "input_640x480", "the 640x480 photos")
    poses = poses_from_inria_cameras(_require(data_dir / "cameras.json", "cameras.json"))
    missing = [n for n in poses if not (images_dir / n).is_file()]
    if missing:
        raise NameMismatchError(f"{images_dir}: {len(missing)} photos named in cameras.json are missing: {missing[:5]}")
    camera = snowmiku_camera(data_dir)
    train, queries = held_out(poses)
    train = train[::map_every]
    with tempfile.TemporaryDirectory(prefix="gsff-snowmiku-") as tmp:
        write_model(Path(tmp) / "model", camera, {n: poses[n] for n in train}, np.empty((0, 3)), np.empty((0, 3)))
        views = load_views(Path(tmp) / "model", images_dir, max_size=max_size)
    xyz, rgb = triangulate(views)
    with atomic_folder(out_dir, overwrite=overwrite) as tmp:
        _write_scene(
            tmp, "snowmiku", data_dir, images_dir, camera, {n: poses[n] for n in train},
            {n: poses[n] for n in queries}, xyz, rgb, NOT_TRAINED, False,
        )
    logger.info("snowmiku: %d training photos, %d queries, %d triangulated points -> %s",
                len(train), len(queries), len(xyz), out_dir)
    return read_scene(out_dir)


def prepare_snowmiku_colmap(
    out_dir: str | Path, data_dir: str | Path, map_every: int = 1,
    overwrite: bool = False,
) -> SceneFiles:
    """The undistorted snowmiku dataset with its photometrically fitted 3DGS (linked, not copied).
    ``map_every``: only every ``map_every``-th training photo (sorted) goes into the model; the 3DGS was fitted
    on all 84 either way."""
    data_dir = Path(data_dir)
    reconstruction = read_reconstruction(_require(data_dir / "sparse", "the sparse model"))
    poses = {}
    for image in reconstruction.images.values():
        poses[image.name] = pose_matrix(image.cam_from_world())
    train, queries = held_out(poses)
    train = train[::map_every]
    camera = reconstruction.cameras[next(iter(reconstruction.images.values())).camera_id]
    points = list(reconstruction.points3D.values())
    xyz = np.array([p.xyz for p in points], dtype=np.float64)
    rgb = np.array([p.color for p in points], dtype=np.uint8)
    note = "photometrically fitted 3DGS (gaussians_fit.ply: 3000 Adam steps on the training photos, SH 0)"
    with atomic_folder(out_dir, overwrite=overwrite) as tmp:
        _write_scene(
            tmp, "snowmiku_colmap", data_dir, _require(data_dir / "images", "the photos"), camera,
            {n: poses[n] for n in train}, {n: poses[n] for n in queries}, xyz, rgb, note, True,
            gaussians_link=_require(data_dir / "gaussians_fit.ply", "the fitted 3DGS"),
        )
    return read_scene(out_dir)
