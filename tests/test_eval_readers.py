"""Readers of results and ground truth: formats, conventions and bad input (gsff_plugin.eval.readers)."""

from pathlib import Path

import cv2
import numpy as np
import pycolmap
import pytest
from gsff_plugin.eval import readers

from gsff_plugin import logger
from gsff_plugin.errors import InputFileError, NameMismatchError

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
        ("b.png 1 0 0 0 1 2 3 0.5 x", "bad number"),
        ("b.png 1 0 0 0 nan 2 3", "non-finite"),
    ],
)
def test_bad_results_lines_name_file_and_line(tmp_path, line, message):
    path = write_lines(tmp_path / "results.txt", ["a.png 1 0 0 0 1 2 3", "", line])
    with pytest.raises(InputFileError, match=message) as error:
        readers.read_results(path)
    assert f"{path}:3" in str(error.value)


@pytest.mark.parametrize("text", ["", "\n\n", "# only a comment\n"])
def test_empty_results_file_means_nothing_localized(tmp_path, text, gsff_log):
    """A run where nothing localized writes an empty results file: no poses, with a warning (scored as 0 %)."""
    path = tmp_path / "results.txt"
    path.write_text(text)
    assert readers.read_results(path) == {}
    assert "holds no pose lines" in gsff_log.text and "every query counts as not localized" in gsff_log.text
    with pytest.raises(InputFileError, match="the ground-truth file holds no pose lines"):
        readers.read_gt(path, "hloc")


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


def test_byte_order_mark_at_the_start_of_ground_truth_is_ignored(tmp_path):
    (R0, t0), (R1, t1) = random_poses(2, seed=4)
    path = tmp_path / "scene_test.txt"
    path.write_bytes(("\n".join([pgt_line("a.png", R0, t0), pgt_line("b.png", R1, t1)]) + "\n").encode("utf-8-sig"))
    assert readers.detect_gt_format(path) == "pgt"
    read = readers.read_gt(path)
    assert list(read) == ["a.png", "b.png"]
    np.testing.assert_allclose(read["a.png"][:3, 3], t0, atol=1e-12)
    cambridge = tmp_path / "dataset_test.txt"
    cambridge.write_bytes(("\n".join(cambridge_lines([(R0, t0), (R1, t1)])) + "\n").encode("utf-8-sig"))
    assert list(readers.read_gt(cambridge)) == ["seq2/frame00001.png", "seq2/frame00002.png"]


def test_query_names_from_an_hloc_query_list_or_a_list_of_names(tmp_path):
    hloc_list = tmp_path / "queries_with_intrinsics.txt"
    hloc_list.write_bytes(
        "# hloc\nseq1/a.png SIMPLE_RADIAL 1024 576 870 512 288 0.01\n\nseq2/b.png PINHOLE 640 480 500 500 320 240\n"
        .encode("utf-8-sig")
    )
    assert readers.read_query_names(hloc_list) == ["seq1/a.png", "seq2/b.png"]
    plain = write_lines(tmp_path / "list_query.txt", ["seq2/b.png", "seq1/a.png"])
    assert readers.read_query_names(plain) == ["seq2/b.png", "seq1/a.png"]
    with pytest.raises(InputFileError, match=r"twice.txt:3: query 'a.png' is already listed on line 1"):
        readers.read_query_names(write_lines(tmp_path / "twice.txt", ["a.png", "b.png", "a.png"]))
    with pytest.raises(InputFileError, match="names no image"):
        readers.read_query_names(write_lines(tmp_path / "none.txt", ["# nothing", ""]))
    with pytest.raises(InputFileError, match="no such file"):
        readers.read_query_names(tmp_path / "absent.txt")
    binary = tmp_path / "binary.txt"
    binary.write_bytes(bytes(range(128, 256)))
    with pytest.raises(InputFileError, match="not a text file"):
        readers.read_query_names(binary)


def test_result_names_that_end_one_ground_truth_name_are_matched_to_it(tmp_path, gsff_log):
    """hloc's localize_sfm writes ``name.split('/')[-1]`` (or the last two parts with prepend_camera_name)."""
    pose_a, pose_b, pose_c = (np.diag([1.0, 1, 1, 1]) + i for i in range(3))
    gt_names = ["KingsCollege/seq1/frame00001.png", "KingsCollege/seq2/frame00002.png", "KingsCollege/seq2/x.png"]
    estimates = {"frame00001.png": pose_a, "seq2/frame00002.png": pose_b, "KingsCollege/seq2/x.png": pose_c,
                 "other.png": pose_a}  # fmt: skip
    matched = readers.match_suffix_names(estimates, gt_names, "results.txt")
    assert list(matched) == [*gt_names[:3], "other.png"]
    assert matched[gt_names[0]] is pose_a and matched[gt_names[1]] is pose_b and matched[gt_names[2]] is pose_c
    assert "matched 2 result name(s)" in gsff_log.text and "'frame00001.png' -> " in gsff_log.text
    assert readers.match_suffix_names({"x.png": pose_a}, ["x.png"], "r.txt") == {"x.png": pose_a}


def test_a_result_name_ending_several_ground_truth_names_is_an_error(tmp_path):
    gt_names = ["seq-01/frame-000000.color.png", "seq-02/frame-000000.color.png", "seq-02/frame-000001.color.png"]
    message = r"results.txt: result 'frame-000000.color.png' is the end of 2 ground-truth names \('seq-01/.*prepend"
    with pytest.raises(NameMismatchError, match=message):
        readers.match_suffix_names({"frame-000001.color.png": np.eye(4), "frame-000000.color.png": np.eye(4)},
                                   gt_names, "results.txt")  # fmt: skip
    with pytest.raises(NameMismatchError, match="both 'frame-000001.color.png' and 'seq-02/frame-000001.color.png'"):
        readers.match_suffix_names({"seq-02/frame-000001.color.png": np.eye(4), "frame-000001.color.png": np.eye(4)},
                                   gt_names, "results.txt")  # fmt: skip


def oracle_rotation(q: list[float]) -> np.ndarray:
    """Rotation of a w, x, y, z quaternion (normalised first), from the closed form."""
    w, x, y, z = np.asarray(q) / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])  # fmt: skip


def oracle_poses(path: Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """``{name: (R, t)}`` from the first 8 fields of each line, as the pGT reference evaluator reads them."""
    poses = {}
    for line in path.read_text().splitlines():
        fields = line.split()
        if fields:
            poses[fields[0]] = oracle_rotation([float(v) for v in fields[1:5]]), np.array(fields[5:8], dtype=float)
    return poses


def oracle_recalls(gt_path: Path, estimates_path: Path, thresholds: tuple[int, ...]) -> list[float]:
    """The pGT evaluator's score per test image, max(rotation error deg, translation error cm) with the rotation
    error the norm of Rodrigues(R_est R_gt^T) and the translation error the distance of the camera centres
    (inf when the image has no estimate); recall = fraction of test images below each threshold."""
    gt, estimates = oracle_poses(gt_path), oracle_poses(estimates_path)
    scores = []
    for name, (r_gt, t_gt) in gt.items():
        if name not in estimates:
            scores.append(np.inf)
            continue
        r_est, t_est = estimates[name]
        r_deg = np.degrees(np.linalg.norm(cv2.Rodrigues(r_est @ r_gt.T)[0]))
        t_cm = 100 * np.linalg.norm(r_gt.T @ t_gt - r_est.T @ t_est)
        scores.append(max(r_deg, t_cm))
    return [sum(score < threshold for score in scores) / len(scores) for threshold in thresholds]


@needs_pgt
def test_recalls_of_every_published_estimate_equal_the_pgt_evaluators():
    """All 42 estimate files (HLoc, Active Search, DSAC* with its 10 columns; SfM and D-SLAM pGT; 7 scenes),
    recall below 1, 2 and 5 (cm and deg): 126 values, each equal to the independent oracle's."""
    from gsff_plugin.eval import metrics

    thresholds = (1, 2, 5)
    files = sorted((PGT / "estimates").glob("*/7scenes/*.txt"))
    assert len(files) == 42
    compared = 0
    for estimates_path in files:
        pgt_kind, scene = estimates_path.parts[-3], estimates_path.name.split("_")[0]
        gt_path = PGT / "pgt" / pgt_kind / "7scenes" / f"{scene}_test.txt"
        errors = metrics.compute_errors(readers.read_gt(gt_path), readers.read_results(estimates_path))
        got = metrics.recall(errors, [metrics.Threshold(t / 100, t) for t in thresholds])
        assert list(got.values()) == oracle_recalls(gt_path, estimates_path, thresholds), estimates_path
        compared += len(got)
    assert compared == 126
