"""The map folder: write a ``GSFFMap`` for pycolmap / hloc and read it back without the 3DGS or the images.

Layout (``FORMAT_VERSION`` 1), everything at the map's working resolution:
- ``sparse/``: COLMAP binary model. One PINHOLE camera per distinct (K, width, height); image id = view
  index + 1, named as the view. Image keypoints are the argmax pixels (COLMAP convention) of the map points
  seen in that view, ordered by map row; points3D are the map points (ids = ``point_ids``, xyz, rgb) with one
  track element per observation (a build's ``export.track_views``, or ``gsff compress --track-views``, keeps
  each point's strongest views; ``hloc_export`` writes and reads ``sparse/`` and ``features.h5``).
- ``descriptors.h5``: the points in the map's descriptor codec (``adapters.descriptors_file``): attrs
  ``format_version``, ``extractor``, ``max_size``, ``codec`` (absent: ``float16``); for ``float16`` datasets
  ``point3D_ids (M,) int64``, ``xyz (M,3) float64``, ``descriptors (M,D) float16``, ``scores (M,) float32``,
  ``parent_ids (M,) int64``, ``rgb (M,3) uint8``; for ``pqN`` the codes, codebooks, float32 positions from a
  float64 origin and narrowed, compressed ids, scores and colours.
- ``features.h5`` (hloc layout): a group per image name (a '/' in a name nests groups) with ``keypoints (N,2)
  float32`` (hloc convention = COLMAP - 0.5), ``descriptors (D,N) float16`` (the map points' descriptors,
  before a pqN codec: as in a float16 map),
  ``scores (N,) float32`` (the observation weights), ``image_size (2,) int64`` (w, h). Keypoint i is the
  COLMAP image's point2D i.
- ``build.json``: format and package versions, extractor, max_size, descriptor codec, counts, map size, the views'
  source image paths and sizes, and the map's ``config`` and ``stats`` (numpy values made JSON-native; a
  codec's training in ``stats["descriptor_codec"]``).
"""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np
import pycolmap

from .. import __version__, logger
from ..errors import MapFormatError
from ..gsff_map import GSFFMap
from ..views import View
from .atomic import atomic_folder
from .colmap import pose_matrix
from .descriptors_file import read_descriptors, write_descriptors
from .hloc_export import FEATURES_FILE, SPARSE_DIR, read_tracks, write_export
from .outputs import check_output

FORMAT_VERSION = 1
DESCRIPTORS_FILE = "descriptors.h5"
BUILD_FILE = "build.json"
SPARSE_FILES = ("cameras.bin", "images.bin", "points3D.bin")


def _json_default(value):
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"build.json: cannot store a {type(value).__name__} ({value!r}); use JSON-able values")


def build_record(gsff_map: GSFFMap) -> str:
    """The text of ``gsff_map``'s ``build.json`` (layout in the module docstring)."""
    obs = gsff_map.observations
    record = {
        "format_version": FORMAT_VERSION,
        "package_version": __version__,
        "extractor": gsff_map.extractor,
        "max_size": gsff_map.max_size,
        "descriptor_dim": gsff_map.descriptor_dim,
        "descriptor_codec": gsff_map.codec,
        "counts": {"points": len(gsff_map), "views": len(gsff_map.views), "observations": len(obs)},
        "map_size_mb": gsff_map.size_mb(),
        "mean_track_length": float(obs.counts.mean()) if len(gsff_map) else 0.0,
        "views": [
            {"name": v.name, "image_path": str(v.image_path), "source_size": v.source_size}
            for v in gsff_map.views
        ],
        "config": gsff_map.config,
        "stats": gsff_map.stats,
    }
    return json.dumps(record, indent=2, default=_json_default) + "\n"


def write_map(gsff_map: GSFFMap, out_dir: str | Path, overwrite: bool = False,
              export_map: GSFFMap | None = None) -> Path:
    """Write ``gsff_map`` as a map folder at ``out_dir`` (layout in the module docstring), atomically.

    The map needs ``views`` and ``observations`` with at least one observation per point (every point3D gets
    a track). ``export_map``: the same points before their descriptor codec (same ids, views and tracks), whose
    positions and descriptors the hloc export (``sparse/``, ``features.h5``) holds; default ``gsff_map``. An
    existing ``out_dir`` is an error unless ``overwrite`` (then only a map folder or an empty folder is replaced:
    ``outputs.check_output``). A failure leaves neither ``out_dir`` nor a temporary behind. Returns ``out_dir``.
    """
    out_dir = Path(out_dir)
    export_map = export_map or gsff_map
    if export_map.observations is not gsff_map.observations or not np.array_equal(export_map.point_ids,
                                                                                  gsff_map.point_ids):
        raise MapFormatError("write_map: export_map must hold the map's points and tracks (before the codec)")
    obs = gsff_map.observations
    if obs is None or not gsff_map.views:
        raise MapFormatError("write_map: the map has no views / observations; a map folder needs tracks")
    if np.any(obs.counts == 0):
        rows = np.flatnonzero(obs.counts == 0)
        raise MapFormatError(
            f"write_map: {len(rows)} points have no observation "
            f"(first ids {gsff_map.point_ids[rows[:5]].tolist()}); "
            "drop points whose weight set is empty before export"
        )
    check_output(out_dir, overwrite, marker=BUILD_FILE, kind="map folder")
    record = build_record(gsff_map)
    with atomic_folder(out_dir, overwrite=overwrite) as tmp:
        write_export(tmp, export_map)
        write_descriptors(tmp / DESCRIPTORS_FILE, gsff_map, FORMAT_VERSION)
        (tmp / BUILD_FILE).write_text(record, encoding="utf-8")
    logger.info(
        "wrote map %s: %d points, %d views, %.2f MB",
        out_dir,
        len(gsff_map),
        len(gsff_map.views),
        gsff_map.size_mb(),
    )
    return out_dir


def _rebuild(folder: Path) -> str:
    return f"rebuild it (gsff build ... --out {folder})"


def _require(path: Path, folder: Path) -> Path:
    if not path.exists():
        raise MapFormatError(f"{path} is missing: {folder} is not a complete map folder; {_rebuild(folder)}")
    return path


def _check_version(version, path: Path, folder: Path) -> None:
    if version != FORMAT_VERSION:
        raise MapFormatError(
            f"{path}: map format version {version}, this gsff-plugin ({__version__}) reads version "
            f"{FORMAT_VERSION}; "
            f"{_rebuild(folder)} or use the gsff-plugin that wrote it"
        )


def _read_views(rec: pycolmap.Reconstruction, record: dict) -> list[View]:
    extra = {v["name"]: v for v in record.get("views", [])}
    views = []
    for image_id in sorted(rec.images):
        image = rec.image(image_id)
        camera = rec.camera(image.camera_id)
        cam_from_world = pose_matrix(image.cam_from_world())
        info = extra.get(image.name, {})
        source_size = info.get("source_size")
        views.append(
            View(
                name=image.name,
                image_path=Path(info.get("image_path", image.name)),
                K=np.asarray(camera.calibration_matrix(), dtype=np.float64),
                cam_from_world=cam_from_world,
                width=int(camera.width),
                height=int(camera.height),
                source_size=None if source_size is None else tuple(source_size),
            )
        )
    return views


def _check_agreement(folder: Path, record: dict, extractor: str, arrays: dict, rec: pycolmap.Reconstruction) -> None:
    """descriptors.h5 against build.json (extractor, descriptor dimension, point count) and sparse/ (xyz, to 1e-6 of
    the scene's extent, at least 1e-6: a pqN codec's float32 offsets from the scene's centre keep 3e-8 of it)."""
    descriptors, xyz = arrays["descriptors"], np.asarray(arrays["xyz"], dtype=np.float64)
    facts = [
        ("extractor", extractor, record.get("extractor", extractor)),
        ("descriptor dimension", descriptors.shape[1] if descriptors.ndim == 2 else None,
         record.get("descriptor_dim", descriptors.shape[1] if descriptors.ndim == 2 else None)),
        ("point count", len(descriptors), record.get("counts", {}).get("points", len(descriptors))),
    ]
    for what, stored, recorded in facts:
        if stored != recorded:
            raise MapFormatError(
                f"{folder}: {DESCRIPTORS_FILE} has {what} {stored!r} but {BUILD_FILE} records {recorded!r} (files "
                f"of different builds?); {_rebuild(folder)}"
            )
    ids = arrays["point3D_ids"].tolist()
    sparse_xyz = np.array([rec.points3D[i].xyz for i in ids], dtype=np.float64).reshape(-1, 3)
    scale = max(1.0, float(np.ptp(sparse_xyz, axis=0).max(initial=0.0))) if len(ids) else 1.0
    if len(ids) and xyz.shape == sparse_xyz.shape and np.abs(sparse_xyz - xyz).max() > 1e-6 * scale:
        worst = int(np.argmax(np.abs(sparse_xyz - xyz).max(axis=1)))
        raise MapFormatError(
            f"{folder}: point3D {ids[worst]} is at {xyz[worst].tolist()} in {DESCRIPTORS_FILE} but at "
            f"{sparse_xyz[worst].tolist()} in {SPARSE_DIR}/ (files of different builds?); {_rebuild(folder)}"
        )


def read_map(folder: str | Path, expected_extractor: str | None = None, with_tracks: bool = True) -> GSFFMap:
    """Read a map folder written by ``write_map``. Needs neither the 3DGS nor the images.

    Descriptors come back as float32 rows re-normalised after their storage (decoded for a pqN codec, whose
    ``encoding`` the map keeps). ``with_tracks=False`` skips the observations (faster for large maps;
    localization does not need them). A missing file, another
    format version, or (when ``expected_extractor`` is given) another extractor raises ``MapFormatError``.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise MapFormatError(f"{folder}: no such map folder; build one (gsff build ... --out {folder})")
    build_path = _require(folder / BUILD_FILE, folder)
    descriptors_path = _require(folder / DESCRIPTORS_FILE, folder)
    sparse = _require(folder / SPARSE_DIR, folder)
    for name in SPARSE_FILES:
        _require(sparse / name, folder)
    features_path = _require(folder / FEATURES_FILE, folder) if with_tracks else None
    try:
        record = json.loads(build_path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise MapFormatError(f"{build_path}: unreadable ({error}); {_rebuild(folder)}") from error
    _check_version(record.get("format_version"), build_path, folder)
    try:
        with h5py.File(descriptors_path, "r") as f:
            _check_version(f.attrs.get("format_version"), descriptors_path, folder)
            extractor, max_size = str(f.attrs["extractor"]), int(f.attrs["max_size"])
            arrays, encoding = read_descriptors(f, descriptors_path)
    except (OSError, KeyError) as error:
        raise MapFormatError(
            f"{descriptors_path}: unreadable or incomplete ({error}); {_rebuild(folder)}"
        ) from error
    if expected_extractor is not None and extractor != expected_extractor:
        raise MapFormatError(
            f"{folder}: the map was built with extractor {extractor!r}, but {expected_extractor!r} was asked "
            f"for; use {extractor} or rebuild the map with gsff build --extractor {expected_extractor}"
        )
    try:
        rec = pycolmap.Reconstruction(sparse)
    except Exception as error:  # pycolmap raises plain RuntimeError / ValueError on unreadable files
        raise MapFormatError(f"{sparse}: unreadable COLMAP model ({error}); {_rebuild(folder)}") from error
    point_ids = np.asarray(arrays["point3D_ids"], dtype=np.int64)
    if not np.array_equal(np.sort(point_ids), np.array(sorted(rec.point3D_ids()), dtype=np.int64)):
        raise MapFormatError(
            f"{folder}: {DESCRIPTORS_FILE} and {SPARSE_DIR}/ hold different point3D ids; {_rebuild(folder)}"
        )
    _check_agreement(folder, record, extractor, arrays, rec)
    try:
        return GSFFMap(
            point_ids=point_ids,
            xyz=arrays["xyz"],
            descriptors=arrays["descriptors"],
            scores=arrays["scores"],
            parent_ids=arrays["parent_ids"],
            rgb=arrays["rgb"],
            extractor=extractor,
            max_size=max_size,
            views=_read_views(rec, record),
            observations=read_tracks(rec, features_path, point_ids) if with_tracks else None,
            encoding=encoding,
            coarse=arrays["coarse"],
            config=record.get("config", {}),
            stats=record.get("stats", {}),
        )
    except MapFormatError as error:
        raise MapFormatError(f"{folder}: {error}; {_rebuild(folder)}") from error


def map_folder_bytes(num_points: int, num_observations: int, dim: int, num_views: int) -> int:
    """About the bytes a map folder of ``num_points`` points with ``num_observations`` track entries in all,
    ``dim``-D descriptors and ``num_views`` views takes on disk: per point its float16 descriptor, position, ids and
    score (``descriptors.h5``) and its ``points3D.bin`` record; per track entry its keypoint, descriptor and score
    (``features.h5``), its 2D point (``images.bin``) and its track element (``points3D.bin``); per view its records
    and groups. Within 1 % of the demo and tiny maps' folders."""
    return num_points * (2 * dim + 91) + num_observations * (2 * dim + 44) + 4096 * (num_views + 2)
