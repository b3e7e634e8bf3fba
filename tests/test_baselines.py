"""Baselines: Projection+Average, NN upsampling, the SfM map (pairs, epipolar check, triangulation, tracks)."""

import math
from pathlib import Path

import numpy as np
import pytest
import torch
from gsff_plugin.adapters.triangulation import Tracks, triangulate_known_poses
from shared_data import REAL as DATA

from gsff_plugin.baselines import nn_upsample, projection_hits, select_projection_average
from gsff_plugin.baselines.nn_upsampling import neighbour_indices, select_nn_upsampled
from gsff_plugin.build.aggregate import AggregateSettings
from gsff_plugin.build.select import SelectSettings
from gsff_plugin.config import BuildConfig
from gsff_plugin.features import Keypoints
from gsff_plugin.gaussians import Gaussians
from gsff_plugin.pipelines.build import map_from_selection
from gsff_plugin.pipelines.sfm_map import (
    SfMConfig,
    build_sfm_map,
    fundamental_matrix,
    pose_pairs,
    sampson_distances,
    track_descriptors,
)
from gsff_plugin.views import View

LUND = DATA / "lund_door"
W, H, F = 64, 48, 50.0
K = np.array([[F, 0, W / 2], [0, F, H / 2], [0, 0, 1.0]])


def rotation_y(angle):
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def look_view(name, centre, angle_y=0.0, width=W, height=H, k=K):
    """A view at ``centre`` looking along +z turned by ``angle_y`` about the y axis (world-to-camera pose)."""
    rotation = rotation_y(angle_y).T
    pose = np.eye(4)
    pose[:3, :3], pose[:3, 3] = rotation, -rotation @ np.asarray(centre, dtype=np.float64)
    return View(name=name, image_path=Path(name), K=k.copy(), cam_from_world=pose, width=width, height=height)


def gaussians_at(means, opacity=0.9, scale=0.05):
    n = len(means)
    return Gaussians(
        means=torch.as_tensor(np.asarray(means), dtype=torch.float32),
        quats=torch.tensor([1.0, 0, 0, 0]).repeat(n, 1),
        log_scales=torch.full((n, 3), math.log(scale)),
        opacity_logits=torch.full((n,), math.log(opacity / (1 - opacity))),
        sh=torch.rand(n, 1, 3, generator=torch.Generator().manual_seed(1)),
    )


def back_project(view, pixels_xy, depths):
    """World points at camera depths ``depths`` behind COLMAP pixel coordinates ``pixels_xy`` of ``view``."""
    rays = np.linalg.inv(view.K) @ np.concatenate([pixels_xy, np.ones((len(pixels_xy), 1))], axis=1).T
    camera = (rays * np.asarray(depths)[None]).T
    pose = view.cam_from_world
    return (camera - pose[:3, 3]) @ pose[:3, :3]


def project(view, xyz):
    camera = xyz @ view.cam_from_world[:3, :3].T + view.cam_from_world[:3, 3]
    pixels = camera @ view.K.T
    return pixels[:, :2] / pixels[:, 2:]


# ---------------------------------------------------------------- Projection+Average


def test_projection_hits_by_construction():
    view = look_view("v", [0.3, -0.2, 0.1], angle_y=0.4)
    rng = np.random.default_rng(0)
    cells = np.stack([rng.integers(0, W, 40), rng.integers(0, H, 40)], axis=1)
    offsets = rng.uniform(0.01, 0.99, (40, 2))
    depths = rng.uniform(0.5, 6.0, 40)
    depths[:5] = [0.1, 0.19, -1.0, -3.0, 0.21]  # before the near plane (0.2), behind, just after it
    inside = back_project(view, cells + offsets, depths)
    outside = back_project(view, np.array([[-0.5, 10], [W + 0.5, 10], [10, -0.01], [10, H + 2.0]]), [2.0] * 4)
    hits = projection_hits(torch.from_numpy(np.concatenate([inside, outside])), view)
    expected = [i for i in range(40) if depths[i] > 0.2]
    assert hits.gaussian_ids.tolist() == expected
    assert hits.pixels.tolist() == [int(cells[i, 1] * W + cells[i, 0]) for i in expected]
    assert torch.all(hits.weights == 1)


class FakeExtractor:
    """Feature of a point: view code (from the image's constant value) and its pixel, L2-normalised."""

    name = "fake"
    dim = 6

    def describe(self, image, points):
        code = torch.zeros(len(points), 4)
        code[:, int(round(float(image[0, 0, 0]) * 10))] = 1.0
        return torch.cat([code, points / 10.0], dim=1) * 3.0  # not unit: registration normalises


def fake_image(view_index):
    return lambda view: torch.full((3, view.height, view.width), view_index[view.name] / 10.0)


def test_projection_average_uniform_mean_without_occlusion():
    views = [look_view(f"v{i}", [0.4 * i, 0, 0]) for i in range(3)]
    rng = np.random.default_rng(2)
    near = back_project(views[1], rng.uniform([5, 5], [W - 5, H - 5], (12, 2)), rng.uniform(2, 3, 12))
    behind = 2.0 * near[:1] - views[1].camera_center  # on the same ray as near[0], twice as far: occluded
    away = np.array([[0.0, 0.0, -5.0]])  # behind every camera
    gaussians = gaussians_at(np.concatenate([near, behind, away]))
    config = BuildConfig(method="plug", select=SelectSettings(anchors=100, k=1))
    selection = select_projection_average(gaussians, views, config)
    assert selection.input_ids.tolist() == list(range(13))  # every seen Gaussian, the one behind all not
    gsff_map = map_from_selection(
        selection, views, FakeExtractor(), fake_image({v.name: i for i, v in enumerate(views)}), {}, 64
    )
    xyz = gaussians.means.double().numpy()
    for row, gaussian in enumerate(selection.input_ids.tolist()):
        features = []
        for index, view in enumerate(views):
            (x, y), = project(view, xyz[gaussian : gaussian + 1])
            camera_z = (view.cam_from_world[:3, :3] @ xyz[gaussian] + view.cam_from_world[:3, 3])[2]
            if camera_z > 0.2 and 0 <= x < W and 0 <= y < H:
                f = np.concatenate([np.eye(4)[index], [(math.floor(x) + 0.5) / 10, (math.floor(y) + 0.5) / 10]])
                features.append(f / np.linalg.norm(f))
        expected = np.mean(features, axis=0)
        np.testing.assert_allclose(gsff_map.descriptors[row], expected / np.linalg.norm(expected), atol=1e-5)
    # No depth test: the occluded Gaussian falls in the same pixel of view 1 as the one in front of it.
    obs = gsff_map.observations
    pixel_of = {(int(r), int(v)): tuple(p) for r, v, p in zip(obs.point_rows, obs.view_ids, obs.pixels_xy, strict=True)}
    assert pixel_of[(12, 1)] == pixel_of[(0, 1)]


class DenseFakeExtractor(FakeExtractor):
    """The same features, from an extractor that says it has dense descriptors (maps get refined)."""

    has_dense_descriptors = True


def test_auto_sampling_follows_the_extractor():
    """sample_at 'auto': the argmax pixel centres for an extractor without dense descriptors, the projected
    centres for one with them; the map's config records which."""
    views = [look_view(f"v{i}", [0.4 * i, 0, 0]) for i in range(2)]
    near = back_project(views[0], np.array([[10.3, 7.8], [30.6, 20.2]]), [2.0, 2.5])
    gaussians = gaussians_at(near)
    config = BuildConfig(method="plug", select=SelectSettings(anchors=100, k=1))
    selection = select_projection_average(gaussians, views, config)
    images = fake_image({v.name: i for i, v in enumerate(views)})
    xyz = gaussians.means.double().numpy()
    for extractor, expected in ((FakeExtractor(), "argmax"), (DenseFakeExtractor(), "centre")):
        gsff_map = map_from_selection(selection, views, extractor, images, {}, 64)
        assert gsff_map.config["register"]["sample_at"] == expected
        for row, gaussian in enumerate(selection.input_ids.tolist()):
            features = []
            for index, view in enumerate(views):
                (x, y), = project(view, xyz[gaussian : gaussian + 1])
                point = (x, y) if expected == "centre" else (math.floor(x) + 0.5, math.floor(y) + 0.5)
                f = np.concatenate([np.eye(4)[index], np.asarray(point) / 10])
                features.append(f / np.linalg.norm(f))
            mean = np.mean(features, axis=0)
            np.testing.assert_allclose(gsff_map.descriptors[row], mean / np.linalg.norm(mean), atol=1e-5)


def test_projection_average_score_is_the_view_count():
    views = [look_view(f"v{i}", [0.3 * i, 0, 0]) for i in range(4)]
    # Centres along a line in front of cameras that step right: each is seen by a different number of views.
    xs = np.linspace(-2.0, 2.5, 10)
    gaussians = gaussians_at(np.stack([xs, np.zeros(10), np.full(10, 3.0)], axis=1))
    counts = np.array([sum(
        (0 <= project(v, gaussians.means.double().numpy()[i : i + 1])[0, 0] < W) for v in views
    ) for i in range(10)])
    config = BuildConfig(method="plug", select=SelectSettings(anchors=1, k=10))
    selection = select_projection_average(gaussians, views, config)
    seen = np.nonzero(counts > 0)[0]
    best = seen[np.argmax(counts[seen])]  # ties go to the lower index
    assert selection.input_ids.tolist() == [best]


# ---------------------------------------------------------------- NN upsampling


def test_nn_upsample_midpoints_against_brute_force():
    rng = np.random.default_rng(3)
    means = rng.normal(size=(60, 3))
    means[7] = means[8]  # a duplicate: each is the other's nearest neighbour, never itself
    gaussians = gaussians_at(means)
    upsampled, parent_ids = nn_upsample(gaussians)
    assert len(upsampled) == 240 and parent_ids.tolist() == np.repeat(np.arange(60), 4).tolist()
    distances = np.linalg.norm(means[:, None] - means[None], axis=2)
    np.fill_diagonal(distances, np.inf)
    got = upsampled.means.double().numpy().reshape(60, 4, 3)
    np.testing.assert_allclose(got[:, 0], means, atol=1e-6)
    for n in range(60):
        nearest = np.argsort(distances[n], kind="stable")[:3]
        expected = 0.5 * (means[n] + means[nearest])
        np.testing.assert_allclose(got[n, 1:], expected, atol=1e-6)
    for name in ("quats", "log_scales", "opacity_logits", "sh"):
        assert torch.equal(getattr(upsampled, name), getattr(gaussians, name)[parent_ids])
    assert set(neighbour_indices(gaussians.means, 3)[7].tolist()) >= {8}


def test_select_nn_upsampled_keeps_whole_groups_of_survivors():
    view = look_view("v", [0, 0, 0])
    grid = np.stack(np.meshgrid(np.linspace(-0.6, 0.6, 5), np.linspace(-0.4, 0.4, 4)), axis=-1).reshape(-1, 2)
    surface = np.concatenate([grid, np.full((20, 1), 3.0)], axis=1)
    hidden = np.array([[0.0, 0.0, -4.0]])  # behind the camera: no weight, dropped by the pre-filter
    gaussians = gaussians_at(np.concatenate([surface, hidden]), scale=0.08)
    config = BuildConfig(method="split", select=SelectSettings(anchors=1000, k=1),
                         aggregate=AggregateSettings(tau=0.01))
    selection = select_nn_upsampled(gaussians, [view], config)
    assert selection.counts["after_prefilter"] == 20
    assert set(selection.parent_ids.tolist()) == set(range(20))
    # Each parent brings itself and its three midpoints (those with a weight >= tau).
    parents = selection.parent_ids.numpy()
    own = selection.gaussians.means.double().numpy()[np.r_[True, parents[1:] != parents[:-1]]]
    np.testing.assert_allclose(own, surface, atol=1e-6)
    assert np.all(np.bincount(parents) <= 4) and len(selection.gaussians) > 40
    assert torch.all(selection.weight_sets.counts > 0)


# ---------------------------------------------------------------- SfM map


def test_pose_pairs_nearest_with_similar_axes():
    views = [look_view(f"v{i}", [float(i), 0, 0]) for i in range(5)]
    views.append(look_view("back", [2.1, 0, 0], angle_y=math.pi))  # nearest to v2, but facing away
    pairs = pose_pairs(views, per_view=1, max_angle_deg=60)
    assert pairs.tolist() == [[0, 1], [1, 2], [2, 3], [3, 4]]
    assert [2, 5] in pose_pairs(views, per_view=1, max_angle_deg=181).tolist()


def test_sampson_distance_rectified_pair():
    left, right = look_view("l", [0, 0, 0]), look_view("r", [0.5, 0, 0])
    rng = np.random.default_rng(4)
    xyz = rng.uniform([-1, -1, 3], [1, 1, 6], (30, 3))
    a, b = project(left, xyz), project(right, xyz)
    fundamental = fundamental_matrix(left, right)
    np.testing.assert_allclose(sampson_distances(a, b, fundamental), 0.0, atol=1e-9)
    shift = rng.uniform(-5, 5, 30)
    moved = b + np.stack([rng.uniform(-3, 3, 30), shift], axis=1)  # along the epipolar lines: free
    np.testing.assert_allclose(sampson_distances(a, moved, fundamental), np.abs(shift) / math.sqrt(2), rtol=1e-9)


def scene_points(rng, count):
    return rng.uniform([-1.0, -0.7, 4.0], [1.0, 0.7, 6.0], (count, 3))


def test_triangulate_known_poses_exact_points_and_tracks():
    rng = np.random.default_rng(5)
    views = [look_view(f"v{i}", [0.5 * i, 0.1 * i, 0], angle_y=-0.05 * i, width=640, height=480,
                       k=np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])) for i in range(4)]
    xyz = scene_points(rng, 200)
    keypoints, index = [], []
    for view in views:
        order = rng.permutation(200)  # keypoint k of view v is point order[k]; 20 extra outlier keypoints
        keypoints.append(np.concatenate([project(view, xyz)[order], rng.uniform([0, 0], [640, 480], (20, 2))]))
        index.append(np.argsort(order))
    matches = {(i, j): np.stack([index[i][:150], index[j][:150]], axis=1) for i in range(4) for j in range(i + 1, 4)}
    matches[(0, 1)] = np.concatenate([matches[(0, 1)], [[200, 201]]])  # a false match of two outliers
    tracks = triangulate_known_poses(views, keypoints, matches)
    assert len(tracks) == 150 and np.all(tracks.lengths == 4)
    first = tracks.keypoint_ids[tracks.offsets[:-1]]  # the point's keypoint in view 0
    point_ids = np.argsort(index[0])[first]
    np.testing.assert_allclose(tracks.xyz, xyz[point_ids], atol=1e-5)
    for t in range(len(tracks)):
        entries = slice(tracks.offsets[t], tracks.offsets[t + 1])
        assert tracks.view_ids[entries].tolist() == [0, 1, 2, 3]
        assert tracks.keypoint_ids[entries].tolist() == [index[v][point_ids[t]] for v in range(4)]
    # Two-view tracks are dropped by default and kept on request.
    two_view = {(0, 1): matches[(0, 1)][:150]}
    assert len(triangulate_known_poses(views, keypoints, two_view)) == 0
    assert len(triangulate_known_poses(views, keypoints, two_view, ignore_two_view_tracks=False)) == 150


def test_track_descriptors_mean_renormalised():
    tracks = Tracks(
        xyz=np.zeros((2, 3)), errors=np.zeros(2), offsets=np.array([0, 2, 5]),
        view_ids=np.array([0, 1, 0, 1, 2]), keypoint_ids=np.array([1, 0, 0, 2, 1]),
    )
    rng = np.random.default_rng(6)
    descriptors = [torch.nn.functional.normalize(torch.from_numpy(rng.normal(size=(3, 8))).float(), dim=1)
                   for _ in range(3)]
    got = track_descriptors(tracks, descriptors).numpy()
    d = [x.numpy() for x in descriptors]
    for row, members in enumerate([[d[0][1], d[1][0]], [d[0][0], d[1][2], d[2][1]]]):
        mean = np.mean(members, axis=0)
        np.testing.assert_allclose(got[row], mean / np.linalg.norm(mean), atol=1e-6)


class ProjectingExtractor:
    """Keypoints = projections of known world points seen by the view, descriptor = the point's code + noise."""

    name = "projecting"
    dim = 32

    def __init__(self, views, xyz, seed=7):
        generator = torch.Generator().manual_seed(seed)
        self.codes = torch.nn.functional.normalize(torch.randn(len(xyz), self.dim, generator=generator), dim=1)
        self.views, self.xyz, self.generator = views, xyz, generator

    def detect(self, image, num_keypoints):
        view = self.views[int(image[0, 0, 0])]  # the image holds its view's index
        pixels = project(view, self.xyz)
        inside = np.nonzero((pixels >= 0).all(1) & (pixels < [view.width, view.height]).all(1))[0][:num_keypoints]
        noise = 0.05 * torch.randn(len(inside), self.dim, generator=self.generator)
        descriptors = torch.nn.functional.normalize(self.codes[inside] + noise, dim=1)
        return Keypoints(torch.from_numpy(pixels[inside]).float(), descriptors, torch.ones(len(inside)))


def test_build_sfm_map_recovers_points_and_codes():
    rng = np.random.default_rng(8)
    k = np.array([[300.0, 0, 160], [0, 300, 120], [0, 0, 1]])
    views = [look_view(f"v{i}", [0.4 * i, 0, 0], angle_y=-0.04 * i, width=320, height=240, k=k) for i in range(6)]
    xyz = scene_points(rng, 300)
    extractor = ProjectingExtractor(views, xyz)
    gsff_map = build_sfm_map(
        views, lambda v: torch.full((3, v.height, v.width), float(views.index(v))), extractor, 320,
        SfMConfig(pairs_per_view=3),
    )
    nearest = torch.cdist(torch.from_numpy(gsff_map.xyz), torch.from_numpy(xyz)).min(dim=1)
    assert len(gsff_map) > 250 and float(nearest.values.max()) < 1e-3
    cosines = torch.from_numpy(gsff_map.descriptors) @ extractor.codes.T
    assert torch.equal(cosines.argmax(dim=1), nearest.indices) and float(cosines.max(dim=1).values.min()) > 0.97
    assert gsff_map.observations.counts.min() >= 2 and gsff_map.extractor == "projecting"


@pytest.mark.slow
@pytest.mark.skipif(not LUND.is_dir(), reason=f"{LUND} is absent")
def test_sfm_map_on_lund_door_lies_on_the_ground_truth_points():
    from gsff_plugin.adapters import load_image, load_views, read_reconstruction

    from gsff_plugin.features import get_extractor

    views = load_views(LUND / "colmap_ground_truth", LUND / "images", 640)[:4]
    gsff_map = build_sfm_map(views, load_image, get_extractor("aliked-t16"), 640, SfMConfig(num_keypoints=1024))
    gt = np.array([p.xyz for p in read_reconstruction(LUND / "colmap_ground_truth").points3D.values()])
    gt_spacing = float(torch.cdist(torch.from_numpy(gt[:2000]), torch.from_numpy(gt)).topk(2, largest=False)
                       .values[:, 1].median())
    distances = torch.cdist(torch.from_numpy(gsff_map.xyz), torch.from_numpy(gt)).min(dim=1).values
    assert len(gsff_map) > 300
    assert float(distances.median()) < 3 * gt_spacing
