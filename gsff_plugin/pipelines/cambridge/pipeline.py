"""Cambridge Landmarks end to end (after hloc's pipelines/Cambridge): prepare, build, localize, score, table
(``run``).

Inputs, in the original layouts:
- ``dataset_root/<Scene>/``: the images (``seqN/frameNNNNN.png``, about 1920x1080) and ``dataset_{train,test}.txt``;
- hloc's ground truth ``<gt_dir>/<Scene>/{model_train, empty_all, list_query.txt}`` (``gt_dir`` defaults to
  ``dataset_root/CambridgeLandmarks_Colmap_Retriangulated_1024px``): COLMAP models with SIMPLE_RADIAL cameras at
  1024 px, ``model_train`` the training images with points, ``empty_all`` every image (text, no points), and
  the query names;
- a trained 3DGS per scene, in the frame of those models.

Preparation (per scene, under ``outputs/<Scene>/``): ``model_train/`` = hloc's ``model_train`` with every camera
rescaled to the size of its image files (f and principal point scaled, k unchanged, as hloc's
``scale_sfm_images``); the query list = the ``list_query.txt`` images with their ``empty_all`` cameras rescaled
the same way (as hloc's ``create_query_list_with_intrinsics``). Ground truth: the ``empty_all`` poses of the
queries (``"colmap"``, what hloc scores against) or the scene's ``dataset_test.txt`` (``"dataset"``: camera
centre C and world-to-camera rotation R, so ``t = -R C``).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from pathlib import Path

from gsff_plugin import logger
from gsff_plugin.adapters.colmap import read_reconstruction
from gsff_plugin.adapters.hloc_io import write_query_list
from gsff_plugin.adapters.images import image_size
from gsff_plugin.adapters.scene_prep import require_images, scaled_camera, write_training_model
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

SCENES = ("GreatCourt", "KingsCollege", "OldHospital", "ShopFacade", "StMarysChurch")
"""The five scenes in the paper's column order."""
HLOC_GT_DIR = "CambridgeLandmarks_Colmap_Retriangulated_1024px"
GT_SOURCES = ("colmap", "dataset")
DATASET_NAME = "Cambridge Landmarks"


def query_cameras(empty_all: str | Path, names: list[str], images_dir: str | Path) -> list:
    """``(name, pycolmap.Camera)`` per query: its camera in the COLMAP model ``empty_all`` rescaled to the size of
    its image file under ``images_dir``."""

    reconstruction = read_reconstruction(empty_all)
    images = {image.name: image for image in reconstruction.images.values()}
    unknown = [name for name in names if name not in images]
    if unknown:
        raise NameMismatchError(
            f"{empty_all}: {len(unknown)} query images of the list are not in this model, e.g. {unknown[:5]}; "
            "give list_query.txt and empty_all of the same scene"
        )
    images_dir = Path(images_dir)
    require_images(images_dir, names, "query")
    queries = []
    for name in names:
        width, height = image_size(images_dir / name)
        camera = reconstruction.cameras[images[name].camera_id]
        queries.append((name, scaled_camera(camera, width, height, where=str(images_dir / name))))
    return queries


def ground_truth(scene_dir: Path, hloc_dir: Path, names: list[str], source: str = "colmap") -> dict:
    """The queries' poses ``{name: (4,4) cam_from_world}``: from hloc's ``empty_all`` (``"colmap"``, limited to
    ``names``) or from ``scene_dir/dataset_test.txt`` (``"dataset"``, every line)."""
    if source == "colmap":
        poses = readers.read_colmap(hloc_dir / "empty_all")
        missing = [name for name in names if name not in poses]
        if missing:
            raise NameMismatchError(
                f"{hloc_dir / 'empty_all'}: {len(missing)} queries have no pose, e.g. {missing[:5]}"
            )
        return {name: poses[name] for name in names}
    if source == "dataset":
        return readers.read_cambridge(scene_dir / "dataset_test.txt")
    raise InputFileError(f"unknown ground truth {source!r}; use one of {', '.join(GT_SOURCES)}")


def hloc_gt_dir(dataset_root: str | Path, gt_dir: str | Path | None, scene: str) -> Path:
    """``<gt_dir>/<scene>`` (default ``gt_dir``: ``dataset_root/CambridgeLandmarks_Colmap_Retriangulated_1024px``)."""
    folder = Path(gt_dir) if gt_dir is not None else Path(dataset_root) / HLOC_GT_DIR
    folder = folder / scene
    if not (folder / "model_train").is_dir():
        raise InputFileError(
            f"{folder}: no hloc ground truth here (model_train/, empty_all/, list_query.txt); download hloc's "
            f"{HLOC_GT_DIR} and pass its folder as gt_dir (--gt-dir)"
        )
    return folder


def prepare_scene(
    dataset_root: str | Path,
    scene: str,
    out_dir: str | Path,
    gt_dir: str | Path | None = None,
    gt_source: str = "colmap",
) -> PreparedScene:
    """Write ``out_dir/model_train`` and the query list of ``scene`` (see the module docstring); return them
    with the queries' ground truth."""
    scene_dir, out_dir = Path(dataset_root) / scene, Path(out_dir)
    if not scene_dir.is_dir():
        raise InputFileError(f"{scene_dir}: no such scene folder (Cambridge Landmarks layout: <root>/<Scene>/seqN/)")
    hloc_dir = hloc_gt_dir(dataset_root, gt_dir, scene)
    names = readers.read_query_names(hloc_dir / "list_query.txt")
    model_dir, queries_path = out_dir / MODEL_DIR, out_dir / QUERY_LIST
    num_train = write_training_model(hloc_dir / "model_train", scene_dir, model_dir)
    write_query_list(queries_path, query_cameras(hloc_dir / "empty_all", names, scene_dir))
    gt = ground_truth(scene_dir, hloc_dir, names, gt_source)
    gt_words = (
        f"hloc empty_all ({hloc_dir / 'empty_all'})" if gt_source == "colmap"
        else f"dataset_test.txt ({scene_dir / 'dataset_test.txt'})"
    )
    logger.info("%s: %d training images, %d queries", scene, num_train, len(names))
    return PreparedScene(
        scene=scene,
        images_dir=scene_dir,
        model_dir=model_dir,
        queries_path=queries_path,
        gt=gt,
        num_train=num_train,
        sources={
            "training_poses": f"hloc model_train, cameras rescaled to the image size ({hloc_dir / 'model_train'})",
            "query_intrinsics": "hloc empty_all SIMPLE_RADIAL, rescaled to the image size",
            "ground_truth": gt_words,
        },
    )


def run(
    dataset_root: str | Path,
    gaussians: str | Path | Mapping[str, str | Path],
    outputs: str | Path,
    scenes: Iterable[str] | None = None,
    gt_dir: str | Path | None = None,
    gt_source: str = "colmap",
    build: BuildConfig | None = None,
    localizer: LocalizerConfig | None = None,
    run: RunSettings | None = None,
) -> dict:
    """Every input is checked and every scene prepared first (so that a bad input fails before any build), then
    each scene's map is built (reused unless ``run.overwrite``), its queries localized and scored; writes and
    returns the report of ``datasets.write_benchmark``. ``scenes`` defaults to those found under
    ``dataset_root``; ``gaussians`` is a path with ``{scene}`` or a mapping scene -> path; ``build``,
    ``localizer``, ``run``: the settings (defaults: the ``split`` and ``default`` presets, ``RunSettings()``)."""
    build, localizer, run = build or BuildConfig(), localizer or LocalizerConfig(), run or RunSettings()
    if gt_source not in GT_SOURCES:
        raise InputFileError(f"unknown ground truth {gt_source!r}; use one of {', '.join(GT_SOURCES)}")
    scenes = scenes_to_run(dataset_root, scenes, SCENES)
    outputs, gt_dir = Path(outputs), Path(gt_dir) if gt_dir is not None else Path(dataset_root) / HLOC_GT_DIR
    check_outputs_folder(outputs, [*((f"scene folder {scene} (--dataset)", Path(dataset_root) / scene)
                                     for scene in scenes), ("hloc ground truth folder (--gt-dir)", gt_dir)])
    gaussians = scenes_gaussians(gaussians, scenes)

    prepared = [prepare_scene(dataset_root, scene, outputs / scene, gt_dir, gt_source) for scene in scenes]
    records, errors = run_scenes(prepared, gaussians, outputs, build, localizer, run)
    return write_benchmark(DATASET_NAME, records, errors, outputs, build, localizer)
