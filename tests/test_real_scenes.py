"""Real-image scenes (``gsff_plugin.adapters.real_scenes``): Inria cameras.json poses, cameras.bin read on its
own, hold-out, the prepared folders (lund_door, snowmiku_colmap), and points triangulated on distorted snowmiku
photos against the original SfM points."""

import numpy as np
import pycolmap
import pytest
import torch
from gsff_plugin.adapters import load_gaussians, load_views, read_reconstruction
from gsff_plugin.adapters.colmap import read_cameras
from gsff_plugin.adapters.real_scenes import (
    drop_isolated_points,
    held_out,
    poses_from_inria_cameras,
    prepare_lund_door,
    prepare_snowmiku_colmap,
    read_scene,
    snowmiku_camera,
    write_model,
)
from shared_data import LUND, SNOWMIKU, SNOWMIKU_COLMAP, needs_lund, needs_snowmiku

from gsff_plugin.errors import InputFileError, NameMismatchError


def model_poses(model_dir):
    poses = {}
    for image in read_reconstruction(model_dir).images.values():
        pose = np.eye(4)
        pose[:3] = image.cam_from_world().matrix()
        poses[image.name] = pose
    return poses


@needs_snowmiku
def test_inria_cameras_json_matches_the_colmap_model():
    converted = poses_from_inria_cameras(SNOWMIKU / "cameras.json")
    reference = model_poses(SNOWMIKU_COLMAP / "sparse")
    assert sorted(converted) == sorted(reference) and len(converted) == 97
    for name, pose in reference.items():
        np.testing.assert_allclose(converted[name], pose, atol=1e-6)
        assert abs(np.linalg.det(converted[name][:3, :3]) - 1) < 1e-9


@needs_snowmiku
def test_snowmiku_camera_is_the_undistorted_models_focal_with_its_distortion():
    (original,) = read_cameras(SNOWMIKU / "distorted_sparse_0" / "cameras.bin").values()
    assert (original.model_name, original.width, original.height) == ("SIMPLE_RADIAL", 4032, 3024)
    np.testing.assert_allclose(original.params, [3276.92, 2016, 1512, 0.03212], atol=5e-3)
    camera = snowmiku_camera(SNOWMIKU)
    pinhole = read_reconstruction(SNOWMIKU_COLMAP / "sparse").cameras[1]
    assert (camera.width, camera.height) == (pinhole.width, pinhole.height) == (640, 480)
    np.testing.assert_allclose(camera.params[:3], pinhole.params[[0, 2, 3]], rtol=1e-12)
    assert camera.params[3] == original.params[3]


def test_cameras_bin_truncated_is_an_input_error(tmp_path):
    (tmp_path / "cameras.bin").write_bytes(b"\x01\x00\x00\x00\x00\x00\x00\x00\x01\x00")
    with pytest.raises(InputFileError, match="cameras.bin"):
        read_cameras(tmp_path / "cameras.bin")


def test_cameras_read_on_their_own_keep_model_and_params(tmp_path):
    """A cameras.bin / cameras.txt without images beside it, written by pycolmap, reads back exactly."""
    written = pycolmap.Reconstruction()
    camera = pycolmap.Camera(model="SIMPLE_RADIAL", width=4032, height=3024, params=[3276.9, 2016, 1512, 0.032],
                             camera_id=7)
    written.add_camera_with_trivial_rig(camera)
    for kind in ("bin", "txt"):
        folder = tmp_path / kind
        folder.mkdir()
        if kind == "bin":
            written.write_binary(str(folder))
        else:
            written.write_text(str(folder))
        for other in folder.iterdir():
            if other.name != f"cameras.{kind}":
                other.unlink()
        ((camera_id, read),) = read_cameras(folder / f"cameras.{kind}").items()
        assert (camera_id, read.model_name, read.width, read.height) == (7, "SIMPLE_RADIAL", 4032, 3024)
        np.testing.assert_array_equal(read.params, [3276.9, 2016, 1512, 0.032])
    with pytest.raises(InputFileError, match="cameras.bin or cameras.txt"):
        read_cameras(tmp_path / "bin" / "images.bin")


def test_write_model_keeps_the_camera_and_sorts_the_images(tmp_path):
    """One distorted camera for every image, images by sorted name from id 1 at their poses, points without
    tracks: read back through pycolmap as written."""
    camera = pycolmap.Camera(model="SIMPLE_RADIAL", width=640, height=480, params=[520.0, 320, 240, 0.03])
    rng = np.random.default_rng(0)
    poses = {}
    for name in ("c.jpg", "a.jpg", "b.jpg"):
        pose = np.eye(4)
        rotation = np.linalg.qr(rng.standard_normal((3, 3)))[0]
        pose[:3, :3] = rotation * np.sign(np.linalg.det(rotation))  # a proper rotation (det +1)
        pose[:3, 3] = rng.uniform(-1, 1, 3)
        poses[name] = pose
    xyz, rgb = rng.uniform(-1, 1, (5, 3)), rng.integers(0, 255, (5, 3), dtype=np.uint8)
    write_model(tmp_path / "model", camera, poses, xyz, rgb)
    model = read_reconstruction(tmp_path / "model")
    ((camera_id, read),) = model.cameras.items()
    assert (camera_id, read.model_name, read.width, read.height) == (1, "SIMPLE_RADIAL", 640, 480)
    np.testing.assert_array_equal(read.params, camera.params)
    assert {image.image_id: image.name for image in model.images.values()} == {1: "a.jpg", 2: "b.jpg", 3: "c.jpg"}
    for name, pose in model_poses(tmp_path / "model").items():
        np.testing.assert_allclose(pose, poses[name], atol=1e-12)
    points = [point for _, point in sorted(model.points3D.items())]
    np.testing.assert_allclose([p.xyz for p in points], xyz, atol=1e-12)
    np.testing.assert_array_equal([p.color for p in points], rgb)


def test_drop_isolated_points_grid_with_outliers():
    grid = np.stack(np.meshgrid(*[np.arange(10.0)] * 3), axis=-1).reshape(-1, 3)
    outliers = np.array([[30.0, 0, 0], [0, 45, 0], [-20, -20, -20], [-22, -20, -20]])  # a far pair too
    keep = drop_isolated_points(np.concatenate([grid, outliers]))
    assert keep[:1000].all() and not keep[1000:].any()


def test_held_out_every_eighth_by_sorted_name():
    names = [f"{i:03d}.jpg" for i in range(97)][::-1]
    train, queries = held_out(names)
    assert queries == [f"{i:03d}.jpg" for i in range(0, 97, 8)] and len(queries) == 13
    assert len(train) == 84 and not set(train) & set(queries)


def parse_text_model(folder):
    """Hand parser of COLMAP text images.txt / points3D.txt: {name: id}, [(xyz, [image ids])]."""
    lines = [line for line in (folder / "images.txt").read_text().splitlines() if not line.startswith("#")]
    ids = {fields[9]: int(fields[0]) for fields in (line.split() for line in lines[::2])}
    points = []
    for line in (folder / "points3D.txt").read_text().splitlines():
        if line.startswith("#") or not line.strip():
            continue
        fields = line.split()
        points.append((np.array(fields[1:4], dtype=float), [int(v) for v in fields[8::2]]))
    return ids, points


@needs_lund
def test_lund_door_fold(tmp_path):
    scene = prepare_lund_door(tmp_path / "fold", 3, LUND)
    ids, points = parse_text_model(LUND / "colmap_ground_truth")
    names = sorted(ids)
    query = names[3]
    gt = model_poses(LUND / "colmap_ground_truth")
    train = model_poses(scene.colmap_dir)
    assert sorted(train) == [n for n in names if n != query]
    for name, pose in train.items():
        np.testing.assert_allclose(pose, gt[name], atol=1e-6)
    (name, camera), = scene.query_list()
    assert name == query and camera.model_name == "SIMPLE_RADIAL" and (camera.width, camera.height) == (1296, 1936)
    np.testing.assert_allclose(scene.gt_poses()[query], gt[query], atol=1e-6)  # text quaternions: 1e-7 off unit
    kept = np.array([xyz for xyz, seen in points if sum(i != ids[query] for i in seen) >= 2])
    gaussians = load_gaussians(scene.gaussians)
    assert len(kept) < len(points) and 0.95 * len(kept) < len(gaussians) < len(kept)  # isolated points dropped
    nearest = torch.cdist(gaussians.means.double(), torch.from_numpy(kept)).min(dim=1).values
    assert float(nearest.max()) < 1e-5
    views = load_views(scene.colmap_dir, scene.images_dir, 640)
    assert len(views) == 11 and views[0].distortion and (views[0].width, views[0].height) == (428, 640)
    assert not read_scene(scene.root).photometric and "NOT photometrically trained" in scene.gaussians_note
    with pytest.raises(NameMismatchError, match="DSC_9999"):
        prepare_lund_door(tmp_path / "bad", "DSC_9999.JPG", LUND)


@needs_snowmiku
def test_snowmiku_colmap_scene(tmp_path):
    scene = prepare_snowmiku_colmap(tmp_path / "scene", SNOWMIKU_COLMAP)
    queries = scene.query_list()
    assert len(queries) == 13 and len(model_poses(scene.colmap_dir)) == 84
    assert all(c.model_name == "PINHOLE" and (c.width, c.height) == (640, 480) for _, c in queries)
    reference = model_poses(SNOWMIKU_COLMAP / "sparse")
    for name, pose in scene.gt_poses().items():
        np.testing.assert_allclose(pose, reference[name], atol=1e-12)
    assert len(load_gaussians(scene.gaussians)) == 25_784 and scene.photometric
    lighter = prepare_snowmiku_colmap(tmp_path / "lighter", SNOWMIKU_COLMAP, map_every=4)
    assert sorted(model_poses(lighter.colmap_dir)) == sorted(model_poses(scene.colmap_dir))[::4]
    assert [name for name, _ in lighter.query_list()] == [name for name, _ in queries]


@pytest.mark.slow
@needs_snowmiku
def test_points_triangulated_on_distorted_photos_match_the_original_sfm_points(tmp_path):
    """Distorted photos + cameras.json poses + the rescaled SIMPLE_RADIAL camera give points on the original
    reconstruction's points (a wrong focal length, principal point or pose convention would not; the small
    distortion barely moves them: its coefficient is checked against cameras.bin above)."""
    from gsff_plugin.adapters import load_image

    from gsff_plugin.features import get_extractor
    from gsff_plugin.pipelines.sfm_map import SfMConfig, build_sfm_map

    poses = poses_from_inria_cameras(SNOWMIKU / "cameras.json")
    names = sorted(poses)[::16]  # 6 photos around the plush: wide baselines
    write_model(tmp_path / "model", snowmiku_camera(SNOWMIKU), {n: poses[n] for n in names}, np.empty((0, 3)),
                np.empty((0, 3)))
    views = load_views(tmp_path / "model", SNOWMIKU / "input_640x480", 640)
    assert views[0].distortion
    sfm = build_sfm_map(views, load_image, get_extractor("aliked-t16"), 640, SfMConfig(num_keypoints=1024))
    reference = torch.from_numpy(np.array([p.xyz for p in read_reconstruction(SNOWMIKU_COLMAP / "sparse")
                                           .points3D.values()]))
    spacing = float(torch.cdist(reference[::10], reference).topk(2, largest=False).values[:, 1].median())
    distances = torch.cdist(torch.from_numpy(sfm.xyz), reference).min(dim=1).values
    assert len(sfm) > 300 and float(distances.median()) < 2 * spacing
