"""7Scenes end to end (after hloc's pipelines/7Scenes), scored against pseudo ground truth: prepare, build,
localize, score, table (``run``).

Inputs, in the original layouts:
- ``dataset_root/<scene>/``: ``seq-XX/frame-XXXXXX.{color.png,pose.txt}`` and ``TrainSplit.txt`` /
  ``TestSplit.txt`` (lines ``sequenceN`` = folder ``seq-0N``); ``pose.txt`` is the D-SLAM camera-to-world 4x4;
- the pGT folder with ``<scene>_test.txt`` (``name qw qx qy qz tx ty tz f``, world-to-camera, f in pixels at
  640x480, principal point at the image centre): the SfM pGT of Brachmann et al. 2021 (``pgt/sfm/7scenes``);
- the training poses, one of (``train_poses``):
  ``"colmap"``: a COLMAP model with the training images (hloc's ``7scenes_sfm_triangulated/<scene>/triangulated``,
  the default ``train_model``; images of test sequences or in the pGT are left out, cameras rescaled to the image
  files), or ``"dslam"``: the ``pose.txt`` of the training sequences (inverted to world-to-camera) with the
  nominal camera f = 525 px, principal point (320, 240) at 640x480; ``"auto"``: the model if there is one;
- a trained 3DGS per scene, in the frame of those poses.

The pGT's frame must be that of the training poses: the SfM and D-SLAM pGT differ by a few cm / about a degree
(REFERENCE.md), so the report says which training poses and which pGT file were used.
The query list: every pGT image, ``SIMPLE_PINHOLE w h f cx cy`` with f and the image centre rescaled from
640x480 to the size of the image file.
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Mapping
from pathlib import Path

import numpy as np
import pycolmap

from gsff_plugin import logger
from gsff_plugin.adapters.hloc_io import write_query_list
from gsff_plugin.adapters.images import image_size
from gsff_plugin.adapters.scene_prep import require_images, scaled_camera, write_reconstruction, write_training_model
from gsff_plugin.config import BuildConfig, LocalizerConfig, RunSettings
from gsff_plugin.errors import InputFileError, NameMismatchError
from gsff_plugin.eval import readers

from ..datasets import (
    MODEL_DIR,
    QUERY_LIST,
    PreparedScene,
    check_outputs_folder,
    run_scenes,
    scenes_gaussians,
    scenes_to_run,
    write_benchmark,
)

SCENES = ("chess", "fire", "heads", "office", "pumpkin", "redkitchen", "stairs")
"""The seven scenes in the paper's column order (its "Kitchen" is redkitchen)."""
PGT_SIZE = (640, 480)
"""Image size (width, height) at which the pGT focal lengths and the D-SLAM intrinsics are given."""
DSLAM_FOCAL = 525.0
"""Nominal RGB focal length (px at 640x480) of the D-SLAM poses; the principal point is the image centre."""
HLOC_MODEL = "7scenes_sfm_triangulated/{scene}/triangulated"
"""Where hloc's README puts the COLMAP model of each scene, under the dataset root."""
TRAIN_POSE_SOURCES = ("auto", "colmap", "dslam")
COLOR_SUFFIXES = (".color.png", ".color.jpg")
POSE_SUFFIX = ".pose.txt"
DATASET_NAME = "7Scenes"
_SPLIT_LINE = re.compile(r"^sequence(\d+)$", re.IGNORECASE)
ROTATION_TOLERANCE = 1e-3
"""Largest deviation of a pose.txt rotation from orthonormal (|R^T R - I|, the files hold 8 digits)."""


def parse_split(path: str | Path) -> list[str]:
    """The sequence folders of a ``TrainSplit.txt`` / ``TestSplit.txt``: ``sequence1`` -> ``seq-01``, file order."""
    path = Path(path)
    if not path.is_file():
        raise InputFileError(f"{path}: no such split file; the scene folder must hold TrainSplit.txt and TestSplit.txt")
    sequences = []
    for number, line in enumerate(path.read_text(encoding="utf-8").splitlines(), start=1):
        text = line.strip()
        if not text:
            continue
        match = _SPLIT_LINE.match(text)
        if match is None:
            raise InputFileError(f"{path}:{number}: expected a line 'sequenceN', found {text!r}")
        sequences.append(f"seq-{int(match.group(1)):02d}")
    if not sequences:
        raise InputFileError(f"{path}: lists no sequence")
    return sequences


def sequence_of(name: str) -> str:
    """``seq-03/frame-000000.color.png`` -> ``seq-03``."""
    return name.split("/", 1)[0]


def read_dslam_pose(path: Path) -> np.ndarray:
    """A ``pose.txt`` (camera-to-world 4x4) as a (4,4) world-to-camera pose ``[R^T | -R^T C]``, R made exactly
    orthonormal (nearest rotation)."""
    try:
        matrix = np.loadtxt(path, dtype=np.float64)
    except ValueError as error:
        raise InputFileError(f"{path}: not a 4x4 matrix of numbers ({error})") from error
    if matrix.shape != (4, 4) or not np.isfinite(matrix).all():
        raise InputFileError(f"{path}: expected a finite 4x4 camera-to-world matrix, got shape {matrix.shape}")
    rotation, centre = matrix[:3, :3], matrix[:3, 3]
    if (np.abs(matrix[3] - [0, 0, 0, 1]).max() > 1e-6
            or np.abs(rotation.T @ rotation - np.eye(3)).max() > ROTATION_TOLERANCE or np.linalg.det(rotation) < 0):
        raise InputFileError(f"{path}: not a rigid camera-to-world transform (rotation, translation, row 0 0 0 1)")
    u, _, vt = np.linalg.svd(rotation)
    rotation = u @ vt
    pose = np.eye(4)
    pose[:3, :3] = rotation.T
    pose[:3, 3] = -rotation.T @ centre
    return pose


def color_image_name(pose_path: Path) -> str:
    """The colour image beside a ``frame-XXXXXX.pose.txt``, as ``seq-XX/frame-XXXXXX.color.png`` (or ``.jpg``)."""
    stem = pose_path.name[: -len(POSE_SUFFIX)]
    for suffix in COLOR_SUFFIXES:
        if (pose_path.parent / (stem + suffix)).is_file():
            return f"{pose_path.parent.name}/{stem}{suffix}"
    raise InputFileError(f"{pose_path}: no colour image beside it ({stem}{' or '.join(COLOR_SUFFIXES)})")


def dslam_poses(scene_dir: str | Path, sequences: Iterable[str]) -> dict[str, np.ndarray]:
    """``{image name: (4,4) cam_from_world}`` of every frame of ``sequences`` from its D-SLAM ``pose.txt``."""
    scene_dir = Path(scene_dir)
    poses = {}
    for sequence in sequences:
        folder = scene_dir / sequence
        files = sorted(folder.glob(f"frame-*{POSE_SUFFIX}"))
        if not files:
            raise InputFileError(f"{folder}: no frame-*.pose.txt files (7Scenes layout: <scene>/seq-XX/frame-XXXXXX.*)")
        for path in files:
            poses[color_image_name(path)] = read_dslam_pose(path)
    return poses


def nominal_camera(focal: float) -> pycolmap.Camera:
    """``SIMPLE_PINHOLE`` at 640x480 with ``focal`` and the principal point at the image centre (320, 240)."""
    width, height = PGT_SIZE
    return pycolmap.Camera(model="SIMPLE_PINHOLE", width=width, height=height, params=[focal, width / 2, height / 2])


def dslam_reconstruction(poses: Mapping[str, np.ndarray], images_dir: str | Path) -> pycolmap.Reconstruction:
    """A COLMAP model of the images ``poses`` names, at their poses, with the nominal D-SLAM camera rescaled to
    the size of the image files (one camera per size); no points."""
    images_dir = Path(images_dir)
    reconstruction = pycolmap.Reconstruction()
    camera_ids: dict[tuple[int, int], int] = {}
    for image_id, name in enumerate(sorted(poses), start=1):
        size = image_size(images_dir / name)
        if size not in camera_ids:
            camera = scaled_camera(nominal_camera(DSLAM_FOCAL), *size, where=str(images_dir / name))
            camera.camera_id = camera_ids[size] = len(camera_ids) + 1
            reconstruction.add_camera_with_trivial_rig(camera)
        reconstruction.add_image_with_trivial_frame(
            pycolmap.Image(name=name, camera_id=camera_ids[size], image_id=image_id),
            pycolmap.Rigid3d(np.asarray(poses[name])[:3, :4]),
        )
    return reconstruction


def pgt_queries(pgt_path: str | Path, images_dir: str | Path) -> list:
    """``(name, SIMPLE_PINHOLE camera)`` per pGT line: f and the image centre rescaled from 640x480 to the size of
    the image file."""
    focals = readers.read_pgt_focals(pgt_path)
    images_dir = Path(images_dir)
    require_images(images_dir, list(focals), "test")
    queries = []
    for name, focal in focals.items():
        width, height = image_size(images_dir / name)
        queries.append((name, scaled_camera(nominal_camera(focal), width, height, where=str(images_dir / name))))
    return queries


def check_test_names(names: Iterable[str], train_sequences: list[str], test_sequences: list[str], pgt: Path) -> None:
    """A pGT image of a training sequence is an error (wrong pGT file); one outside the test split a warning."""
    names = list(names)
    in_train = [name for name in names if sequence_of(name) in train_sequences]
    if in_train:
        raise NameMismatchError(
            f"{pgt}: {len(in_train)} test images belong to training sequences {sorted(set(map(sequence_of, in_train)))}"
            f", e.g. {in_train[0]}; give the pGT test file of this scene"
        )
    outside = sorted({sequence_of(name) for name in names} - set(test_sequences))
    if outside:
        logger.warning("%s: test images in sequences %s that TestSplit.txt does not list", pgt, outside)


def training_model_dir(dataset_root: Path, scene: str, train_model: str | Path | None) -> Path | None:
    """The COLMAP model of the training images: ``train_model`` (``{scene}`` replaced) or hloc's default place."""
    if train_model is not None:
        return Path(str(train_model).replace("{scene}", scene))
    default = dataset_root / HLOC_MODEL.format(scene=scene)
    return default if default.is_dir() else None


def prepare_scene(
    dataset_root: str | Path,
    scene: str,
    out_dir: str | Path,
    pgt_dir: str | Path,
    train_poses: str = "auto",
    train_model: str | Path | None = None,
    train_stride: int = 1,
) -> PreparedScene:
    """Write ``out_dir/model_train`` (training poses, see the module docstring; every ``train_stride``-th image
    by name) and the query list of ``scene``; return them with the pGT of the queries."""
    if train_poses not in TRAIN_POSE_SOURCES:
        raise InputFileError(f"unknown training poses {train_poses!r}; use one of {', '.join(TRAIN_POSE_SOURCES)}")
    if train_stride < 1:
        raise InputFileError(f"train_stride = {train_stride}: must be a positive integer")
    dataset_root, out_dir = Path(dataset_root), Path(out_dir)
    scene_dir = dataset_root / scene
    if not scene_dir.is_dir():
        raise InputFileError(f"{scene_dir}: no such scene folder (7Scenes layout: <root>/<scene>/seq-XX/)")
    train_sequences = parse_split(scene_dir / "TrainSplit.txt")
    test_sequences = parse_split(scene_dir / "TestSplit.txt")
    pgt_path = Path(pgt_dir) / f"{scene}_test.txt"
    gt = readers.read_pgt(pgt_path)
    check_test_names(gt, train_sequences, test_sequences, pgt_path)

    model_source = training_model_dir(dataset_root, scene, train_model)
    source = train_poses if train_poses != "auto" else ("colmap" if model_source is not None else "dslam")
    model_dir, queries_path = out_dir / MODEL_DIR, out_dir / QUERY_LIST
    if source == "colmap":
        if model_source is None:
            raise InputFileError(
                f"no COLMAP model of the {scene} training images: pass train_model (--train-model) or put hloc's "
                f"model at {dataset_root / HLOC_MODEL.format(scene=scene)}, or use the D-SLAM poses (dslam)"
            )
        registered = readers.read_colmap(model_source)
        names = sorted(name for name in registered if sequence_of(name) in train_sequences and name not in gt)
        if not names:
            raise NameMismatchError(f"{model_source}: no registered image of the training sequences {train_sequences}")
        num_train = write_training_model(model_source, scene_dir, model_dir, keep=names[::train_stride])
        words = f"COLMAP model {model_source}, cameras rescaled to the image size"
    else:
        poses = dslam_poses(scene_dir, train_sequences)
        poses = {name: poses[name] for name in sorted(poses)[::train_stride]}
        write_reconstruction(dslam_reconstruction(poses, scene_dir), model_dir)
        num_train = len(poses)
        words = f"D-SLAM pose.txt (camera-to-world, inverted), f {DSLAM_FOCAL:g} px, c (320, 240) at 640x480"
    if train_stride > 1:
        words += f", stride {train_stride} (one image in {train_stride} by name)"
    write_query_list(queries_path, pgt_queries(pgt_path, scene_dir))
    logger.info("%s: %d training images (%s), %d queries", scene, num_train, source, len(gt))
    return PreparedScene(
        scene=scene,
        images_dir=scene_dir,
        model_dir=model_dir,
        queries_path=queries_path,
        gt=gt,
        num_train=num_train,
        sources={
            "training_poses": words,
            "query_intrinsics": "pGT focal, principal point at the image centre",
            "ground_truth": f"pGT {pgt_path}",
        },
    )


def run(
    dataset_root: str | Path,
    pgt_dir: str | Path,
    gaussians: str | Path | Mapping[str, str | Path],
    outputs: str | Path,
    scenes: Iterable[str] | None = None,
    train_poses: str = "auto",
    train_model: str | Path | None = None,
    train_stride: int = 1,
    build: BuildConfig | None = None,
    localizer: LocalizerConfig | None = None,
    run: RunSettings | None = None,
) -> dict:
    """Every input is checked and every scene prepared first (so that a bad input fails before any build), then
    each scene's map is built (reused unless ``run.overwrite``), its queries localized and scored; writes and
    returns the report of ``datasets.write_benchmark``. ``scenes`` defaults to those found under
    ``dataset_root``; ``gaussians`` and ``train_model`` are paths with ``{scene}`` (or a mapping); ``build``,
    ``localizer``, ``run``: the settings (defaults: the ``split`` and ``default`` presets, ``RunSettings()``)."""
    build, localizer, run = build or BuildConfig(), localizer or LocalizerConfig(), run or RunSettings()
    scenes = scenes_to_run(dataset_root, scenes, SCENES)
    outputs = Path(outputs)
    check_outputs_folder(outputs, [*((f"scene folder {scene} (--dataset)", Path(dataset_root) / scene)
                                     for scene in scenes), ("pGT folder (--pgt)", pgt_dir)])
    gaussians = scenes_gaussians(gaussians, scenes)

    prepared = [
        prepare_scene(dataset_root, scene, outputs / scene, pgt_dir, train_poses, train_model, train_stride)
        for scene in scenes
    ]
    records, errors = run_scenes(prepared, gaussians, outputs, build, localizer, run)
    return write_benchmark(DATASET_NAME, records, errors, outputs, build, localizer)
