"""Localization against maps whose 3D points come from exact geometry (no map builder involved).

The map is made from the demo synthetic scene's training images: the default extractor's keypoints
back-projected through the analytic surface depth at their pixel, with their own descriptors. Queries
(rendered at novel poses, degraded) must come back within 5 cm / 5 deg of the exact pose: this checks the
resize, camera rescaling, pixel convention, matching, PnP and refinement of ``localize_image`` / ``localize``
end to end.
"""

from __future__ import annotations

import json
import math
import os

import numpy as np
import pycolmap
import pytest
import torch
from gsff_plugin.eval.metrics import compute_errors

from gsff_plugin.config import LocalizerConfig, RunSettings
from gsff_plugin.errors import MapFormatError
from gsff_plugin.features import DEFAULT_EXTRACTOR, get_extractor
from gsff_plugin.gsff_map import GSFFMap, Observations
from gsff_plugin.pipelines.localize import localize, stats_paths
from gsff_plugin.pipelines.localize_image import localize_image, refine_pose
from gsff_plugin.query.gate import LOW_CONFIDENCE, pose_change
from gsff_plugin.query.result import LocalizationResult

CPU = RunSettings(device="cpu")


@pytest.fixture(scope="module")
def scene(demo_scene):
    return demo_scene


@pytest.fixture(scope="module")
def geometric_map(scene):
    """A map of keypoints of every training view lifted to 3D with the exact depth."""
    extractor = get_extractor(DEFAULT_EXTRACTOR, "cpu")
    xyz, descriptors, view_ids, pixels_xy = [], [], [], []
    for view_id, (view, image) in enumerate(zip(scene.train_views, scene.train_images, strict=True)):
        keypoints = extractor.detect(image, num_keypoints=512)
        depth = scene.depth(view)
        pixels = keypoints.points.double()
        column, row = pixels[:, 0].long().clamp(0, view.width - 1), pixels[:, 1].long().clamp(0, view.height - 1)
        z = depth[row, column]
        keep = torch.isfinite(z)
        rays = torch.cat([pixels[keep], torch.ones(int(keep.sum()), 1, dtype=torch.float64)], 1)
        cam = (torch.linalg.inv(torch.as_tensor(view.K)) @ rays.T).T * z[keep, None]
        pose = torch.as_tensor(view.cam_from_world)
        rotation, translation = pose[:3, :3], pose[:3, 3]
        xyz.append((cam - translation) @ rotation)  # world = R^T (cam - t), row-wise
        descriptors.append(keypoints.descriptors[keep])
        pixels_xy.append(pixels[keep])
        view_ids.append(torch.full((int(keep.sum()),), view_id))
    num_points = sum(len(points) for points in xyz)
    observations = Observations(offsets=np.arange(num_points + 1), view_ids=torch.cat(view_ids),
                                pixels_xy=torch.cat(pixels_xy), weights=np.ones(num_points, np.float32))
    return GSFFMap(xyz=torch.cat(xyz), descriptors=torch.cat(descriptors), extractor=DEFAULT_EXTRACTOR,
                   max_size=max(scene.train_views[0].width, scene.train_views[0].height),
                   views=scene.train_views, observations=observations)


def pinhole_camera(view, scale: float = 1.0) -> pycolmap.Camera:
    K = view.K
    return pycolmap.Camera(model="PINHOLE", width=round(view.width * scale), height=round(view.height * scale),
                           params=[K[0, 0] * scale, K[1, 1] * scale, K[0, 2] * scale, K[1, 2] * scale])


def errors_of(view, result):
    gt = {view.name: view.cam_from_world}
    errors = compute_errors(gt, {view.name: result.cam_from_world})
    return errors.t_err[0], errors.r_err[0]


def test_queries_localize_within_5cm_5deg(scene, geometric_map):
    for view, image in zip(scene.query_views, scene.query_images, strict=True):
        result = localize_image(geometric_map, image, pinhole_camera(view), name=view.name)
        assert result.success, result.reason
        t_err, r_err = errors_of(view, result)
        assert t_err < 0.05 and r_err < 5.0, (view.name, t_err, r_err)
        assert 0 < result.num_inliers <= result.num_matches <= result.num_keypoints
        assert 0 <= result.num_many_to_one <= result.num_matches


def test_the_onnxruntime_backend_gives_torch_poses_and_says_it_ran(scene, geometric_map, tmp_path, monkeypatch):
    pytest.importorskip("onnxruntime", reason="onnxruntime is not installed (pip install -e '.[dev]')")
    pytest.importorskip("onnx", reason="onnx is not installed (pip install -e '.[dev]')")
    monkeypatch.setenv("GSFF_CACHE_DIR", str(tmp_path))
    runtime = LocalizerConfig(feature_backend="onnxruntime")
    for view, image in zip(scene.query_views, scene.query_images, strict=True):
        reference = localize_image(geometric_map, image, pinhole_camera(view), name=view.name)
        result = localize_image(geometric_map, image, pinhole_camera(view), runtime, name=view.name)
        assert (reference.feature_backend, result.feature_backend) == ("torch", "onnxruntime")
        assert result.stats()["feature_backend"] == "onnxruntime" and result.success, result.reason
        t_err, r_err = errors_of(view, result)
        assert t_err < 0.05 and r_err < 5.0, (view.name, t_err, r_err)
        # float32 rounding moves RANSAC's and the refinement's choices a little, not the pose
        change = compute_errors({view.name: reference.cam_from_world}, {view.name: result.cam_from_world})
        assert change.t_err[0] < 0.01 and change.r_err[0] < 0.25, (view.name, change.t_err, change.r_err)


def rotation_about(axis, degrees: float) -> np.ndarray:
    """Rodrigues' formula: rotation by ``degrees`` about the unit ``axis``."""
    axis = np.asarray(axis, dtype=np.float64) / np.linalg.norm(axis)
    cross = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    angle = np.radians(degrees)
    return np.eye(3) + np.sin(angle) * cross + (1 - np.cos(angle)) * cross @ cross


def test_dense_refinement_brings_a_perturbed_pose_back(scene, geometric_map):
    """A training image as the query, against the map of its own keypoints at their exact 3D points: at the
    exact pose each point's descriptor reappears at its projection. From that pose turned by 0.04 deg and
    moved by 2.5 mm (projections 1 to 1.7 px off at 640x480), two rounds of refinement come back within 1 mm /
    0.01 deg, several times nearer than they started. (Other views' points would not do as an oracle: the
    rendered texture drifts with the viewpoint, here by a quarter pixel on average, which moves their best
    matches; it bounds any method at 1 to 2 cm on these scenes.)"""
    extractor = get_extractor(DEFAULT_EXTRACTOR, "cpu")
    assert extractor.has_dense_descriptors
    for index in (0, 5):
        own = np.asarray(geometric_map.observations.view_ids) == index
        own_map = GSFFMap(xyz=geometric_map.xyz[own], descriptors=geometric_map.descriptors[own],
                          extractor=DEFAULT_EXTRACTOR, max_size=geometric_map.max_size)
        descriptors = own_map.descriptors_on("cpu").descriptors
        view, image = scene.train_views[index], scene.train_images[index]
        assert extractor.detect(image).dense is None
        keypoints = extractor.detect(image, with_dense=True)
        assert keypoints.dense.shape == (view.height, view.width, extractor.dim)
        perturbed = view.cam_from_world.copy()
        perturbed[:3, :3] = rotation_about([1, 2, 3], 0.04) @ perturbed[:3, :3]
        perturbed[:3, 3] += [0.0015, -0.002, 0.0]
        result = LocalizationResult(name=view.name, success=True, cam_from_world=perturbed)
        start_t, start_r = errors_of(view, result)
        refine_pose(result, own_map, keypoints.dense, descriptors, pinhole_camera(view), LocalizerConfig())
        t_err, r_err = errors_of(view, result)
        assert result.num_refined_inliers >= 50 and result.num_refined >= result.num_refined_inliers
        assert t_err < 0.001 and r_err < 0.01, (view.name, start_t, start_r, t_err, r_err)
        assert t_err < start_t / 3 and r_err < start_r / 3


def test_query_at_twice_the_resolution_is_rescaled_not_misread(scene, geometric_map):
    view, image = scene.query_views[0], scene.query_images[0]
    large = torch.nn.functional.interpolate(image[None], scale_factor=2, mode="bilinear", align_corners=False)[0]
    result = localize_image(geometric_map, large, pinhole_camera(view, scale=2.0), name=view.name)
    assert result.success, result.reason
    t_err, r_err = errors_of(view, result)
    assert t_err < 0.05 and r_err < 5.0


def test_a_path_an_array_and_a_tensor_give_the_same_pose(scene, geometric_map, tmp_path):
    """One query as a PNG file (str and Path), as the (H, W, 3) uint8 RGB array of its pixels (also as the
    reversed view of a BGR array, as OpenCV's channels flipped give it) and as the (3, H, W) float tensor of
    those pixels / 255: the same pose bit for bit, within 5 cm / 5 deg of the exact one (default device)."""
    from gsff_plugin.adapters.synthetic_io import write_png

    view, image = scene.query_views[1], scene.query_images[1]
    pixels = (image.clamp(0, 1) * 255).round().to(torch.uint8).permute(1, 2, 0).numpy()  # as write_png rounds
    path = tmp_path / "query.png"
    write_png(path, image)  # PNG: lossless
    bgr = np.ascontiguousarray(pixels[..., ::-1])
    inputs = {"str": str(path), "Path": path, "array": pixels, "flipped BGR": bgr[..., ::-1],
              "tensor": torch.from_numpy(pixels.copy()).permute(2, 0, 1).float() / 255}
    poses = {}
    for kind, given in inputs.items():
        result = localize_image(geometric_map, given, pinhole_camera(view), name=view.name)
        assert result.success, (kind, result.reason)
        poses[kind] = result.cam_from_world
    for kind, pose in poses.items():
        np.testing.assert_array_equal(pose, poses["tensor"], err_msg=kind)
    t_err, r_err = errors_of(view, result)
    assert t_err < 0.05 and r_err < 5.0


def test_each_unaccepted_image_is_one_line_naming_it(scene, geometric_map, tmp_path):
    from gsff_plugin.errors import InputFileError

    view = scene.query_views[0]
    h, w = view.height, view.width
    pixels = np.zeros((h, w, 3), np.uint8)
    (tmp_path / "folder.png").mkdir()
    accepted = ("give an image path, an (H, W, 3) uint8 RGB numpy array or a (3, H, W) float torch tensor in "
                "[0, 1]")
    cases = [
        (pixels[..., 0], f"query image: a numpy array of shape ({h}, {w}) and dtype uint8; {accepted}"),
        (pixels.astype(np.float32), f"query image: a numpy array of shape ({h}, {w}, 3) and dtype float32; {accepted}"),
        (np.zeros((h, w, 4), np.uint8),
         f"query image: a numpy array of shape ({h}, {w}, 4) and dtype uint8; {accepted}"),
        (torch.zeros(3, h, w, dtype=torch.uint8),
         f"query image: a tensor of shape (3, {h}, {w}) and dtype torch.uint8; {accepted}"),
        (torch.zeros(h, w, 3), f"query image: a tensor of shape ({h}, {w}, 3) and dtype torch.float32; {accepted}"),
        (torch.full((3, h, w), 255.0),
         f"query image: a float tensor with values outside [0, 1] (or NaN); {accepted} (divide 8-bit values by 255)"),
        (torch.full((3, h, w), math.nan),
         f"query image: a float tensor with values outside [0, 1] (or NaN); {accepted} (divide 8-bit values by 255)"),
        ([[0, 0, 0]], f"query image: a builtins.list; {accepted}"),
        (tmp_path / "missing.png", f"{tmp_path / 'missing.png'}: no such file; expected an image file"),
        (str(tmp_path / "folder.png"), f"{tmp_path / 'folder.png'}: a folder, not an image file"),
        (tmp_path / "pipe.png", f"{tmp_path / 'pipe.png'}: a named pipe, not an image file"),
    ]
    os.mkfifo(tmp_path / "pipe.png")  # read, it would block the query
    for given, message in cases:
        with pytest.raises(InputFileError) as error:
            localize_image(geometric_map, given, pinhole_camera(view))
        assert str(error.value) == message


def test_image_and_camera_sizes_must_agree(scene, geometric_map):
    from gsff_plugin.errors import GSFFError

    view, image = scene.query_views[0], scene.query_images[0]
    with pytest.raises(GSFFError, match="camera is"):
        localize_image(geometric_map, image, pinhole_camera(view, scale=2.0))


def test_same_seed_same_pose(scene, geometric_map):
    view, image = scene.query_views[1], scene.query_images[1]
    first = localize_image(geometric_map, image, pinhole_camera(view), LocalizerConfig(seed=3))
    second = localize_image(geometric_map, image, pinhole_camera(view), LocalizerConfig(seed=3))
    np.testing.assert_array_equal(first.cam_from_world, second.cam_from_world)


def test_batch_records_failures_and_keeps_going(scene, geometric_map, tmp_path):
    from gsff_plugin.adapters import read_results, write_query_list
    from gsff_plugin.adapters.map_io import write_map
    from gsff_plugin.adapters.synthetic_io import write_png

    map_dir = tmp_path / "map"
    write_map(geometric_map, map_dir)
    images = tmp_path / "images"
    queries = []
    for view, image in zip(scene.query_views, scene.query_images, strict=True):
        write_png(images / view.name, image)
        queries.append((view.name, pinhole_camera(view)))
    queries.append(("query/missing.png", pinhole_camera(scene.query_views[0])))
    write_query_list(tmp_path / "queries.txt", queries)

    out = tmp_path / "results.txt"
    results = localize(map_dir, tmp_path / "queries.txt", images, out, run=CPU)
    assert [r.name for r in results] == [name for name, _ in queries]
    poses = read_results(out)
    assert sorted(poses) == sorted(v.name for v in scene.query_views)  # the failed query has no line
    stats_path, summary_path = stats_paths(out)
    records = [json.loads(line) for line in stats_path.read_text().splitlines()]
    assert [r["name"] for r in records] == [name for name, _ in queries]
    missing = records[-1]
    assert not missing["success"] and "no such file" in missing["reason"]
    summary = json.loads(summary_path.read_text())
    assert summary["num_queries"] == len(queries) and summary["num_localized"] == len(scene.query_views)
    assert summary["failed"] == {"query/missing.png": missing["reason"]}
    gt = {v.name: v.cam_from_world for v in scene.query_views}
    errors = compute_errors(gt, poses)
    assert np.all(errors.t_err < 0.05) and np.all(errors.r_err < 5.0)


def test_empty_map_is_a_clear_error(tmp_path, monkeypatch):
    empty = GSFFMap(xyz=np.zeros((0, 3)), descriptors=np.zeros((0, 128), np.float32), extractor=DEFAULT_EXTRACTOR,
                    max_size=640)
    monkeypatch.setattr("gsff_plugin.pipelines.localize.read_map", lambda *args, **kwargs: empty)
    (tmp_path / "queries.txt").write_text("a.png PINHOLE 64 48 50 50 32 24\n")
    (tmp_path / "a.png").write_bytes(b"")
    with pytest.raises(MapFormatError, match="no points"):
        localize(tmp_path, tmp_path / "queries.txt", tmp_path, tmp_path / "results.txt", run=CPU)


@pytest.mark.parametrize("setting", [
    {"refine_radius": 0}, {"refine_iterations": -1}, {"num_keypoints": 0}, {"min_trials": 10, "max_trials": 5},
    {"refine_max_error": 0.0}, {"ransac_max_error": -1.0}, {"confidence": 1.0}, {"refine_iterations": 1.5},
    {"match_threshold": 5.0}, {"match_threshold": math.nan}, {"match_threshold": -1.01},
    {"match_threshold": math.inf}, {"ransac_max_error": math.inf}, {"ransac_max_error": math.nan},
    {"refine_max_error": math.inf}, {"refine_min_score": math.nan}, {"min_inliers": -1},
    {"min_inlier_ratio": 1.5}, {"min_inlier_ratio": math.nan}, {"max_refine_rotation_deg": math.inf},
    {"max_refine_shift": 0.0}, {"min_refined_inliers": 2.5},
])
def test_settings_out_of_range_are_clear_errors(setting):
    from gsff_plugin.errors import InvalidConfigError

    name = next(iter(setting))
    with pytest.raises(InvalidConfigError, match=name):
        LocalizerConfig(**setting)
    assert LocalizerConfig.preset("sparse").refine_iterations == 0


def test_foreign_images_are_low_confidence_with_their_numbers(scene, geometric_map):
    """Random noise against the demo room's map: PnP finds some pose (a few inliers among many matches), the
    gate turns it into a failure that keeps the numbers. The room's own queries pass the gate (first test)."""
    view = scene.query_views[0]
    noise = torch.rand(3, view.height, view.width, generator=torch.Generator().manual_seed(0))
    ungated = localize_image(geometric_map, noise, pinhole_camera(view), LocalizerConfig(confidence_gate=False))
    result = localize_image(geometric_map, noise, pinhole_camera(view))
    assert not result.success and result.reason == LOW_CONFIDENCE and result.cam_from_world is None
    assert result.doubts and result.num_matches > 100
    assert (result.num_inliers, result.num_matches) == (ungated.num_inliers, ungated.num_matches)
    assert result.inlier_ratio == pytest.approx(result.num_inliers / result.num_matches)
    gate = LocalizerConfig()
    assert result.num_inliers < gate.min_inliers or result.inlier_ratio < gate.min_inlier_ratio


def test_a_map_of_13_points_gives_no_confident_pose(scene, geometric_map):
    rows = np.random.default_rng(0).choice(len(geometric_map), 13, replace=False)
    tiny = GSFFMap(xyz=geometric_map.xyz[rows], descriptors=geometric_map.descriptors[rows],
                   extractor=DEFAULT_EXTRACTOR, max_size=geometric_map.max_size)
    view, image = scene.query_views[0], scene.query_images[0]
    result = localize_image(tiny, image, pinhole_camera(view), name=view.name)
    assert not result.success and result.reason == LOW_CONFIDENCE
    assert result.num_matches <= 2048 and f"inliers {result.num_inliers} < " in result.doubts[0]


@pytest.mark.parametrize("params", [[-520.0, 520.0, 320.0, 240.0], [520.0, 0.0, 320.0, 240.0],
                                    [520.0, 520.0, math.nan, 240.0]])
def test_invalid_intrinsics_are_refused(scene, geometric_map, params):
    from gsff_plugin.errors import UnsupportedCameraError

    view, image = scene.query_views[0], scene.query_images[0]
    camera = pycolmap.Camera(model="PINHOLE", width=view.width, height=view.height, params=params)
    with pytest.raises(UnsupportedCameraError, match=r"query q.png: .*(focal length|must be finite)"):
        localize_image(geometric_map, image, camera, name="q.png")


def rigid(rotation: np.ndarray, centre) -> np.ndarray:
    pose = np.eye(4)
    pose[:3, :3], pose[:3, 3] = rotation, -rotation @ np.asarray(centre, dtype=np.float64)
    return pose


def test_pose_change_against_hand_made_poses():
    """A camera at the origin looking down +z at points 4 m away; the second pose is turned 3 deg about y and
    its centre moved by (0.3, 0.4, 0) = 0.5 m: 3 deg and 0.5 / 4 of the median depth."""
    points = np.array([[0.0, 0, 4], [1, 0, 4], [-1, 1, 4], [0, 2, 3], [0, 0, 8]])  # depths 4, 4, 4, 3, 8
    first = rigid(np.eye(3), [0, 0, 0])
    second = rigid(rotation_about([0, 1, 0], 3.0), [0.3, 0.4, 0.0])
    degrees, shift = pose_change(first, second, points)
    assert degrees == pytest.approx(3.0, abs=1e-9) and shift == pytest.approx(0.125, abs=1e-12)
    assert pose_change(first, first, points) == (0.0, 0.0)
