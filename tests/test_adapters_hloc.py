"""hloc query lists and results against hand-written lines."""

import logging
import math

import numpy as np
import pycolmap
import pytest
from gsff_plugin.adapters import read_query_list, read_results, write_query_list, write_results

from gsff_plugin import logger
from gsff_plugin.errors import InputFileError, UnsupportedCameraError

# 120 degrees about (1, 1, 1): q = (1/2, 1/2, 1/2, 1/2) cycles the axes, x -> y -> z -> x.
CYCLE_Q = (0.5, 0.5, 0.5, 0.5)
CYCLE_R = np.array([[0.0, 0, 1], [1, 0, 0], [0, 1, 0]])
# 90 degrees about z: q = (cos 45, 0, 0, sin 45).
QUARTER_Q = (math.sqrt(0.5), 0.0, 0.0, math.sqrt(0.5))
QUARTER_R = np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])


def pose(rotation, translation) -> np.ndarray:
    matrix = np.eye(4)
    matrix[:3, :3], matrix[:3, 3] = rotation, translation
    return matrix


def test_read_results_hand_written(tmp_path):
    path = tmp_path / "results.txt"
    path.write_text(
        "# name qw qx qy qz tx ty tz\n"
        "seq-03/frame-000000.color.png 0.5 0.5 0.5 0.5 1 2 3\n"
        "\n"
        "seq2/frame00001.png 0.7071067811865476 0 0 0.7071067811865476 -0.5 0.25 10\n"
    )
    poses = read_results(path)
    assert list(poses) == ["seq-03/frame-000000.color.png", "seq2/frame00001.png"]
    assert np.allclose(poses["seq-03/frame-000000.color.png"], pose(CYCLE_R, [1, 2, 3]), atol=1e-15)
    assert np.allclose(poses["seq2/frame00001.png"], pose(QUARTER_R, [-0.5, 0.25, 10]), atol=1e-15)


def test_write_results_hand_checked(tmp_path):
    path = tmp_path / "out" / "results.txt"
    write_results(path, {"b.png": pose(QUARTER_R, [4, 5, 6]), "a.png": pose(CYCLE_R, [1, 2, 3])})
    lines = path.read_text().splitlines()
    assert [line.split()[0] for line in lines] == ["a.png", "b.png"]
    values = [list(map(float, line.split()[1:])) for line in lines]
    assert np.allclose(values[0], [*CYCLE_Q, 1, 2, 3], atol=1e-15)
    assert np.allclose(values[1], [*QUARTER_Q, 4, 5, 6], atol=1e-15)
    assert sorted(p.name for p in path.parent.iterdir()) == ["results.txt"]


def test_results_round_trip_random_poses(tmp_path):
    rng = np.random.default_rng(0)
    poses = {}
    for i in range(50):
        q = rng.normal(size=4)
        w, x, y, z = q / np.linalg.norm(q)
        rotation = np.array(
            [
                [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
            ]
        )
        poses[f"q{i:02d}.jpg"] = pose(rotation, rng.normal(size=3) * 100)
    write_results(tmp_path / "r.txt", poses)
    back = read_results(tmp_path / "r.txt")
    assert sorted(back) == sorted(poses)
    for name, matrix in poses.items():
        assert np.allclose(back[name], matrix, atol=1e-12)


def test_non_unit_quaternion_is_normalised_with_a_warning(tmp_path, caplog):
    path = tmp_path / "r.txt"
    path.write_text("a.png 0 0 0 2 0 0 0\nb.png 0.5 0.5 0.5 0.5 0 0 0\n")
    logger.addHandler(caplog.handler)
    try:
        with caplog.at_level(logging.WARNING, logger="gsff_plugin"):
            poses = read_results(path)
    finally:
        logger.removeHandler(caplog.handler)
    assert np.allclose(poses["a.png"][:3, :3], np.diag([-1.0, -1, 1]), atol=1e-15)  # 180 degrees about z
    assert len(caplog.records) == 1 and "1 quaternions are not unit" in caplog.records[0].getMessage()


@pytest.mark.parametrize(
    ("line", "message"),
    [
        ("a.png 1 0 0 0 1 2", r"r.txt:2: expected 8 fields 'name qw qx qy qz tx ty tz', got 7"),
        ("a.png 1 0 0 nan 1 2 3", r"r.txt:2: non-finite value"),
        ("a.png 1 0 0 x 1 2 3", r"r.txt:2: bad number"),
        ("a.png 0 0 0 0 1 2 3", r"r.txt: zero quaternion for image 'a.png'"),
        ("ok.png 1 0 0 0 0 0 0", r"r.txt:2: image 'ok.png' appears twice"),
    ],
)
def test_bad_results_lines(tmp_path, line, message):
    (tmp_path / "r.txt").write_text(f"ok.png 1 0 0 0 0 0 0\n{line}\n")
    with pytest.raises(InputFileError, match=message):
        read_results(tmp_path / "r.txt")


def test_read_query_list_hand_written(tmp_path):
    path = tmp_path / "queries_with_intrinsics.txt"
    path.write_text(
        "# Cambridge-style list\n"
        "seq2/frame00001.png SIMPLE_RADIAL 1920 1080 1673.5 960 540 -0.0125\n"
        "\n"
        "seq-01/frame-000000.color.png PINHOLE 640 480 525 526 320 240\n"
    )
    queries = read_query_list(path)
    assert [name for name, _ in queries] == ["seq2/frame00001.png", "seq-01/frame-000000.color.png"]
    radial, pinhole = queries[0][1], queries[1][1]
    assert (radial.model_name, radial.width, radial.height) == ("SIMPLE_RADIAL", 1920, 1080)
    assert radial.params.tolist() == [1673.5, 960.0, 540.0, -0.0125]
    assert np.array_equal(pinhole.calibration_matrix(), [[525, 0, 320], [0, 526, 240], [0, 0, 1]])


def test_query_list_round_trip(tmp_path):
    cameras = [
        (
            "a/1.jpg",
            pycolmap.Camera(
                model="OPENCV",
                width=1024,
                height=768,
                params=[800.1234567891, 801.5, 512.25, 384.75, 0.01, -0.002, 1e-4, 3e-5],
            ),
        ),
        ("b.jpg", pycolmap.Camera(model="SIMPLE_PINHOLE", width=640, height=480, params=[1 / 3, 320, 240])),
    ]
    write_query_list(tmp_path / "q.txt", cameras)
    back = read_query_list(tmp_path / "q.txt")
    for (name, camera), (name_back, camera_back) in zip(cameras, back, strict=True):
        assert name == name_back and camera.model_name == camera_back.model_name
        assert (camera.width, camera.height) == (camera_back.width, camera_back.height)
        assert camera.params.tolist() == camera_back.params.tolist()


def test_query_list_unknown_model_and_bad_params(tmp_path):
    path = tmp_path / "q.txt"
    path.write_text("ok.png PINHOLE 640 480 500 500 320 240\nbad.png SUPER_CAMERA 640 480 500 320 240\n")
    with pytest.raises(
        UnsupportedCameraError,
        match=r"q.txt:2: unknown camera model 'SUPER_CAMERA' in line "
        r"'bad.png SUPER_CAMERA 640 480 500 320 240'",
    ):
        read_query_list(path)
    path.write_text("bad.png SIMPLE_RADIAL 640 480 500 320 240\n")
    with pytest.raises(
        InputFileError, match=r"q.txt:1: camera model SIMPLE_RADIAL takes 4 parameters, got 3"
    ):
        read_query_list(path)
    path.write_text("bad.png PINHOLE 640\n")
    with pytest.raises(InputFileError, match=r"q.txt:1: expected 'name MODEL width height params...'"):
        read_query_list(path)
    path.write_text("bad.png PINHOLE 640 480.5 500 500 320 240\n")
    with pytest.raises(InputFileError, match=r"q.txt:1: bad number"):
        read_query_list(path)


def test_extra_numeric_columns_are_ignored_with_one_notice(tmp_path, caplog):
    """DSAC* appends two numbers to each pose, ACE its errors and inlier count: the pose is the first 8 fields."""
    (tmp_path / "r.txt").write_text(
        "a.png 0.5 0.5 0.5 0.5 1 2 3 0.266396 0.009945\n"  # DSAC*-like, 10 fields
        f"b.png {' '.join(map(str, QUARTER_Q))} -1 0 4 0.4 nan 1203\n"  # ACE-like, 11 fields (a nan error)
        "c.png 1 0 0 0 0 0 0\n"
    )
    logger.addHandler(caplog.handler)
    try:
        with caplog.at_level(logging.INFO, logger="gsff_plugin"):
            poses = read_results(tmp_path / "r.txt")
    finally:
        logger.removeHandler(caplog.handler)
    np.testing.assert_allclose(poses["a.png"], pose(CYCLE_R, [1, 2, 3]), atol=1e-15)
    np.testing.assert_allclose(poses["b.png"], pose(QUARTER_R, [-1, 0, 4]), atol=1e-15)
    np.testing.assert_array_equal(poses["c.png"], np.eye(4))
    notices = [record.getMessage() for record in caplog.records]
    assert len(notices) == 1 and "ignored up to 3 extra numeric column(s)" in notices[0]
    assert "on 2 line(s)" in notices[0]


def test_non_numeric_extra_column_is_an_error(tmp_path):
    (tmp_path / "r.txt").write_text("a.png 1 0 0 0 1 2 3\nb.png 1 0 0 0 1 2 3 0.5 converged\n")
    with pytest.raises(InputFileError, match=r"r.txt:2: bad number .*'converged'"):
        read_results(tmp_path / "r.txt")


def test_byte_order_mark_does_not_lose_the_first_pose(tmp_path):
    (tmp_path / "r.txt").write_bytes("a.png 1 0 0 0 1 2 3\nb.png 1 0 0 0 0 0 0\n".encode("utf-8-sig"))
    poses = read_results(tmp_path / "r.txt")
    assert list(poses) == ["a.png", "b.png"]
    np.testing.assert_array_equal(poses["a.png"][:3, 3], [1, 2, 3])
    (tmp_path / "c.txt").write_bytes("# comment after a BOM\nc.png 1 0 0 0 0 0 0\n".encode("utf-8-sig"))
    assert list(read_results(tmp_path / "c.txt")) == ["c.png"]


def test_binary_results_file_is_a_clear_error(tmp_path):
    (tmp_path / "r.bin").write_bytes(bytes(range(128, 256)) * 4)
    with pytest.raises(InputFileError, match=r"r.bin: not a text file"):
        read_results(tmp_path / "r.bin")


def test_query_list_byte_order_mark_is_ignored(tmp_path):
    path = tmp_path / "q.txt"
    path.write_bytes("a.png PINHOLE 640 480 500 501 320 240\nb.png SIMPLE_PINHOLE 64 48 50 32 24\n".encode("utf-8-sig"))
    queries = read_query_list(path)
    assert [name for name, _ in queries] == ["a.png", "b.png"]
    assert queries[0][1].params.tolist() == [500, 501, 320, 240]


@pytest.mark.parametrize("text", ["", "\n\n", "# only a comment\n", "\ufeff"])
def test_query_list_without_queries_names_the_file(tmp_path, text):
    path = tmp_path / "empty_queries.txt"
    path.write_text(text, encoding="utf-8")
    with pytest.raises(InputFileError, match=r"empty_queries.txt: no query in the file"):
        read_query_list(path)


@pytest.mark.parametrize("data", [
    b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR\x00\x00\x00\x10",  # a PNG given as --queries
    bytes(range(256)) * 4,  # not UTF-8
    b"a.png PINHOLE 640 480 500 500 320 240\n\x00\x00\x00\x00",  # UTF-8, but NUL bytes
])
def test_binary_query_list_is_a_clear_error(tmp_path, data):
    path = tmp_path / "image.png"
    path.write_bytes(data)
    with pytest.raises(InputFileError, match=r"image.png: not a (UTF-8 )?text file"):
        read_query_list(path)


@pytest.mark.parametrize("line, message", [
    ("a.png PINHOLE 640 480 -500 500 320 240", r"q.txt:1: PINHOLE focal length \[-500.0, 500.0\] must be > 0"),
    ("a.png SIMPLE_RADIAL 640 480 0 320 240 0.01", r"q.txt:1: SIMPLE_RADIAL focal length \[0.0\] must be > 0"),
])
def test_query_list_refuses_non_positive_focal_lengths(tmp_path, line, message):
    path = tmp_path / "q.txt"
    path.write_text(line + "\n")
    with pytest.raises(InputFileError, match=message):
        read_query_list(path)


def test_query_listed_twice_is_refused(tmp_path):
    path = tmp_path / "q.txt"
    path.write_text("a.png PINHOLE 64 48 50 50 32 24\nb.png PINHOLE 64 48 50 50 32 24\n"
                    "a.png PINHOLE 64 48 50 50 32 24\n")
    with pytest.raises(InputFileError, match=r"q.txt:3: query 'a.png' is listed again \(first on line 1\)"):
        read_query_list(path)
