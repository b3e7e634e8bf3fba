"""Dataset pipelines (pipelines: cambridge, sevenscenes, datasets) on tiny fake datasets in the original
layouts: the prepared COLMAP models and query lists against hand computations, the table and JSON against errors
put into fake localizer output, and (slow) the real build and localizer on a synthetic scene."""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import types
from pathlib import Path

import cv2
import numpy as np
import pycolmap
import pytest
from gsff_plugin.adapters.hloc_io import read_query_list
from gsff_plugin.eval import metrics, readers
from gsff_plugin.eval.report import format_duration, method_label
from shared_data import DATA

from gsff_plugin.cli import main
from gsff_plugin.cli.datasets import parse_override
from gsff_plugin.config import BuildConfig, LocalizerConfig, RunSettings
from gsff_plugin.errors import (
    InputFileError,
    InvalidConfigError,
    NameMismatchError,
    OutputPathError,
    UnsupportedCameraError,
)
from gsff_plugin.pipelines import datasets as pipeline_common
from gsff_plugin.pipelines.cambridge import pipeline as cambridge
from gsff_plugin.pipelines.sevenscenes import pipeline as sevenscenes

CPU = RunSettings(device="cpu")
STAIRS_SAMPLE = DATA / "real" / "7scenes_stairs_sample"
DSLAM_PGT = DATA / "pgt_7scenes" / "pgt" / "dslam" / "7scenes"


# ---------------------------------------------------------------------------------------------------- helpers


def png(path: Path, width: int, height: int, value: int = 128) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), np.full((height, width, 3), value, dtype=np.uint8))


def rotation(axis: str, degrees: float) -> np.ndarray:
    """Rotation about a coordinate axis, written out."""
    c, s = math.cos(math.radians(degrees)), math.sin(math.radians(degrees))
    return {
        "x": np.array([[1, 0, 0], [0, c, -s], [0, s, c]]),
        "y": np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]),
        "z": np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]),
    }[axis]


def quaternion(axis: str, degrees: float) -> list[float]:
    """w, x, y, z of the same rotation: (cos(a/2), sin(a/2) * axis)."""
    half = math.radians(degrees) / 2
    vector = {"x": [1, 0, 0], "y": [0, 1, 0], "z": [0, 0, 1]}[axis]
    return [math.cos(half), *(math.sin(half) * v for v in vector)]


def world_to_camera(rot: np.ndarray, centre) -> np.ndarray:
    pose = np.eye(4)
    pose[:3, :3] = rot
    pose[:3, 3] = -rot @ np.asarray(centre, dtype=np.float64)
    return pose


def add_image(rec: pycolmap.Reconstruction, image_id: int, name: str, camera_id: int, pose: np.ndarray,
              keypoints: int = 0) -> None:
    image = pycolmap.Image(name=name, camera_id=camera_id, image_id=image_id,
                           keypoints=np.full((keypoints, 2), 10.0))
    rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d(pose[:3, :4]))


def add_camera(rec: pycolmap.Reconstruction, camera_id: int, model: str, width: int, height: int, params) -> None:
    rec.add_camera_with_trivial_rig(
        pycolmap.Camera(model=model, width=width, height=height, params=list(params), camera_id=camera_id))


def add_point(rec: pycolmap.Reconstruction, xyz, observations) -> None:
    track = pycolmap.Track()
    for image_id, index in observations:
        track.add_element(image_id, index)
    rec.add_point3D(np.asarray(xyz, dtype=np.float64), track, np.array([10, 20, 30], dtype=np.uint8))


def write_text(path: Path, lines: list[str], newline: str = "\n") -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes("".join(line + newline for line in lines).encode())
    return path


def query_line(path: Path, name: str) -> list[str]:
    return next(line.split() for line in path.read_text().splitlines() if line.split()[0] == name)


# ------------------------------------------------------------------------------------- a fake Cambridge scene

CAMBRIDGE_TRAIN = {  # name: (SIMPLE_RADIAL f, cx, cy, k at 1024x576, rotation axis, degrees, camera centre)
    "seq1/frame00001.png": ((870.0, 512.0, 288.0, -0.012), "y", 10.0, (0.0, 0.0, -4.0)),
    "seq1/frame00002.png": ((880.0, 510.0, 290.0, 0.003), "y", -12.0, (1.0, 0.0, -4.0)),
}
CAMBRIDGE_TEST = {
    "seq3/frame00001.png": ((868.0, 512.0, 288.0, -0.0123), "z", 30.0, (1.0, 2.0, 3.0)),
    "seq3/frame00002.png": ((900.0, 511.2, 287.5, 0.02), "x", -20.0, (-0.5, 0.25, -3.5)),
}
SCALE_1024_TO_1920 = 1920 / 1024  # = 1080 / 576 = 1.875


def make_cambridge(root: Path, scene: str = "ShopFacade", size=(1920, 1080)) -> Path:
    """``root/<scene>/`` images + dataset_test.txt and hloc's ``CambridgeLandmarks_...1024px/<scene>/``."""
    scene_dir, gt_dir = root / scene, root / cambridge.HLOC_GT_DIR / scene
    for name in {**CAMBRIDGE_TRAIN, **CAMBRIDGE_TEST}:
        png(scene_dir / name, *size)
    train, full = pycolmap.Reconstruction(), pycolmap.Reconstruction()
    for image_id, (name, (params, axis, degrees, centre)) in enumerate(
        {**CAMBRIDGE_TRAIN, **CAMBRIDGE_TEST}.items(), start=1
    ):
        pose = world_to_camera(rotation(axis, degrees), centre)
        add_camera(full, image_id, "SIMPLE_RADIAL", 1024, 576, params)
        add_image(full, image_id, name, image_id, pose)
        if name in CAMBRIDGE_TRAIN:
            add_camera(train, image_id, "SIMPLE_RADIAL", 1024, 576, params)
            add_image(train, image_id, name, image_id, pose, keypoints=3)
    for index in range(3):
        add_point(train, (0.1 * index, 0.0, 0.0), [(1, index), (2, index)])
    (gt_dir / "model_train").mkdir(parents=True)
    train.write(str(gt_dir / "model_train"))
    (gt_dir / "empty_all").mkdir()
    full.write_text(str(gt_dir / "empty_all"))
    write_text(gt_dir / "list_query.txt", list(CAMBRIDGE_TEST))
    lines = ["Visual Landmark Dataset V1", "ImageFile, Camera Position [X Y Z W P Q R]", ""]
    for name, (_, axis, degrees, centre) in CAMBRIDGE_TEST.items():
        lines.append(" ".join([name, *map(repr, centre), *map(repr, quaternion(axis, degrees))]))
    write_text(scene_dir / "dataset_test.txt", lines)
    return scene_dir


def test_cambridge_query_list_rescales_the_1024px_cameras_to_the_image_size(tmp_path):
    make_cambridge(tmp_path)
    prepared = cambridge.prepare_scene(tmp_path, "ShopFacade", tmp_path / "out")
    # f, cx, cy times 1920/1024 = 1.875, k unchanged (hloc's params * [sx, sx, sy, 1])
    assert query_line(prepared.queries_path, "seq3/frame00001.png") == [
        "seq3/frame00001.png", "SIMPLE_RADIAL", "1920", "1080", "1627.5", "960.0", "540.0", "-0.0123"]
    queries = dict(read_query_list(prepared.queries_path))
    assert list(queries) == list(CAMBRIDGE_TEST)
    np.testing.assert_allclose(queries["seq3/frame00002.png"].params, [1687.5, 958.5, 539.0625, 0.02], rtol=1e-12)
    assert (queries["seq3/frame00002.png"].width, queries["seq3/frame00002.png"].height) == (1920, 1080)


def test_cambridge_training_model_keeps_poses_and_points_with_rescaled_cameras(tmp_path):
    make_cambridge(tmp_path)
    prepared = cambridge.prepare_scene(tmp_path, "ShopFacade", tmp_path / "out")
    rec = pycolmap.Reconstruction(str(prepared.model_dir))
    assert prepared.num_train == rec.num_images() == 2 and rec.num_points3D() == 3
    expected = {"seq1/frame00001.png": [1631.25, 960.0, 540.0, -0.012], "seq1/frame00002.png": [1650.0, 956.25,
                                                                                                 543.75, 0.003]}
    for image in rec.images.values():
        camera = rec.cameras[image.camera_id]
        assert (camera.model_name, camera.width, camera.height) == ("SIMPLE_RADIAL", 1920, 1080)
        np.testing.assert_allclose(camera.params, expected[image.name], rtol=1e-12)
        _, axis, degrees, centre = CAMBRIDGE_TRAIN[image.name]
        np.testing.assert_allclose(image.cam_from_world().matrix(), world_to_camera(rotation(axis, degrees),
                                                                                     centre)[:3], atol=1e-12)


@pytest.mark.parametrize("source", ["colmap", "dataset"])
def test_cambridge_ground_truth_is_t_minus_r_c(tmp_path, source):
    make_cambridge(tmp_path)
    prepared = cambridge.prepare_scene(tmp_path, "ShopFacade", tmp_path / "out", gt_source=source)
    assert list(prepared.gt) == list(CAMBRIDGE_TEST)
    pose = prepared.gt["seq3/frame00001.png"]  # 30 deg about z, centre (1, 2, 3)
    c, s = math.sqrt(3) / 2, 0.5
    np.testing.assert_allclose(pose[:3, :3], [[c, -s, 0], [s, c, 0], [0, 0, 1]], atol=1e-12)
    np.testing.assert_allclose(pose[:3, 3], [-(c * 1 - s * 2), -(s * 1 + c * 2), -3.0], atol=1e-12)
    assert {"colmap": "empty_all", "dataset": "dataset_test.txt"}[source] in prepared.sources["ground_truth"]


def test_cambridge_bad_inputs_name_the_file(tmp_path):
    make_cambridge(tmp_path)
    gt_dir = tmp_path / cambridge.HLOC_GT_DIR / "ShopFacade"
    write_text(gt_dir / "list_query.txt", [*CAMBRIDGE_TEST, "seq9/frame00001.png"])
    with pytest.raises(NameMismatchError, match="seq9/frame00001.png"):
        cambridge.prepare_scene(tmp_path, "ShopFacade", tmp_path / "out")
    write_text(gt_dir / "list_query.txt", list(CAMBRIDGE_TEST))
    png(tmp_path / "ShopFacade" / "seq3/frame00002.png", 1920, 1200)  # another aspect ratio
    with pytest.raises(UnsupportedCameraError, match="1920x1200"):
        cambridge.prepare_scene(tmp_path, "ShopFacade", tmp_path / "out")
    (tmp_path / "ShopFacade" / "seq3/frame00002.png").unlink()
    with pytest.raises(InputFileError, match="missing"):
        cambridge.prepare_scene(tmp_path, "ShopFacade", tmp_path / "out")
    with pytest.raises(InputFileError, match="--gt-dir"):
        cambridge.prepare_scene(tmp_path, "ShopFacade", tmp_path / "out", gt_dir=tmp_path / "nowhere")


# -------------------------------------------------------------------------------------- a fake 7Scenes scene

TRAIN_FRAMES = 4
TEST_FRAMES = 3
PGT_FOCAL = 526.22


def train_pose(index: int) -> np.ndarray:
    return world_to_camera(rotation("y", 15.0 * index) @ rotation("x", 5.0), (0.3 * index, -0.1, 1.5))


def query_pose(index: int) -> np.ndarray:
    return world_to_camera(rotation("z", 10.0 + 7.0 * index) @ rotation("y", -20.0), (0.2, 0.1 * index, 1.0))


def make_sevenscenes(root: Path, scene: str = "chess", size=(640, 480), test_frames: int = TEST_FRAMES) -> Path:
    """``root/<scene>/`` with seq-02 training and seq-01 test frames (CRLF split files, as the real ones), and
    ``root/pgt/<scene>_test.txt``. pose.txt holds the camera-to-world inverse (np.linalg.inv) of the pose."""
    scene_dir = root / scene
    write_text(scene_dir / "TrainSplit.txt", ["sequence2"], newline="\r\n")
    write_text(scene_dir / "TestSplit.txt", ["Sequence1"], newline="\r\n")
    for sequence, count, pose in (("seq-02", TRAIN_FRAMES, train_pose), ("seq-01", test_frames, query_pose)):
        for index in range(count):
            stem = scene_dir / sequence / f"frame-{index:06d}"
            png(Path(f"{stem}.color.png"), *size)
            np.savetxt(f"{stem}.pose.txt", np.linalg.inv(pose(index)), fmt="%.12e", delimiter="\t")
    lines = []
    for index in range(test_frames):
        pose = query_pose(index)
        rot = pycolmap.Rotation3d(pose[:3, :3]).quat  # x, y, z, w
        values = [rot[3], rot[0], rot[1], rot[2], *pose[:3, 3], PGT_FOCAL]
        lines.append(" ".join([f"seq-01/frame-{index:06d}.color.png", *map(repr, map(float, values))]))
    write_text(root / "pgt" / f"{scene}_test.txt", lines)
    return scene_dir


def test_split_files_map_sequence_n_to_seq_0n(tmp_path):
    path = write_text(tmp_path / "TestSplit.txt", ["sequence1", "", "sequence12", "SEQUENCE3"], newline="\r\n")
    assert sevenscenes.parse_split(path) == ["seq-01", "seq-12", "seq-03"]
    write_text(path, ["sequence1", "seq-02"])
    with pytest.raises(InputFileError, match=r"TestSplit.txt:2"):
        sevenscenes.parse_split(path)


def test_dslam_training_model_inverts_pose_txt_with_the_nominal_camera(tmp_path):
    make_sevenscenes(tmp_path)
    prepared = sevenscenes.prepare_scene(tmp_path, "chess", tmp_path / "out", tmp_path / "pgt", train_poses="auto")
    assert "D-SLAM" in prepared.sources["training_poses"]
    rec = pycolmap.Reconstruction(str(prepared.model_dir))
    images = {image.name: image for image in rec.images.values()}
    assert sorted(images) == [f"seq-02/frame-{i:06d}.color.png" for i in range(TRAIN_FRAMES)]
    for index in range(TRAIN_FRAMES):
        image = images[f"seq-02/frame-{index:06d}.color.png"]
        np.testing.assert_allclose(image.cam_from_world().matrix(), train_pose(index)[:3], atol=1e-9)
        camera = rec.cameras[image.camera_id]
        assert (camera.model_name, camera.width, camera.height) == ("SIMPLE_PINHOLE", 640, 480)
        np.testing.assert_allclose(camera.params, [525.0, 320.0, 240.0])


def test_pgt_query_list_and_ground_truth(tmp_path):
    make_sevenscenes(tmp_path)
    prepared = sevenscenes.prepare_scene(tmp_path, "chess", tmp_path / "out", tmp_path / "pgt")
    assert query_line(prepared.queries_path, "seq-01/frame-000000.color.png") == [
        "seq-01/frame-000000.color.png", "SIMPLE_PINHOLE", "640", "480", "526.22", "320.0", "240.0"]
    assert sorted(prepared.gt) == [f"seq-01/frame-{i:06d}.color.png" for i in range(TEST_FRAMES)]
    for index in range(TEST_FRAMES):
        np.testing.assert_allclose(prepared.gt[f"seq-01/frame-{index:06d}.color.png"], query_pose(index), atol=1e-12)


def test_half_size_images_halve_focal_and_centre(tmp_path):
    make_sevenscenes(tmp_path, size=(320, 240))
    prepared = sevenscenes.prepare_scene(tmp_path, "chess", tmp_path / "out", tmp_path / "pgt", train_poses="dslam",
                                         train_stride=2)
    assert query_line(prepared.queries_path, "seq-01/frame-000002.color.png")[1:] == [
        "SIMPLE_PINHOLE", "320", "240", "263.11", "160.0", "120.0"]
    rec = pycolmap.Reconstruction(str(prepared.model_dir))
    assert sorted(image.name for image in rec.images.values()) == [
        "seq-02/frame-000000.color.png", "seq-02/frame-000002.color.png"]
    (camera,) = rec.cameras.values()
    assert (camera.width, camera.height) == (320, 240)
    np.testing.assert_allclose(camera.params, [262.5, 160.0, 120.0])
    assert "stride 2" in prepared.sources["training_poses"]


def test_colmap_training_model_leaves_out_test_images(tmp_path):
    make_sevenscenes(tmp_path)
    model = pycolmap.Reconstruction()
    add_camera(model, 1, "PINHOLE", 640, 480, [520.0, 521.0, 320.0, 240.0])
    names = [f"seq-02/frame-{i:06d}.color.png" for i in range(TRAIN_FRAMES)] + ["seq-01/frame-000000.color.png"]
    for image_id, name in enumerate(names, start=1):
        add_image(model, image_id, name, 1, train_pose(image_id) if image_id <= TRAIN_FRAMES else query_pose(0),
                  keypoints=2)
    add_point(model, (0, 0, 1), [(1, 0), (2, 0), (5, 0)])  # keeps two training observations
    add_point(model, (0, 1, 1), [(3, 1), (5, 1)])  # one training observation left: dropped
    model_dir = tmp_path / "7scenes_sfm_triangulated" / "chess" / "triangulated"
    model_dir.mkdir(parents=True)
    model.write(str(model_dir))
    prepared = sevenscenes.prepare_scene(tmp_path, "chess", tmp_path / "out", tmp_path / "pgt")
    assert str(model_dir) in prepared.sources["training_poses"]
    rec = pycolmap.Reconstruction(str(prepared.model_dir))
    assert sorted(image.name for image in rec.images.values()) == names[:TRAIN_FRAMES]
    assert rec.num_points3D() == 1
    (point,) = rec.points3D.values()
    assert sorted(element.image_id for element in point.track.elements) == [1, 2]
    np.testing.assert_allclose(rec.cameras[1].params, [520.0, 521.0, 320.0, 240.0])


def test_pgt_naming_a_training_sequence_is_an_error(tmp_path):
    make_sevenscenes(tmp_path)
    path = tmp_path / "pgt" / "chess_test.txt"
    path.write_text(path.read_text().replace("seq-01/frame-000001", "seq-02/frame-000001"))
    with pytest.raises(NameMismatchError, match="training sequences"):
        sevenscenes.prepare_scene(tmp_path, "chess", tmp_path / "out", tmp_path / "pgt")


@pytest.mark.skipif(not (STAIRS_SAMPLE.is_dir() and DSLAM_PGT.is_dir()), reason="../shared/data 7Scenes files absent")
def test_real_pose_txt_inverted_matches_the_published_dslam_pgt():
    poses = sevenscenes.dslam_poses(STAIRS_SAMPLE, ["seq-01", "seq-04"])  # the stairs test sequences
    assert sorted(poses)[:2] == ["seq-01/frame-000000.color.jpg", "seq-01/frame-000001.color.jpg"]
    estimates = {name.replace(".jpg", ".png"): pose for name, pose in poses.items()}
    pgt = readers.read_pgt(DSLAM_PGT / "stairs_test.txt")
    errors = metrics.compute_errors({name: pgt[name] for name in estimates}, estimates)
    # the pGT repository's D-SLAM poses are these frames' pose.txt up to a constant 2.56 cm, 0.67 deg offset
    assert len(errors.names) == 6 and errors.t_err.max() < 0.03 and errors.r_err.max() < 1.0
    raw = {name: np.linalg.inv(pose) for name, pose in estimates.items()}  # camera-to-world taken as is
    assert metrics.compute_errors({name: pgt[name] for name in raw}, raw).r_err.min() > 10


# ------------------------------------------------------------------ the whole pipeline with a fake builder

MAP_POINTS = {"chess": 1000, "fire": 500, "ShopFacade": 200}
MAP_SECONDS = {"chess": 42.0, "fire": 18.0, "ShopFacade": 7.5}
DESCRIPTOR_DIM = 128


def fake_map(scene: str, with_tracks: bool = False):
    from gsff_plugin.gsff_map import GSFFMap, Observations
    from gsff_plugin.views import View

    count = MAP_POINTS[scene]
    descriptors = np.zeros((count, DESCRIPTOR_DIM), dtype=np.float32)
    descriptors[:, 0] = 1.0
    extra = {}
    if with_tracks:
        view = View(name="v.png", image_path=Path("v.png"), K=np.eye(3), cam_from_world=np.eye(4), width=8,
                    height=8)
        extra = {"views": [view], "observations": Observations(np.arange(count + 1), np.zeros(count),
                                                               np.full((count, 2), 0.5), np.ones(count))}
    return GSFFMap(xyz=np.zeros((count, 3)), descriptors=descriptors, extractor="aliked-n16", max_size=640,
                   stats={"timings": {"inputs": 1.0, "registration": MAP_SECONDS[scene] - 1.0},
                          "total_seconds": MAP_SECONDS[scene]}, **extra)


def perturbed(pose: np.ndarray, t_cm: float, r_deg: float) -> np.ndarray:
    """The pose with its centre moved by t_cm (direction (0.6, 0, 0.8)) and rotated by r_deg about x."""
    rot = rotation("x", r_deg) @ pose[:3, :3]
    centre = -pose[:3, :3].T @ pose[:3, 3] + np.array([0.6, 0.0, 0.8]) * t_cm / 100
    return world_to_camera(rot, centre)


class FakePipeline:
    """Stands in for the builder and the localizer of ``datasets`` and records their arguments.
    ``gt[scene][name]`` is a query's pose, ``offsets[scene][name]`` the error put into its estimate: (cm, deg), or
    None for a query not localized."""

    def __init__(self, gt: dict, offsets: dict, write_maps: bool = False):
        self.gt, self.offsets, self.write_maps = gt, offsets, write_maps
        self.builds, self.localizations = [], []

    def build(self, colmap_dir, images_dir, gaussians_path, out_dir, config, run):
        scene = Path(out_dir).parent.name
        self.builds.append(dict(scene=scene, colmap_dir=Path(colmap_dir), images_dir=Path(images_dir),
                                gaussians=Path(gaussians_path), config=config, run=run))
        gsff_map = fake_map(scene, with_tracks=self.write_maps)
        if self.write_maps:
            from gsff_plugin.adapters.map_io import write_map

            write_map(gsff_map, out_dir, overwrite=run.overwrite)
        return gsff_map

    def localize(self, map_dir, queries_path, images_dir, out_results_path, config, run):
        scene = Path(map_dir).parent.name
        names = [name for name, _ in read_query_list(queries_path)]
        self.localizations.append(dict(scene=scene, names=names, config=config, run=run))
        results = []
        for name in names:
            offset = self.offsets[scene][name]
            pose = None if offset is None else perturbed(self.gt[scene][name], *offset)
            results.append(types.SimpleNamespace(name=name, success=pose is not None, cam_from_world=pose))
        return results

    def install(self, monkeypatch) -> None:
        monkeypatch.setattr(pipeline_common, "build_map", self.build)
        monkeypatch.setattr(pipeline_common, "localize", self.localize)


def test_7scenes_cli_prints_and_writes_the_papers_table(tmp_path, monkeypatch, capsys):
    # chess: (2 cm, 1 deg), (6 cm, 3 deg), not localized -> medians 6 cm / 3 deg; fire: (1, 0.5), (3, 1.5) -> 2 / 1
    errors = {"chess": [(2.0, 1.0), (6.0, 3.0), None], "fire": [(1.0, 0.5), (3.0, 1.5)]}
    gt, offsets = {}, {}
    (tmp_path / "3dgs").mkdir()
    for scene, scene_errors in errors.items():
        make_sevenscenes(tmp_path, scene, test_frames=len(scene_errors))
        (tmp_path / "3dgs" / f"{scene}.ply").write_text("stand-in")
        gt[scene] = readers.read_pgt(tmp_path / "pgt" / f"{scene}_test.txt")
        offsets[scene] = {f"seq-01/frame-{i:06d}.color.png": error for i, error in enumerate(scene_errors)}
    fake = FakePipeline(gt, offsets)
    fake.install(monkeypatch)
    out = tmp_path / "outputs"
    code = main(["7scenes", "--dataset", str(tmp_path), "--pgt", str(tmp_path / "pgt"), "--gaussians",
                 str(tmp_path / "3dgs" / "{scene}.ply"), "--outputs", str(out), "--train-poses", "dslam",
                 "--set", "select.anchors=4096", "aggregate.tau=0.2", "--device", "cpu",
                 "--localizer-preset", "fast"])
    assert code == 0
    assert [build["scene"] for build in fake.builds] == ["chess", "fire"]
    chess = fake.builds[0]
    assert chess["colmap_dir"] == out / "chess" / "model_train" and chess["images_dir"] == tmp_path / "chess"
    assert chess["gaussians"] == tmp_path / "3dgs" / "chess.ply"
    assert chess["config"] == BuildConfig.preset("split", **{"select.anchors": 4096, "aggregate.tau": 0.2})
    assert chess["run"] == fake.localizations[0]["run"] == RunSettings(device="cpu")
    assert fake.localizations[0]["config"] == LocalizerConfig.preset("fast")

    # size: 24 bytes of xyz + 2 * 128 of descriptors per point, mean of 0.28 and 0.14 MB; time: mean total_seconds
    row = "| SplitGS-Loc | 30 s | 0.2 | 6.0/3.00 | 2.0/1.00 | 4.0/2.00 |"
    stdout = capsys.readouterr().out
    assert row in stdout and row in (out / "benchmark.md").read_text()
    report = json.loads((out / "benchmark.json").read_text())
    assert report["dataset"] == "7Scenes" and list(report["scenes"]) == ["chess", "fire"]
    chess_record = report["scenes"]["chess"]
    assert chess_record["num_queries"] == 3 and chess_record["num_localized"] == 2
    assert chess_record["median_t_cm"] == pytest.approx(6.0) and chess_record["median_r_deg"] == pytest.approx(3.0)
    assert chess_record["map_mb"] == pytest.approx(1000 * (24 + 256) / 1e6)
    assert chess_record["mapping_seconds"] == 42.0 and chess_record["num_train"] == TRAIN_FRAMES
    assert "D-SLAM" in chess_record["sources"]["training_poses"]
    assert chess_record["recall"]["5cm5deg"] == pytest.approx(1 / 3)
    average = report["average"]
    assert average["median_t_cm"] == pytest.approx(4.0) and average["median_r_deg"] == pytest.approx(2.0)
    assert average["recall"]["5cm5deg"] == pytest.approx((1 / 3 + 1) / 2)
    assert average["map_mb"] == pytest.approx(1500 * 280 / 2e6) and average["mapping_seconds"] == 30.0
    rows = (out / "benchmark_errors.csv").read_text().splitlines()
    assert len(rows) == 1 + 3 + 2 and sum(",missing," in line for line in rows) == 1


def test_cambridge_run_reuses_an_existing_map(tmp_path, monkeypatch):
    make_cambridge(tmp_path)
    gaussians = tmp_path / "shop.ply"
    gaussians.write_text("stand-in")
    gt = {name: world_to_camera(rotation(axis, degrees), centre) for name, (_, axis, degrees, centre)
          in CAMBRIDGE_TEST.items()}
    offsets = {"seq3/frame00001.png": (10.0, 0.2), "seq3/frame00002.png": (30.0, 0.4)}
    fake = FakePipeline({"ShopFacade": gt}, {"ShopFacade": offsets}, write_maps=True)
    fake.install(monkeypatch)
    first = cambridge.run(tmp_path, gaussians, tmp_path / "out", gt_source="dataset")
    assert len(fake.builds) == 1 and list(first["scenes"]) == ["ShopFacade"]
    record = first["scenes"]["ShopFacade"]
    assert record["median_t_cm"] == pytest.approx(20.0) and record["median_r_deg"] == pytest.approx(0.3)
    second = cambridge.run(tmp_path, gaussians, tmp_path / "out")
    assert len(fake.builds) == 1 and len(fake.localizations) == 2  # map reused, queries localized again
    again = second["scenes"]["ShopFacade"]
    assert again["mapping_seconds"] == 7.5 and again["map_mb"] == pytest.approx(record["map_mb"])
    assert again["median_t_cm"] == pytest.approx(20.0)
    cambridge.run(tmp_path, gaussians, tmp_path / "out", run=RunSettings(overwrite=True))
    assert len(fake.builds) == 2 and fake.builds[1]["run"].overwrite


def test_dataset_outputs_that_replace_inputs_or_cannot_be_written_are_refused_before_work(tmp_path, monkeypatch):
    """Checked before any scene is prepared or built: the outputs folder is no input folder (hloc's model_train
    would be replaced by the rescaled one) and holds none, and the dataset reports can be written."""
    make_cambridge(tmp_path)
    gaussians = tmp_path / "shop.ply"
    gaussians.write_text("stand-in")
    fake = FakePipeline({"ShopFacade": {}}, {"ShopFacade": {}})
    fake.install(monkeypatch)
    gt_dir = tmp_path / cambridge.HLOC_GT_DIR
    model_train = {path: path.read_bytes() for path in (gt_dir / "ShopFacade" / "model_train").iterdir()}
    with pytest.raises(OutputPathError, match=f"--outputs {gt_dir} is the hloc ground truth folder .--gt-dir. "):
        cambridge.run(tmp_path, gaussians, gt_dir)
    assert {path: path.read_bytes() for path in (gt_dir / "ShopFacade" / "model_train").iterdir()} == model_train
    with pytest.raises(OutputPathError, match=f"holds the scene folder ShopFacade .--dataset. {tmp_path}/ShopFacade"):
        cambridge.run(tmp_path, gaussians, tmp_path / "ShopFacade" / "..")
    with pytest.raises(OutputPathError, match="lies inside the scene folder ShopFacade"):
        cambridge.run(tmp_path, gaussians, tmp_path / "ShopFacade" / "outputs")
    (tmp_path / "out" / "benchmark.json").mkdir(parents=True)
    with pytest.raises(InvalidConfigError, match=r"benchmark.json: is a folder"):
        cambridge.run(tmp_path, gaussians, tmp_path / "out")
    assert sorted(path.name for path in (tmp_path / "out").iterdir()) == ["benchmark.json"]  # nothing prepared
    make_sevenscenes(tmp_path)
    (tmp_path / "file").write_text("a regular file")
    with pytest.raises(InvalidConfigError, match="file is a file, not a folder"):
        sevenscenes.run(tmp_path, tmp_path / "pgt", gaussians, tmp_path / "file" / "outputs", train_poses="dslam")
    assert fake.builds == [] and fake.localizations == []


def test_one_gaussians_path_for_several_scenes_is_refused(tmp_path):
    with pytest.raises(InputFileError, match="{scene}"):
        pipeline_common.scene_gaussians(tmp_path / "one.ply", "chess", num_scenes=2)
    (tmp_path / "chess.ply").write_text("x")
    assert pipeline_common.scene_gaussians(str(tmp_path / "{scene}.ply"), "chess", 2) == tmp_path / "chess.ply"
    with pytest.raises(InputFileError, match="fire.ply"):
        pipeline_common.scene_gaussians(str(tmp_path / "{scene}.ply"), "fire", 2)


def test_method_labels_durations_and_settings_on_the_command_line():
    assert method_label(BuildConfig.preset("split", select={"anchors": 4096})) == "SplitGS-Loc"
    assert method_label(BuildConfig.preset("plug-fast")) == "PlugGS-Loc (aliked-t16)"
    assert [format_duration(s) for s in (42.4, 390.0, 54000.0)] == ["42 s", "6.5 min", "15.0 h"]
    assert parse_override("register.extractor=aliked-t16") == ("register.extractor", "aliked-t16")
    assert parse_override("split.beta=1.2") == ("split.beta", 1.2)
    with pytest.raises(argparse.ArgumentTypeError, match="KEY=VALUE"):
        parse_override("anchors")
    with pytest.raises(InvalidConfigError, match=r"BuildConfig has no setting 'anchor'; known settings: method, "):
        main(["--debug", "cambridge", "--dataset", "d", "--gaussians", "g", "--outputs", "o", "--set", "anchor=4"])


# ------------------------------------------------- end to end: the real build and localizer, a synthetic scene

SYNTHETIC_QUERIES = 6
SYNTHETIC_FOCAL = 262.5
"""f at 320x240 = 525 at 640x480: the nominal 7Scenes camera, so the D-SLAM intrinsics are exact."""


def write_rgb(path: Path, image) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    rgb = (image.clamp(0, 1) * 255).round().byte().permute(1, 2, 0).numpy()
    assert cv2.imwrite(str(path), np.ascontiguousarray(rgb[..., ::-1]))


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory):
    """A tiny synthetic room (exact poses) and its 3DGS, written once for both datasets' layouts."""
    from gsff_plugin.adapters.ply import write_ply

    from gsff_plugin.synthetic import get_preset, make_scene

    hfov = 2 * math.degrees(math.atan(160 / SYNTHETIC_FOCAL))
    scene = make_scene(dataclasses.replace(get_preset("tiny"), hfov_deg=hfov, num_query=SYNTHETIC_QUERIES), seed=0)
    assert scene.train_views[0].K[0, 0] == pytest.approx(SYNTHETIC_FOCAL)
    root = tmp_path_factory.mktemp("synthetic")
    for name in ("chess", "ShopFacade"):
        write_ply(root / "3dgs" / f"{name}.ply", scene.gaussians)
    return scene, root


def synthetic_as_7scenes(scene, root: Path) -> None:
    scene_dir = root / "chess"
    write_text(scene_dir / "TrainSplit.txt", ["sequence2"], newline="\r\n")
    write_text(scene_dir / "TestSplit.txt", ["sequence1"], newline="\r\n")
    for sequence, views, images in (("seq-02", scene.train_views, scene.train_images),
                                    ("seq-01", scene.query_views, scene.query_images)):
        for index, (view, image) in enumerate(zip(views, images, strict=True)):
            stem = scene_dir / sequence / f"frame-{index:06d}"
            write_rgb(Path(f"{stem}.color.png"), image)
            np.savetxt(f"{stem}.pose.txt", np.linalg.inv(view.cam_from_world), fmt="%.10e")
    lines = []
    for index, view in enumerate(scene.query_views):
        quat = pycolmap.Rotation3d(view.cam_from_world[:3, :3]).quat
        values = [quat[3], *quat[:3], *view.cam_from_world[:3, 3], 2 * SYNTHETIC_FOCAL]
        lines.append(" ".join([f"seq-01/frame-{index:06d}.color.png", *map(repr, map(float, values))]))
    write_text(root / "pgt" / "chess_test.txt", lines)


def synthetic_as_cambridge(scene, root: Path, name: str = "ShopFacade", train_views: list[int] | None = None) -> None:
    """``scene`` as the Cambridge scene ``name``, with the training views ``train_views`` (default all)."""
    scene_dir, gt_dir = root / name, root / cambridge.HLOC_GT_DIR / name
    view = scene.train_views[0]
    scale = 1024 / view.width  # hloc's models are at 1024 px
    params = [view.K[0, 0] * scale, view.K[0, 2] * scale, view.K[1, 2] * scale, 0.0]
    train, full = pycolmap.Reconstruction(), pycolmap.Reconstruction()
    for rec in (train, full):
        add_camera(rec, 1, "SIMPLE_RADIAL", 1024, round(view.height * scale), params)
    queries = []
    kept = range(len(scene.train_views)) if train_views is None else train_views
    training = [scene.train_views[i] for i in kept], [scene.train_images[i] for i in kept]
    for sequence, views, images in (("seq1", *training), ("seq2", scene.query_views, scene.query_images)):
        for index, (view, image) in enumerate(zip(views, images, strict=True)):
            name = f"{sequence}/frame{index + 1:05d}.png"
            write_rgb(scene_dir / name, image)
            image_id = full.num_images() + 1
            add_image(full, image_id, name, 1, view.cam_from_world)
            if sequence == "seq1":
                add_image(train, image_id, name, 1, view.cam_from_world)
            else:
                queries.append(name)
    for xyz, rgb in zip(scene.points_xyz, scene.points_rgb, strict=True):
        train.add_point3D(xyz, pycolmap.Track(), rgb)
    (gt_dir / "model_train").mkdir(parents=True)
    train.write(str(gt_dir / "model_train"))
    (gt_dir / "empty_all").mkdir()
    full.write_text(str(gt_dir / "empty_all"))
    write_text(gt_dir / "list_query.txt", queries)


@pytest.mark.slow
def test_end_to_end_with_the_real_builder_on_both_layouts(synthetic):
    """Cambridge builds the map with the real builder; 7Scenes reuses a copy of it (its map folder exists), so
    both localize the same queries with their own query lists and ground truth."""
    import shutil

    scene, root = synthetic
    synthetic_as_cambridge(scene, root)
    synthetic_as_7scenes(scene, root)
    gaussians = root / "3dgs" / "{scene}.ply"
    camb = cambridge.run(root, gaussians, root / "outc", scenes=["ShopFacade"], run=CPU)["scenes"]["ShopFacade"]
    shutil.copytree(root / "outc" / "ShopFacade" / "map", root / "out7" / "chess" / "map")
    seven = sevenscenes.run(root, root / "pgt", gaussians, root / "out7", scenes=["chess"], train_poses="dslam",
                            run=CPU)["scenes"]["chess"]
    for record in (camb, seven):
        assert record["num_queries"] == SYNTHETIC_QUERIES and record["num_train"] == len(scene.train_views)
        assert record["num_localized"] >= SYNTHETIC_QUERIES - 1
        assert record["median_t_cm"] < 10.0 and record["median_r_deg"] < 2.0  # about 5 cm / 1 deg in a 2.4 m room
    built = json.loads((root / "outc" / "ShopFacade" / "map" / "build.json").read_text())
    assert camb["num_points"] == built["counts"]["points"] and camb["map_mb"] == pytest.approx(built["map_size_mb"])
    assert seven["mapping_seconds"] == camb["mapping_seconds"] == built["stats"]["total_seconds"] > 0
    # the same cameras written in two layouts: the same poses (SIMPLE_RADIAL k=0 at 1024 px vs the pGT focal)
    assert seven["median_t_cm"] == pytest.approx(camb["median_t_cm"], abs=0.01)
    assert seven["median_r_deg"] == pytest.approx(camb["median_r_deg"], abs=0.001)


@pytest.mark.slow
def test_cambridge_scenes_on_two_ray_workers_equal_the_single_process_run(local_ray, small_scene, tmp_path):
    """``cambridge.run(workers=2)``: two scenes (the small room with 6 and with 5 training views) as Ray tasks give
    the single-process run's files, maps, poses and records, each under its own scene."""
    from gsff_plugin.adapters import read_results
    from gsff_plugin.adapters.map_io import read_map
    from gsff_plugin.adapters.ply import write_ply

    for name, train_views in (("OldHospital", range(6)), ("ShopFacade", range(5))):
        synthetic_as_cambridge(small_scene, tmp_path, name, list(train_views))
        write_ply(tmp_path / "3dgs" / f"{name}.ply", small_scene.gaussians)
    reports = {}
    for label, workers in (("single", None), ("ray", 2)):
        # the gate is off: the 160x120 queries have too few inliers to pass it
        reports[label] = cambridge.run(tmp_path, tmp_path / "3dgs" / "{scene}.ply", tmp_path / label,
                                       localizer=LocalizerConfig(confidence_gate=False),
                                       run=RunSettings(device="cpu", workers=workers))
    single, ray = (tmp_path / label for label in ("single", "ray"))
    files = [sorted(path.relative_to(out) for path in out.rglob("*")) for out in (single, ray)]
    assert files[1] == files[0] and Path("ShopFacade/map/descriptors.h5") in files[0]
    assert list(reports["ray"]["scenes"]) == list(reports["single"]["scenes"]) == ["OldHospital", "ShopFacade"]
    timing = {"mapping_seconds", "timings", "paths"}
    records = {label: {scene: {k: v for k, v in record.items() if k not in timing}
                       for scene, record in report["scenes"].items()} for label, report in reports.items()}
    assert records["ray"] == records["single"]
    assert records["single"]["OldHospital"]["num_train"] == 6 and records["single"]["ShopFacade"]["num_train"] == 5
    localized = 0
    for scene in ("OldHospital", "ShopFacade"):
        maps = [read_map(out / scene / "map") for out in (single, ray)]
        np.testing.assert_array_equal(maps[1].xyz, maps[0].xyz)
        np.testing.assert_allclose(maps[1].descriptors, maps[0].descriptors, rtol=0, atol=1e-3)  # stored float16
        poses = [read_results(out / scene / "results.txt") for out in (single, ray)]
        assert sorted(poses[1]) == sorted(poses[0])
        for name, pose in poses[0].items():
            np.testing.assert_allclose(poses[1][name], pose, rtol=0, atol=1e-6)
        localized += len(poses[0])
        stats = [[json.loads(line) for line in (out / scene / "results_stats.jsonl").read_text().splitlines()]
                 for out in (single, ray)]
        assert [(s["name"], s["success"], s.get("num_inliers")) for s in stats[1]] == [
            (s["name"], s["success"], s.get("num_inliers")) for s in stats[0]]
    assert localized >= 2
