"""Write a synthetic scene as the files a real user has, plus its ground truth.

Layout of the folder (written atomically: a temporary folder beside it, renamed into place)::

    sparse/                       COLMAP binary model of the training views (PINHOLE), points3D on the surfaces
    images/train/0000.png ...     training images (rendered)
    images/query/0000.png ...     query images (rendered, then exposure, blur and noise)
    gaussians.ply                 the 3DGS, Inria PLY layout
    queries_with_intrinsics.txt   hloc query list: ``query/0000.png PINHOLE w h fx fy cx cy``
    gt/                           COLMAP binary model with every view (training and queries) and the points3D
    queries_gt.txt                hloc results format: ``name qw qx qy qz tx ty tz`` (world-to-camera)
    synthetic.json                how it was made: preset, seed, counts, query kinds (``SCENE_MARKER``)
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import cv2
import numpy as np
import pycolmap
import torch

from gsff_plugin.errors import InvalidConfigError
from gsff_plugin.synthetic.artefacts import KINDS
from gsff_plugin.synthetic.scene import SyntheticScene

from .atomic import atomic_folder
from .colmap import write_colmap_model
from .hloc_io import write_query_list, write_results
from .outputs import check_output
from .ply import write_ply

SCENE_MARKER = "synthetic.json"
"""The file that makes a folder a synthetic scene (the only kind of folder ``overwrite`` replaces)."""


def write_png(path: Path, image: torch.Tensor) -> None:
    """Write a (3, H, W) float RGB image in [0, 1] as an 8-bit PNG (rounded)."""
    rgb = (image.detach().cpu().clamp(0, 1) * 255).round().to(torch.uint8).permute(1, 2, 0).numpy()
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), np.ascontiguousarray(rgb[..., ::-1])):
        raise OSError(f"{path}: could not write the PNG image")


def _description(scene: SyntheticScene) -> dict:
    counts = torch.bincount(scene.labels.long(), minlength=len(KINDS)).tolist()
    return {
        "preset": dataclasses.asdict(scene.preset),
        "seed": scene.seed,
        "num_gaussians": len(scene.gaussians),
        "gaussians_by_kind": dict(zip(KINDS, counts, strict=True)),
        "spacing_m": scene.spacing,
        "num_points3d": len(scene.points_xyz),
        "train": [v.name for v in scene.train_views],
        "queries": {v.name: kind for v, kind in zip(scene.query_views, scene.query_kinds, strict=True)},
    }


def write_scene(scene: SyntheticScene, out_dir: str | Path, overwrite: bool = False) -> Path:
    """Write ``scene`` (rendered: ``make_scene(..., render=True)``) into ``out_dir`` (see the module
    docstring); an existing ``out_dir`` raises OutputExistsError unless ``overwrite``, and ``overwrite`` replaces
    only an earlier scene (``SCENE_MARKER``) or an empty folder (``outputs.check_output``). Returns ``out_dir``."""
    if scene.train_images is None or scene.query_images is None:
        raise InvalidConfigError("write_scene needs the images: make the scene with render=True")
    out_dir = check_output(out_dir, overwrite, marker=SCENE_MARKER, kind="synthetic scene folder")
    with atomic_folder(out_dir, overwrite=overwrite) as tmp:
        for view, image in zip(
            scene.train_views + scene.query_views, scene.train_images + scene.query_images, strict=True
        ):
            write_png(tmp / "images" / view.name, image)
        write_colmap_model(tmp / "sparse", scene.train_views, scene.points_xyz, scene.points_rgb)
        write_colmap_model(tmp / "gt", scene.train_views + scene.query_views, scene.points_xyz, scene.points_rgb)
        write_ply(tmp / "gaussians.ply", scene.gaussians)
        queries = [
            (
                v.name,
                pycolmap.Camera(
                    model="PINHOLE", width=v.width, height=v.height, params=[v.K[0, 0], v.K[1, 1], v.K[0, 2], v.K[1, 2]]
                ),
            )
            for v in scene.query_views
        ]
        write_query_list(tmp / "queries_with_intrinsics.txt", queries)
        write_results(tmp / "queries_gt.txt", {v.name: v.cam_from_world for v in scene.query_views})
        (tmp / SCENE_MARKER).write_text(json.dumps(_description(scene), indent=1) + "\n", encoding="utf-8")
    return out_dir
