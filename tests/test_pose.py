"""Absolute pose (gsff_plugin.adapters.pose) and the closed-form matching + PnP check of issue 5."""

import cv2
import numpy as np
import pycolmap
import pytest
import torch
from gsff_plugin.adapters.pose import estimate_pose

from gsff_plugin.query.match import match_descriptors

WIDTH, HEIGHT = 640, 480


def pinhole() -> pycolmap.Camera:
    return pycolmap.Camera(model="PINHOLE", width=WIDTH, height=HEIGHT, params=[500.0, 510.0, 321.0, 239.0])


def random_pose(rng: np.random.Generator) -> np.ndarray:
    """World-to-camera 4x4 with a random rotation (cv2.Rodrigues) looking at the scene around the origin."""
    pose = np.eye(4)
    pose[:3, :3] = cv2.Rodrigues(rng.normal(size=3))[0]
    pose[:3, 3] = np.array([0.1, -0.2, 4.0])  # the origin 4 units in front of the camera
    return pose


def rotation_angle(a: np.ndarray, b: np.ndarray) -> float:
    cosine = (np.trace(a[:3, :3].T @ b[:3, :3]) - 1) / 2
    return float(np.arccos(np.clip(cosine, -1, 1)))


def camera_centre(pose: np.ndarray) -> np.ndarray:
    return -pose[:3, :3].T @ pose[:3, 3]


def project_pinhole(
    camera: pycolmap.Camera, pose: np.ndarray, xyz: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """COLMAP pixels of world points (K applied by hand) and a mask of those in front and inside the image."""
    fx, fy, cx, cy = camera.params
    cam = xyz @ pose[:3, :3].T + pose[:3, 3]
    pixels = np.c_[fx * cam[:, 0] / cam[:, 2] + cx, fy * cam[:, 1] / cam[:, 2] + cy]
    inside = (cam[:, 2] > 0) & (pixels[:, 0] > 0) & (pixels[:, 0] < WIDTH) & (pixels[:, 1] > 0)
    return pixels, inside & (pixels[:, 1] < HEIGHT)


def synthetic_query(seed: int, outlier_fraction: float = 0.4):
    """A map of known points and descriptors and a query that sees part of it, with outlier keypoints.

    Returns (map xyz (N,3), map descriptors (N,D), keypoints (K,2), keypoint descriptors (K,D), true map index
    per keypoint (-1 for outliers), camera, pose, scene scale).
    """
    rng = np.random.default_rng(seed)
    scale = 2.0  # the scene spans [-1, 1]^3
    xyz = rng.uniform(-1, 1, size=(3000, 3))
    descriptors = rng.normal(size=(3000, 128)).astype(np.float32)
    descriptors /= np.linalg.norm(descriptors, axis=1, keepdims=True)
    camera, pose = pinhole(), random_pose(rng)
    pixels, inside = project_pinhole(camera, pose, xyz)
    seen = np.nonzero(inside)[0][:600]
    noisy = descriptors[seen] + 0.03 * rng.normal(size=(len(seen), 128)).astype(np.float32)
    num_outliers = int(round(outlier_fraction / (1 - outlier_fraction) * len(seen)))
    outlier_points = rng.uniform([0, 0], [WIDTH, HEIGHT], size=(num_outliers, 2))
    outlier_descriptors = rng.normal(size=(num_outliers, 128)).astype(np.float32)
    keypoints = np.concatenate([pixels[seen], outlier_points])
    keypoint_descriptors = np.concatenate([noisy, outlier_descriptors])
    keypoint_descriptors /= np.linalg.norm(keypoint_descriptors, axis=1, keepdims=True)
    truth = np.concatenate([seen, -np.ones(num_outliers, dtype=np.int64)])
    order = rng.permutation(len(keypoints))
    return (
        xyz,
        descriptors,
        keypoints[order],
        keypoint_descriptors[order],
        truth[order],
        camera,
        pose,
        scale,
    )


def localize(xyz, descriptors, keypoints, keypoint_descriptors, camera, seed=0):
    matches = match_descriptors(torch.from_numpy(keypoint_descriptors), torch.from_numpy(descriptors))
    query_idx, map_idx = matches.query_idx.numpy(), matches.map_idx.numpy()
    estimate = estimate_pose(keypoints[query_idx], xyz[map_idx], camera, seed=seed)
    return estimate, query_idx, map_idx


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_closed_form_match_and_pnp_recover_the_pose(seed):
    """Issue 5's closed-form check: 40 % outlier keypoints; pose within 1e-3 rad and 1e-3 of scene scale."""
    xyz, descriptors, keypoints, keypoint_descriptors, truth, camera, pose, scale = synthetic_query(seed)
    assert abs(np.mean(truth < 0) - 0.4) < 0.01
    estimate, query_idx, map_idx = localize(xyz, descriptors, keypoints, keypoint_descriptors, camera)
    assert estimate is not None
    assert rotation_angle(estimate.cam_from_world, pose) < 1e-3
    assert np.linalg.norm(camera_centre(estimate.cam_from_world) - camera_centre(pose)) < 1e-3 * scale
    correct = truth[query_idx] == map_idx
    assert correct.sum() == np.sum(truth >= 0)  # every inlier keypoint found its own point
    assert estimate.inlier_mask.shape == (len(query_idx),)
    assert estimate.inlier_mask[correct].all()
    assert estimate.num_inliers == int(estimate.inlier_mask.sum())


def test_same_seed_gives_the_identical_pose():
    xyz, descriptors, keypoints, keypoint_descriptors, _, camera, _, _ = synthetic_query(
        3, outlier_fraction=0.6
    )
    first, _, _ = localize(xyz, descriptors, keypoints, keypoint_descriptors, camera, seed=7)
    second, _, _ = localize(xyz, descriptors, keypoints, keypoint_descriptors, camera, seed=7)
    assert np.array_equal(first.cam_from_world, second.cam_from_world)
    assert np.array_equal(first.inlier_mask, second.inlier_mask)


def test_distorted_camera_model_is_honoured():
    """SIMPLE_RADIAL with a strong k: points projected by pycolmap's camera model give the pose back exactly;
    the same points read as undistorted do not."""
    rng = np.random.default_rng(4)
    camera = pycolmap.Camera(
        model="SIMPLE_RADIAL", width=WIDTH, height=HEIGHT, params=[500.0, 320.0, 240.0, -0.2]
    )
    pose = random_pose(rng)
    xyz = rng.uniform(-1, 1, size=(400, 3))
    cam = xyz @ pose[:3, :3].T + pose[:3, 3]
    pixels = np.asarray(camera.img_from_cam(cam))
    estimate = estimate_pose(pixels, xyz, camera, max_error=1.0)
    assert rotation_angle(estimate.cam_from_world, pose) < 1e-6
    assert np.linalg.norm(camera_centre(estimate.cam_from_world) - camera_centre(pose)) < 1e-6
    undistorted = pycolmap.Camera(
        model="SIMPLE_PINHOLE", width=WIDTH, height=HEIGHT, params=[500.0, 320.0, 240.0]
    )
    wrong = estimate_pose(pixels, xyz, undistorted, max_error=1.0)
    assert wrong is None or np.linalg.norm(camera_centre(wrong.cam_from_world) - camera_centre(pose)) > 1e-2


def test_without_refinement_the_ransac_pose_is_close():
    xyz, descriptors, keypoints, keypoint_descriptors, _, camera, pose, _ = synthetic_query(5)
    matches = match_descriptors(torch.from_numpy(keypoint_descriptors), torch.from_numpy(descriptors))
    estimate = estimate_pose(
        keypoints[matches.query_idx.numpy()], xyz[matches.map_idx.numpy()], camera, refine=False
    )
    assert rotation_angle(estimate.cam_from_world, pose) < 1e-3


def test_too_few_or_degenerate_points_give_none():
    camera = pinhole()
    assert estimate_pose(np.zeros((3, 2)), np.zeros((3, 3)), camera) is None
    assert estimate_pose(np.zeros((0, 2)), np.zeros((0, 3)), camera) is None
    rng = np.random.default_rng(6)
    same_point = np.repeat([[0.0, 0.0, 5.0]], 20, axis=0)
    assert estimate_pose(rng.uniform(0, 480, size=(20, 2)), same_point, camera) is None


def test_bad_shapes_are_clear_errors():
    camera = pinhole()
    with pytest.raises(ValueError, match=r"\(m, 2\)"):
        estimate_pose(np.zeros((10, 3)), np.zeros((10, 3)), camera)
    with pytest.raises(ValueError, match="pair up"):
        estimate_pose(np.zeros((10, 2)), np.zeros((9, 3)), camera)
    with pytest.raises(ValueError, match="non-finite"):
        estimate_pose(np.full((10, 2), np.nan), np.zeros((10, 3)), camera)
