"""hloc text files: query lists with intrinsics and pose results.

Query list: one line per image ``name MODEL width height params...`` (COLMAP camera model and parameters;
``#`` comments and blank lines ignored). Results: one line per query ``name qw qx qy qz tx ty tz``, the
world-to-camera pose (``p_cam = R p_world + t``, quaternion w, x, y, z).
"""

from __future__ import annotations

import functools
import math
from pathlib import Path

import numpy as np
import pycolmap
import torch

from gsff_plugin import logger
from gsff_plugin.errors import InputFileError, UnsupportedCameraError
from gsff_plugin.gaussians import matrix_to_quaternion, quaternion_to_matrix

from .atomic import atomic_write_text

CAMERA_MODELS = tuple(name for name in pycolmap.CameraModelId.__members__ if name != "INVALID")


@functools.cache
def num_camera_params(model: str) -> int:
    """Number of parameters of a COLMAP camera model."""
    return len(pycolmap.Camera.create_from_model_name(0, model, 1.0, 1, 1).params)


def data_lines(path: Path) -> list[tuple[int, list[str]]]:
    """(1-based line number, whitespace-split fields) of the non-blank, non-``#`` lines of a text file (query
    lists, results; also ``eval.readers.read_query_names``).

    UTF-8, with or without a byte-order mark; a binary or otherwise undecodable file is an InputFileError.
    """
    try:
        text = path.read_text(encoding="utf-8-sig")
    except OSError as error:
        raise InputFileError(f"{path}: cannot read ({error})") from error
    except UnicodeDecodeError as error:
        raise InputFileError(
            f"{path}: not a text file ({error.reason} at byte {error.start}); give the UTF-8 text file"
        ) from None
    if "\0" in text:
        raise InputFileError(f"{path}: not a text file (holds NUL bytes); give the UTF-8 text file")
    lines = [(number, line.split()) for number, line in enumerate(text.splitlines(), start=1)]
    return [(number, fields) for number, fields in lines if fields and not fields[0].startswith("#")]


def invalid_intrinsics(camera: pycolmap.Camera) -> str:
    """What makes ``camera`` unusable for a pose (size <= 0, non-finite parameters, focal length <= 0), or ""."""
    params = np.asarray(camera.params, dtype=np.float64)
    if camera.width <= 0 or camera.height <= 0:
        return f"image size {camera.width}x{camera.height} must be positive"
    if not np.isfinite(params).all():
        return f"camera parameters {params.tolist()} must be finite"
    focal = params[list(camera.focal_length_idxs())]
    if (focal <= 0).any():
        return (f"{camera.model_name} focal length {focal.tolist()} must be > 0 px (a negative focal length "
                "would give a pose turned by 180 deg); give the camera's intrinsics")
    return ""


def read_query_list(path: str | Path) -> list[tuple[str, pycolmap.Camera]]:
    """``(name, camera)`` per line of a query list with intrinsics, in file order. A file with no query, a name
    listed twice and a camera with a focal length <= 0 are InputFileErrors."""
    path = Path(path)
    queries, lines_of = [], {}
    lines = data_lines(path)
    if not lines:
        raise InputFileError(
            f"{path}: no query in the file (empty, or only comments); expected lines 'name MODEL width height "
            "params...'"
        )
    for number, fields in lines:
        where = f"{path}:{number}"
        if len(fields) < 4:
            raise InputFileError(
                f"{where}: expected 'name MODEL width height params...', got {' '.join(fields)!r}"
            )
        name, model = fields[0], fields[1]
        if name in lines_of:
            raise InputFileError(f"{where}: query {name!r} is listed again (first on line {lines_of[name]}); "
                                 "list each query once")
        lines_of[name] = number
        if model not in CAMERA_MODELS:
            raise UnsupportedCameraError(
                f"{where}: unknown camera model {model!r} in line {' '.join(fields)!r}; expected a COLMAP "
                f"model ({', '.join(CAMERA_MODELS)})"
            )
        expected = num_camera_params(model)
        try:
            width, height = int(fields[2]), int(fields[3])
            params = [float(value) for value in fields[4:]]
        except ValueError as error:
            raise InputFileError(f"{where}: bad number in {' '.join(fields)!r} ({error})") from error
        if len(params) != expected:
            raise InputFileError(
                f"{where}: camera model {model} takes {expected} parameters, got {len(params)}"
            )
        if width <= 0 or height <= 0 or not all(map(math.isfinite, params)):
            raise InputFileError(f"{where}: image size must be positive and parameters finite")
        camera = pycolmap.Camera(model=model, width=width, height=height, params=params)
        problem = invalid_intrinsics(camera)
        if problem:
            raise InputFileError(f"{where}: {problem}")
        queries.append((name, camera))
    return queries


def write_query_list(path: str | Path, queries: list[tuple[str, pycolmap.Camera]]) -> None:
    """Write ``(name, camera)`` pairs as a query list (full float precision), atomically."""
    lines = [
        " ".join(
            [name, camera.model_name, str(camera.width), str(camera.height)]
            + [repr(float(p)) for p in camera.params]
        )
        for name, camera in queries
    ]
    atomic_write_text(path, "".join(line + "\n" for line in lines))


def result_line(name: str, cam_from_world: np.ndarray) -> str:
    """One results line ``name qw qx qy qz tx ty tz`` (full float precision) of a 4x4 world-to-camera pose."""
    pose = np.asarray(cam_from_world, dtype=np.float64)
    quat = matrix_to_quaternion(torch.tensor(pose[None, :3, :3]))[0].numpy()  # a copy: poses may be read-only
    return " ".join([name] + [repr(float(v)) for v in (*quat, *pose[:3, 3])])


def write_results(path: str | Path, poses: dict[str, np.ndarray]) -> None:
    """Write world-to-camera 4x4 poses as ``name qw qx qy qz tx ty tz`` lines (sorted by name), atomically."""
    names = sorted(poses)
    if not names:
        atomic_write_text(path, "")
        return
    matrices = np.stack([np.asarray(poses[name], dtype=np.float64) for name in names])
    quats = matrix_to_quaternion(torch.from_numpy(matrices[:, :3, :3])).numpy()
    rows = np.concatenate([quats, matrices[:, :3, 3]], axis=1)
    lines = [" ".join([name] + [repr(float(v)) for v in row]) for name, row in zip(names, rows, strict=True)]
    atomic_write_text(path, "".join(line + "\n" for line in lines))


def read_results(path: str | Path) -> dict[str, np.ndarray]:
    """World-to-camera 4x4 float64 poses by name. Non-unit quaternions are normalised (with one warning).

    Like the reference evaluators, only the first 8 fields of a line are read: numeric columns after the pose
    (DSAC*'s two, ACE's errors and inlier count) are ignored with one notice; non-numeric ones are an error.
    """
    path = Path(path)
    names, rows, seen = [], [], set()
    extra_lines, extra_columns = 0, 0
    for number, fields in data_lines(path):
        where = f"{path}:{number}"
        if len(fields) < 8:
            raise InputFileError(f"{where}: expected 8 fields 'name qw qx qy qz tx ty tz', got {len(fields)}")
        try:
            values = [float(value) for value in fields[1:]]
        except ValueError as error:
            raise InputFileError(
                f"{where}: bad number ({error}); fields after the name must be numbers "
                "('name qw qx qy qz tx ty tz', then optional numeric columns, which are ignored)"
            ) from None
        if len(fields) > 8:
            extra_lines, extra_columns = extra_lines + 1, max(extra_columns, len(fields) - 8)
            values = values[:7]
        if not all(map(math.isfinite, values)):
            raise InputFileError(f"{where}: non-finite value (NaN or inf) in {' '.join(fields[:8])!r}")
        if fields[0] in seen:
            raise InputFileError(f"{where}: image {fields[0]!r} appears twice")
        seen.add(fields[0])
        names.append(fields[0])
        rows.append(values)
    if extra_lines:
        logger.info(
            "%s: read the pose 'name qw qx qy qz tx ty tz' of each line and ignored up to %d extra numeric "
            "column(s) after it on %d line(s)",
            path,
            extra_columns,
            extra_lines,
        )
    if not rows:
        return {}
    rows = np.asarray(rows, dtype=np.float64)
    norms = np.linalg.norm(rows[:, :4], axis=1)
    if (norms == 0).any():
        raise InputFileError(f"{path}: zero quaternion for image {names[int(np.argmax(norms == 0))]!r}")
    off = np.abs(norms - 1) > 1e-3
    if off.any():
        logger.warning(
            "%s: %d quaternions are not unit (e.g. %r, norm %.4g); normalised",
            path,
            int(off.sum()),
            names[int(np.argmax(off))],
            norms[int(np.argmax(off))],
        )
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    poses[:, :3, :3] = quaternion_to_matrix(torch.from_numpy(rows[:, :4])).numpy()
    poses[:, :3, 3] = rows[:, 4:]
    return dict(zip(names, poses, strict=True))
