"""Readers of estimated poses and ground truth, all returning ``{image name: 4x4 cam_from_world}``.

Every pose is a float64 (4,4) world-to-camera matrix (``p_cam = R p_world + t``); quaternions in files are
w, x, y, z. Names are kept exactly as written (``seq-01/frame-000000.color.png``, ``seq2/frame00001.png``).

Formats:
- hloc results: ``name qw qx qy qz tx ty tz`` per line (``#`` comments and blank lines allowed; numeric columns
  after the pose, as DSAC* and ACE write, ignored), read by ``gsff_plugin.adapters.hloc_io``.
- query lists: an hloc query list (``name MODEL width height params...``) or one name a line; the first field of
  each line is the name.
- 7Scenes pseudo ground truth (Brachmann et al. 2021): ``name qw qx qy qz tx ty tz f``, f the focal length in
  pixels at 640x480 (principal point at the image centre).
- Cambridge Landmarks ``dataset_{train,test}.txt``: 3 header lines, then ``name X Y Z W P Q R`` with
  (X, Y, Z) the camera centre and (W, P, Q, R) the world-to-camera rotation, so ``t = -R C``.
- a COLMAP model folder (``images.bin`` or ``images.txt``): the registered images by name.

Text files are UTF-8 (a leading byte-order mark is ignored). Bad lines raise :class:`InputFileError` naming
the file and line; in ground-truth files a quaternion whose
norm is off 1 by more than ``QUATERNION_NORM_TOLERANCE`` is normalised with a warning (files with 6 decimals
are off by ~1e-6).
"""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Iterable, Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import torch
from gsff_plugin.adapters import hloc_io
from gsff_plugin.adapters.colmap import pose_matrix, read_reconstruction

from gsff_plugin import logger
from gsff_plugin.errors import InputFileError, NameMismatchError
from gsff_plugin.gaussians import quaternion_to_matrix

GT_FORMATS = ("colmap", "pgt", "cambridge", "hloc")
QUATERNION_NORM_TOLERANCE = 1e-4
CAMBRIDGE_HEADER_LINES = 3

RESULTS_LAYOUT = "name qw qx qy qz tx ty tz"
PGT_LAYOUT = "name qw qx qy qz tx ty tz f"
CAMBRIDGE_LAYOUT = "name X Y Z W P Q R"


@contextmanager
def _open_text(path: Path) -> Iterator[Iterator[str]]:
    """The lines of a UTF-8 text file (a byte-order mark skipped); an undecodable file raises InputFileError."""
    with open(path, encoding="utf-8-sig") as handle:
        try:
            yield handle
        except UnicodeDecodeError as error:
            raise InputFileError(
                f"{path}: not a text file ({error.reason} at byte {error.start}); give a text pose file"
            ) from None


def _parse_table(path: Path, layout: str, skip_lines: int = 0) -> tuple[list[str], np.ndarray, list[int]]:
    """Names, (N, K) float64 values and 1-based line numbers of the pose lines of a text file.

    Each line must hold exactly the fields of ``layout`` (a name, then K numbers), all finite; names must be
    unique. Blank lines and ``#`` comments are skipped, and so are the first ``skip_lines`` lines.
    """
    path = Path(path)
    if not path.is_file():
        raise InputFileError(f"{path}: no such file; give the path of a '{layout}' pose file")
    num_fields = len(layout.split())
    names: list[str] = []
    rows: list[list[float]] = []
    line_numbers: list[int] = []
    first_line: dict[str, int] = {}
    with _open_text(path) as handle:
        for number, line in enumerate(handle, start=1):
            text = line.strip()
            if number <= skip_lines or not text or text.startswith("#"):
                continue
            fields = text.split()
            if len(fields) != num_fields:
                raise InputFileError(
                    f"{path}:{number}: expected {num_fields} fields '{layout}', found {len(fields)}: "
                    f"{text[:120]!r}; fix or remove that line (cut off extra columns of other tools first)"
                )
            try:
                values = [float(field) for field in fields[1:]]
            except ValueError:
                raise InputFileError(
                    f"{path}:{number}: fields after the name must be numbers ('{layout}'): {text[:120]!r}"
                ) from None
            if not all(math.isfinite(value) for value in values):
                raise InputFileError(
                    f"{path}:{number}: non-finite value (NaN or inf) in {text[:120]!r}; "
                    "write no line for a query without a pose instead"
                )
            if fields[0] in first_line:
                raise InputFileError(
                    f"{path}:{number}: image {fields[0]!r} already has a pose on line "
                    f"{first_line[fields[0]]}; keep one line per image"
                )
            first_line[fields[0]] = number
            names.append(fields[0])
            rows.append(values)
            line_numbers.append(number)
    if not names:
        raise InputFileError(f"{path}: the file holds no pose lines ('{layout}'); empty or the wrong file?")
    return names, np.asarray(rows, dtype=np.float64), line_numbers


def _rotations(quats: np.ndarray, path: Path, line_numbers: list[int]) -> np.ndarray:
    """(N,4) w, x, y, z quaternions read from ``path`` to (N,3,3) rotations; warns about non-unit ones."""
    norms = np.linalg.norm(quats, axis=1)
    zero = np.flatnonzero(norms == 0)
    if zero.size:
        raise InputFileError(f"{path}:{line_numbers[zero[0]]}: zero quaternion (qw qx qy qz all 0)")
    off = np.flatnonzero(np.abs(norms - 1) > QUATERNION_NORM_TOLERANCE)
    if off.size:
        logger.warning(
            "%s: %d quaternion(s) are not unit (first on line %d, norm %.6g); normalised",
            path,
            off.size,
            line_numbers[off[0]],
            norms[off[0]],
        )
    return quaternion_to_matrix(torch.from_numpy(quats)).numpy()


def _poses(rotations: np.ndarray, translations: np.ndarray) -> np.ndarray:
    """(N,4,4) world-to-camera matrices from (N,3,3) rotations and (N,3) translations."""
    poses = np.tile(np.eye(4), (len(rotations), 1, 1))
    poses[:, :3, :3] = rotations
    poses[:, :3, 3] = translations
    return poses


def read_results(path: str | Path) -> dict[str, np.ndarray]:
    """An hloc results file (``name qw qx qy qz tx ty tz``, world-to-camera) as ``{name: (4,4)}``.

    Parsed by ``adapters.hloc_io.read_results`` (line-numbered errors, non-unit quaternions normalised with a
    warning, numeric columns after the pose ignored). A file without any pose line (a run where nothing
    localized) gives ``{}`` with a warning: every query then counts as not localized.
    """
    poses = hloc_io.read_results(path)
    if not poses:
        logger.warning("%s: holds no pose lines ('%s'); every query counts as not localized", path, RESULTS_LAYOUT)
    return poses


def read_hloc_gt(path: str | Path) -> dict[str, np.ndarray]:
    """Ground truth in hloc's results format (``gsff synth``'s ``queries_gt.txt``); it must hold poses."""
    poses = hloc_io.read_results(path)
    if not poses:
        raise InputFileError(f"{path}: the ground-truth file holds no pose lines ('{RESULTS_LAYOUT}')")
    return poses


def read_query_names(path: str | Path) -> list[str]:
    """The query names of an hloc query list (``name MODEL width height params...``) or of a list of names (one
    a line): the first field of each non-blank, non-``#`` line, in file order, each once."""
    path = Path(path)
    if not path.is_file():
        raise InputFileError(
            f"{path}: no such file; give the query list (hloc's 'name MODEL width height params...' or one name a line)"
        )
    names: list[str] = []
    first_line: dict[str, int] = {}
    for number, fields in hloc_io.data_lines(path):
        if fields[0] in first_line:
            raise InputFileError(
                f"{path}:{number}: query {fields[0]!r} is already listed on line {first_line[fields[0]]}; "
                "keep one line per query"
            )
        first_line[fields[0]] = number
        names.append(fields[0])
    if not names:
        raise InputFileError(f"{path}: the query list names no image; empty or the wrong file?")
    return names


def match_suffix_names(
    estimates: Mapping[str, np.ndarray], gt_names: Iterable[str], path: str | Path
) -> dict[str, np.ndarray]:
    """``estimates`` with each name that is not a ground-truth name but the tail of exactly one (``frame.png``
    or ``seq1/frame.png`` for ``.../seq1/frame.png``, as hloc's ``localize_sfm`` writes without
    ``prepend_camera_name``) renamed to it, with one notice.

    A tail shared by several ground-truth names, or one whose full name also has an estimate, raises
    :class:`NameMismatchError` naming an example (``path`` is the results file).
    """
    gt_names = list(gt_names)
    known = set(gt_names)
    loose = [name for name in estimates if name not in known]
    if not loose:
        return dict(estimates)
    by_tail: dict[str, list[str]] = defaultdict(list)
    for name in gt_names:
        parts = name.split("/")
        for start in range(1, len(parts)):
            by_tail["/".join(parts[start:])].append(name)
    renamed = {}
    for name in loose:
        candidates = by_tail.get(name, [])
        if len(candidates) > 1:
            raise NameMismatchError(
                f"{path}: result {name!r} is the end of {len(candidates)} ground-truth names ({candidates[0]!r}, "
                f"{candidates[1]!r}{', ...' if len(candidates) > 2 else ''}); write the results with full image "
                "names (hloc: localize_sfm with prepend_camera_name=True, or the names of the query list)"
            )
        if candidates:
            if candidates[0] in estimates:
                raise NameMismatchError(
                    f"{path}: both {name!r} and {candidates[0]!r} have a pose; keep one line per image"
                )
            renamed[name] = candidates[0]
    if renamed:
        example = next(iter(renamed.items()))
        logger.info(
            "%s: matched %d result name(s) to the ground-truth name they end (e.g. %r -> %r)",
            path,
            len(renamed),
            *example,
        )
    return {renamed.get(name, name): pose for name, pose in estimates.items()}


def read_pgt(path: str | Path) -> dict[str, np.ndarray]:
    """A 7Scenes pseudo-GT file (``name qw qx qy qz tx ty tz f``) as ``{name: (4,4) cam_from_world}``."""
    path = Path(path)
    names, values, lines = _parse_table(path, PGT_LAYOUT)
    return dict(zip(names, _poses(_rotations(values[:, :4], path, lines), values[:, 4:7]), strict=True))


def read_pgt_focals(path: str | Path) -> dict[str, float]:
    """The focal lengths (pixels at 640x480, principal point at the centre) of a 7Scenes pseudo-GT file."""
    names, values, _ = _parse_table(Path(path), PGT_LAYOUT)
    return dict(zip(names, values[:, 7].tolist(), strict=True))


def read_cambridge(path: str | Path) -> dict[str, np.ndarray]:
    """A Cambridge Landmarks ``dataset_*.txt`` (3 header lines, ``name X Y Z W P Q R``) as ``{name: (4,4)}``.

    (X, Y, Z) is the camera centre C and (W, P, Q, R) the world-to-camera rotation R, so ``t = -R C``.
    """
    path = Path(path)
    names, values, lines = _parse_table(path, CAMBRIDGE_LAYOUT, skip_lines=CAMBRIDGE_HEADER_LINES)
    rotations = _rotations(values[:, 3:7], path, lines)
    translations = -np.einsum("nij,nj->ni", rotations, values[:, :3])
    return dict(zip(names, _poses(rotations, translations), strict=True))


def read_colmap(path: str | Path) -> dict[str, np.ndarray]:
    """The registered images of a COLMAP model folder (binary or text) as ``{name: (4,4) cam_from_world}``."""

    path = Path(path)
    if not ((path / "images.bin").is_file() or (path / "images.txt").is_file()):
        raise InputFileError(
            f"{path}: not a COLMAP model folder (no images.bin or images.txt); "
            "give the folder that holds them, e.g. .../sparse/0"
        )
    reconstruction = read_reconstruction(path)
    poses = {}
    for image in reconstruction.images.values():
        if image.has_pose:
            poses[image.name] = pose_matrix(image.cam_from_world())
    if not poses:
        raise InputFileError(f"{path}: the COLMAP model has no registered images")
    return poses


def _first_lines(path: Path, count: int) -> list[list[str]]:
    with _open_text(path) as handle:
        return [line.split() for _, line in zip(range(count), handle, strict=False)]


def _is_pose_line(fields: list[str], num_fields: int) -> bool:
    if len(fields) != num_fields:
        return False
    try:
        [float(field) for field in fields[1:]]
    except ValueError:
        return False
    return True


def detect_gt_format(path: str | Path) -> str:
    """``"colmap"``, ``"pgt"``, ``"cambridge"`` or ``"hloc"`` from what ``path`` is and how its first lines look.

    A folder with ``images.bin``/``images.txt`` is a COLMAP model; a file named ``dataset_*.txt``, or whose
    first line is not a pose line but whose 4th is (``name`` + 7 numbers), is Cambridge; 9-field lines
    (``name`` + 7 numbers + focal) are 7Scenes pseudo-GT; 8-field pose lines from the first line on are poses in
    hloc's results format (``gsff synth`` writes its ``queries_gt.txt`` so).
    """
    path = Path(path)
    if path.is_dir():
        if (path / "images.bin").is_file() or (path / "images.txt").is_file():
            return "colmap"
        raise InputFileError(
            f"{path}: a folder without images.bin or images.txt is no COLMAP model; give "
            "the model folder (e.g. .../sparse/0), a pGT file or a Cambridge dataset_*.txt"
        )
    if not path.is_file():
        raise InputFileError(f"{path}: no such file or folder (ground truth)")
    if path.name.startswith("dataset_") and path.suffix == ".txt":
        return "cambridge"
    lines = _first_lines(path, CAMBRIDGE_HEADER_LINES + 1)
    pose_lines = [fields for fields in lines if fields and not fields[0].startswith("#")]
    if pose_lines and _is_pose_line(pose_lines[0], len(PGT_LAYOUT.split())):
        return "pgt"
    if pose_lines and pose_lines[0] == lines[0] and _is_pose_line(lines[0], len(RESULTS_LAYOUT.split())):
        return "hloc"
    if (
        len(lines) > CAMBRIDGE_HEADER_LINES
        and not _is_pose_line(lines[0], len(CAMBRIDGE_LAYOUT.split()))
        and _is_pose_line(lines[CAMBRIDGE_HEADER_LINES], len(CAMBRIDGE_LAYOUT.split()))
    ):
        return "cambridge"
    raise InputFileError(
        f"{path}: cannot tell the ground-truth format (expected a COLMAP model folder, 7Scenes pGT lines "
        f"'{PGT_LAYOUT}', or a Cambridge file with {CAMBRIDGE_HEADER_LINES} header lines then "
        f"'{CAMBRIDGE_LAYOUT}'); pass --gt-format"
    )


def read_gt(path: str | Path, gt_format: str = "auto") -> dict[str, np.ndarray]:
    """Ground-truth poses ``{name: (4,4) cam_from_world}`` from ``path`` in ``gt_format`` (or detected)."""
    if gt_format == "auto":
        gt_format = detect_gt_format(path)
    readers = {"colmap": read_colmap, "pgt": read_pgt, "cambridge": read_cambridge, "hloc": read_hloc_gt}
    if gt_format not in readers:
        raise InputFileError(f"unknown ground-truth format {gt_format!r}; use auto, {', '.join(GT_FORMATS)}")
    return readers[gt_format](path)
