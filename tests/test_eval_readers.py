"""Readers of results and ground truth: formats, conventions and bad input (gsff_plugin.eval.readers)."""

from pathlib import Path

import cv2
import numpy as np
import pycolmap
import pytest
from gsff_plugin.eval import readers

from gsff_plugin import logger
from gsff_plugin.errors import InputFileError

PGT = Path(__file__).resolve().parents[2] / "shared" / "data" / "pgt_7scenes"
needs_pgt = pytest.mark.skipif(not PGT.is_dir(), reason="../shared/data/pgt_7scenes is absent")


@pytest.fixture
def gsff_log(caplog, monkeypatch):
    """caplog that sees the package logger (which does not propagate to the root logger by default)."""
    monkeypatch.setattr(logger, "propagate", True)
    return caplog


def random_poses(count: int, seed: int = 0) -> list[tuple[np.ndarray, np.ndarray]]:
    """(R, t) world-to-camera pairs, rotations from random Rodrigues vectors (cv2, not the code)."""
    rng = np.random.default_rng(seed)
    return [(cv2.Rodrigues(rng.normal(size=3))[0], rng.normal(size=3) * 5) for _ in range(count)]


def wxyz(rotation: np.ndarray) -> np.ndarray:
    """w, x, y, z quaternion of a rotation matrix via pycolmap (stores x, y, z, w)."""
    return pycolmap.Rotation3d(rotation).quat[[3, 0, 1, 2]]


def write_lines(path: Path, lines: list[str]) -> Path:
    path.write_text("\n".join(lines) + "\n")
    return path


def test_results_round_trip_to_world_to_camera_matrices(tmp_path):
    poses = random_poses(5)
    lines = ["# hloc results", ""] + [
        f"seq-01/frame-{i:06d}.color.png " + " ".join(f"{v:.17g}" for v in (*wxyz(R), *t))
        for i, (R, t) in enumerate(poses)
    ]
    read = readers.read_results(write_lines(tmp_path / "results.txt", lines))
    assert list(read) == [f"seq-01/frame-{i:06d}.color.png" for i in range(5)]
    for (R, t), matrix in zip(poses, read.values(), strict=True):
        assert matrix.shape == (4, 4) and matrix.dtype == np.float64
        np.testing.assert_allclose(matrix[:3, :3], R, atol=1e-12)
        np.testing.assert_allclose(matrix[:3, 3], t, atol=1e-12)
        np.testing.assert_array_equal(matrix[3], [0, 0, 0, 1])


@pytest.mark.parametrize(
    ("line", "message"),
    [
        ("b.png 1 0 0 0 1 2", "expected 8 fields"),
        ("b.png 1 0 0 0 1 2 3 0.5 0.2", "expected 8 fields"),
        ("b.png 1 0 0 0 nan 2 3", "non-finite"),
    ],
)
def test_bad_results_lines_name_file_and_line(tmp_path, line, message):
    path = write_lines(tmp_path / "results.txt", ["a.png 1 0 0 0 1 2 3", "", line])
    with pytest.raises(InputFileError, match=message) as error:
        readers.read_results(path)
    assert f"{path}:3" in str(error.value)


@pytest.mark.parametrize("text", ["", "\n\n", "# only a comment\n"])
def test_empty_results_file_is_a_clear_error(tmp_path, text):
    path = tmp_path / "results.txt"
    path.write_text(text)
    with pytest.raises(InputFileError, match="holds no pose lines"):
        readers.read_results(path)


def test_non_unit_result_quaternion_is_normalised_with_a_warning(tmp_path, gsff_log):
    R, t = random_poses(1, seed=3)[0]
    q = wxyz(R)
    lines = [
        f"a.png {' '.join(map(str, q))} 0 0 0",
        f"b.png {' '.join(map(str, 2.5 * q))} {t[0]} {t[1]} {t[2]}",
    ]
    read = readers.read_results(write_lines(tmp_path / "results.txt", lines))
    np.testing.assert_allclose(read["b.png"][:3, :3], R, atol=1e-12)
    np.testing.assert_allclose(read["b.png"][:3, 3], t, atol=1e-12)
    warnings = [record.getMessage() for record in gsff_log.records if record.levelname == "WARNING"]
    assert len(warnings) == 1 and "not unit" in warnings[0]


# Ground-truth files: eval's own parser (one name and K numbers per line).


def pgt_line(name: str, R: np.ndarray, t: np.ndarray, scale: float = 1.0, digits: int = 17) -> str:
    return f"{name} " + " ".join(f"{v:.{digits}g}" for v in (*(scale * wxyz(R)), *t, 525.0))


@pytest.mark.parametrize(
    ("line", "message"),
    [
        ("b.png 1 0 0 0 1 2 3", "expected 9 fields 'name qw qx qy qz tx ty tz f', found 8"),
        ("b.png 1 0 0 0 1 2 3 525 0.2", "found 10"),
        ("b.png 1 0 0 0 nan 2 3 525", "non-finite"),
        ("b.png 1 0 0 0 inf 2 3 525", "non-finite"),
        ("b.png 1 0 0 0 one 2 3 525", "must be numbers"),
        ("b.png 0 0 0 0 1 2 3 525", "zero quaternion"),
        ("a.png 1 0 0 0 4 5 6 525", "already has a pose on line 1"),
    ],
)
def test_bad_ground_truth_lines_name_file_and_line(tmp_path, line, message):
    path = write_lines(tmp_path / "scene_test.txt", ["a.png 1 0 0 0 1 2 3 525", "", line])
    with pytest.raises(InputFileError, match=message) as error:
        readers.read_pgt(path)
    assert f"{path}:3" in str(error.value)


def test_missing_empty_and_binary_ground_truth_files_are_clear_errors(tmp_path):
    with pytest.raises(InputFileError, match="no such file"):
        readers.read_pgt(tmp_path / "absent.txt")
    with pytest.raises(InputFileError, match="holds no pose lines"):
        readers.read_pgt(write_lines(tmp_path / "empty.txt", ["# nothing"]))
    binary = tmp_path / "scene_test.txt"
    binary.write_bytes(bytes(range(256)))
    with pytest.raises(InputFileError, match="not a text file"):
        readers.read_pgt(binary)
    with pytest.raises(InputFileError, match="not a text file"):
        readers.detect_gt_format(binary)


def test_non_unit_ground_truth_quaternion_is_normalised_with_a_warning(tmp_path, gsff_log):
    (R0, t0), (R1, t1) = random_poses(2, seed=3)
    lines = [pgt_line("a.png", R0, t0), pgt_line("b.png", R1, t1, scale=2.5)]
    read = readers.read_pgt(write_lines(tmp_path / "scene_test.txt", lines))
    np.testing.assert_allclose(read["b.png"][:3, :3], R1, atol=1e-12)
    np.testing.assert_allclose(read["b.png"][:3, 3], t1, atol=1e-12)
    warnings = [record.getMessage() for record in gsff_log.records if record.levelname == "WARNING"]
    assert len(warnings) == 1 and "1 quaternion(s) are not unit" in warnings[0] and "line 2" in warnings[0]


def test_quaternions_rounded_to_six_digits_do_not_warn(tmp_path, gsff_log):
    lines = [pgt_line(f"x{i}.png", R, t, digits=6) for i, (R, t) in enumerate(random_poses(20))]
    readers.read_pgt(write_lines(tmp_path / "scene_test.txt", lines))
    assert not [record for record in gsff_log.records if record.levelname == "WARNING"]


@needs_pgt
def test_pgt_file_poses_and_focals():
    path = PGT / "pgt" / "sfm" / "7scenes" / "stairs_test.txt"
    poses = readers.read_pgt(path)
    focals = readers.read_pgt_focals(path)
    assert len(poses) == len(focals) == 1000
    assert set(focals.values()) == {525.505}
    first = path.read_text().splitlines()[0].split()
    q = np.array(first[1:5], dtype=float)
    expected = pycolmap.Rotation3d(q[[1, 2, 3, 0]] / np.linalg.norm(q)).matrix()
    np.testing.assert_allclose(poses[first[0]][:3, :3], expected, atol=1e-12)
    np.testing.assert_allclose(poses[first[0]][:3, 3], np.array(first[5:8], dtype=float))
    assert readers.detect_gt_format(path) == "pgt"
    assert readers.read_gt(path).keys() == poses.keys()


def cambridge_lines(poses) -> list[str]:
    """A dataset_test.txt as Cambridge ships it: 3 header lines (the third blank), then name X Y Z W P Q R."""
    lines = ["Visual Landmark Dataset V1", "ImageFile, Camera Position [X Y Z W P Q R]", ""]
    for i, (R, t) in enumerate(poses):
        center = -R.T @ t
        lines.append(f"seq2/frame{i + 1:05d}.png " + " ".join(f"{v:.12f}" for v in (*center, *wxyz(R))))
    return lines


@pytest.mark.parametrize("file_name", ["dataset_test.txt", "renamed.txt"])
def test_cambridge_reader_gives_t_equal_minus_r_c(tmp_path, file_name):
    poses = random_poses(4, seed=1)
    path = write_lines(tmp_path / file_name, cambridge_lines(poses))
    assert readers.detect_gt_format(path) == "cambridge"
    read = readers.read_gt(path)
    assert list(read) == [f"seq2/frame{i:05d}.png" for i in range(1, 5)]
    for (R, t), matrix in zip(poses, read.values(), strict=True):
        np.testing.assert_allclose(matrix[:3, :3], R, atol=1e-9)
        np.testing.assert_allclose(matrix[:3, 3], t, atol=1e-9)


def test_cambridge_bad_line_is_reported_with_its_line_number(tmp_path):
    lines = cambridge_lines(random_poses(2))
    lines[4] = lines[4] + " 7"
    with pytest.raises(InputFileError, match=r"dataset_test.txt:5: expected 8 fields 'name X Y Z W P Q R'"):
        readers.read_cambridge(write_lines(tmp_path / "dataset_test.txt", lines))


@pytest.mark.parametrize("text", [False, True])
def test_colmap_model_images_by_name(tmp_path, text):
    poses = random_poses(3, seed=2)
    reconstruction = pycolmap.Reconstruction()
    camera = pycolmap.Camera(model="PINHOLE", width=640, height=480, params=[500, 500, 320, 240])
    camera.camera_id = 1
    reconstruction.add_camera_with_trivial_rig(camera)
    for i, (R, t) in enumerate(poses):
        image = pycolmap.Image(name=f"seq-0{i}/frame-000000.color.png", camera_id=1, image_id=i + 1)
        reconstruction.add_image_with_trivial_frame(image, pycolmap.Rigid3d(pycolmap.Rotation3d(R), t))
    model = tmp_path / "model"
    model.mkdir()
    reconstruction.write_text(model) if text else reconstruction.write(model)
    assert readers.detect_gt_format(model) == "colmap"
    read = readers.read_gt(model)
    assert sorted(read) == [f"seq-0{i}/frame-000000.color.png" for i in range(3)]
    for i, (R, t) in enumerate(poses):
        matrix = read[f"seq-0{i}/frame-000000.color.png"]
        np.testing.assert_allclose(matrix[:3, :3], R, atol=1e-9)
        np.testing.assert_allclose(matrix[:3, 3], t, atol=1e-9)


def test_ground_truth_format_errors(tmp_path):
    with pytest.raises(InputFileError, match="without images.bin or images.txt"):
        readers.detect_gt_format(tmp_path)
    with pytest.raises(InputFileError, match="no such file or folder"):
        readers.detect_gt_format(tmp_path / "absent")
    unknown = write_lines(tmp_path / "poses.txt", ["a.png 1 0 0 0 1 2"])
    with pytest.raises(InputFileError, match="pass --gt-format"):
        readers.read_gt(unknown)
    with pytest.raises(InputFileError, match="unknown ground-truth format 'nvm'"):
        readers.read_gt(unknown, "nvm")
    with pytest.raises(InputFileError, match="not a COLMAP model folder"):
        readers.read_gt(tmp_path, "colmap")


def test_hloc_results_file_is_recognised_as_ground_truth(tmp_path):
    """Poses in hloc's results format (as ``gsff synth`` writes queries_gt.txt) are ground truth too."""
    path = tmp_path / "queries_gt.txt"
    path.write_text("query/0000.png 0 1 0 0 1 2 3\nquery/0001.png 1 0 0 0 0 0 0\n")
    assert readers.detect_gt_format(path) == "hloc"
    poses = readers.read_gt(path)
    # q = (0, 1, 0, 0) is a half turn about x: diag(1, -1, -1); t = (1, 2, 3).
    np.testing.assert_allclose(poses["query/0000.png"][:3, :3], np.diag([1.0, -1.0, -1.0]), atol=1e-12)
    np.testing.assert_allclose(poses["query/0000.png"][:3, 3], [1, 2, 3])
    np.testing.assert_allclose(poses["query/0001.png"], np.eye(4))
