"""Synthetic scenes: geometry against closed forms, Gaussians against the analytic surfaces, the written files
against pycolmap and the project's readers, rendered depth against the ground-truth points, determinism."""

import dataclasses
import hashlib
import math
from pathlib import Path

import cv2
import numpy as np
import pycolmap
import pytest
import torch
from gsff_plugin.adapters import load_views, read_ply, read_query_list, read_results
from gsff_plugin.adapters.images import load_texture_images
from gsff_plugin.adapters.synthetic_io import write_scene

from gsff_plugin.cli import main
from gsff_plugin.errors import InvalidConfigError, OutputExistsError
from gsff_plugin.gaussians import SH_C0, Gaussians
from gsff_plugin.synthetic import ArtefactConfig, get_preset, make_scene, surface_gaussians
from gsff_plugin.synthetic.artefacts import KINDS
from gsff_plugin.synthetic.cameras import NEAR, centres, intrinsics, look_at, visible
from gsff_plugin.synthetic.imaging import degrade, gaussian_blur
from gsff_plugin.synthetic.layouts import room_layout, texture_surfaces
from gsff_plugin.synthetic.surfaces import BOX_FACES, Rect, Sphere, box, raycast
from gsff_plugin.synthetic.textures import STYLES, procedural_texture

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "real"
LUND_IMAGE = DATA / "lund_door" / "images" / "DSC_0001.JPG"

SMALL = {"num_train": 4, "num_query": 3, "size": (160, 120), "num_gaussians": 12_000}
"""A small tiny-preset scene for the file tests (seconds to render)."""


def f64(*values):
    return torch.tensor(values, dtype=torch.float64)


# ---- geometry against closed forms ----


def test_intrinsics_and_look_at_put_the_target_at_the_principal_point():
    K = intrinsics(640, 480, 90.0)
    assert K[0, 0] == pytest.approx(320.0) and K[1, 1] == pytest.approx(320.0)
    assert (K[0, 2], K[1, 2]) == (320.0, 240.0)  # COLMAP convention: the centre of a W x H image is (W/2, H/2)
    eyes = f64(1.0, 2.0, 1.5, -3.0, 0.5, 0.2).reshape(2, 3)
    targets = f64(4.0, -1.0, 0.5, 2.0, 0.5, 3.0).reshape(2, 3)
    poses = look_at(eyes, targets, f64(0.0, 0.3))
    rotations = poses[:, :3, :3]
    assert torch.allclose(rotations @ rotations.transpose(1, 2), torch.eye(3, dtype=torch.float64).expand(2, 3, 3))
    assert torch.allclose(torch.linalg.det(rotations), torch.ones(2, dtype=torch.float64))
    assert torch.allclose(centres(poses), eyes)
    for pose, target in zip(poses, targets, strict=True):
        cam = pose[:3, :3] @ target + pose[:3, 3]
        pixel = K @ (cam / cam[2])
        assert pixel[:2].tolist() == pytest.approx([320.0, 240.0], abs=1e-9)
        assert float(cam[2]) == pytest.approx(float((target - centres(pose[None])[0]).norm()))
    # Without roll, world up (+z) points up in the image (negative camera y).
    assert float(poses[0, 1, :3] @ f64(0, 0, 1)) < 0


def test_raycast_against_closed_forms():
    texture = torch.zeros(3, 8, 8)
    wall = Rect(f64(0, -1, -1), f64(0, 2, 0), f64(0, 0, 2), "leaves", texture)  # the square x = 0, |y|,|z| <= 1
    ball = Sphere(f64(3.0, 0.0, 0.0), 0.5, "leaves", texture)
    origins = f64(-2, 0, 0, -2, 0.5, 0.5, -2, 0, 3, 6, 0, 0, 3, 0, 0).reshape(5, 3)
    directions = f64(1, 0, 0, 2, 0, 0, 1, 0, 0, -1, 0, 0, 0, 1, 0).reshape(5, 3)
    t, index = raycast([wall, ball], origins, directions)
    # Hits the wall at x = 0 (t = 2, and 1 with a direction of length 2), misses above it, hits the ball from
    # outside at x = 3.5 (t = 2.5), and from its centre at distance 0.5.
    assert t.tolist() == pytest.approx([2.0, 1.0, math.inf, 2.5, 0.5])
    assert index.tolist() == [0, 0, -1, 1, 1]


@pytest.mark.parametrize("yaw", [0.0, 0.7])
def test_box_faces_point_outward_at_half_the_size(yaw):
    size = f64(1.0, 0.6, 0.4)
    base = f64(2.0, -1.0, 0.0)
    faces = box(base, size, yaw, "leaves", faces=BOX_FACES)
    centre = base + f64(0, 0, 0.2)
    half_sizes = [0.5, 0.5, 0.3, 0.3, 0.2, 0.2]  # -x, +x, -y, +y, top, bottom
    assert sum(f.area for f in faces) == pytest.approx(2 * (0.6 + 0.4 + 0.24))
    for face, half in zip(faces, half_sizes, strict=True):
        face_centre = face.origin + face.u / 2 + face.v / 2
        offset = face_centre - centre
        assert float(offset @ face.normal) == pytest.approx(half)  # outward, at half the box's size
        assert torch.allclose(offset, face.normal * half, atol=1e-12)


# ---- textures, splats, artefacts ----


@pytest.mark.parametrize("style", STYLES)
def test_procedural_textures_have_detail_at_several_scales(style):
    texture = procedural_texture(torch.Generator().manual_seed(3), 192, 240, style)
    assert texture.shape == (3, 192, 240) and texture.dtype == torch.float32
    assert float(texture.min()) >= 0.0 and float(texture.max()) <= 1.0
    grey = texture.mean(0)
    # Mean absolute difference between texels 1, 4 and 16 apart: structure at every scale (not flat), growing
    # with the distance (correlated like natural images, unlike white noise).
    diffs = [float((grey[:, d:] - grey[:, :-d]).abs().mean()) for d in (1, 4, 16)]
    assert diffs[0] > 0.004 and diffs[1] > 0.02 and diffs[2] > 0.04, diffs
    assert diffs[0] < diffs[1] < diffs[2]


@pytest.fixture(scope="module")
def geometry():
    """The default tiny scene without images."""
    return make_scene("tiny", seed=0, render=False)


def test_surface_splats_lie_flat_on_the_analytic_surfaces(geometry):
    surface = geometry.gaussians[geometry.labels == KINDS.index("surface")]
    sample = surface[torch.randperm(len(surface), generator=torch.Generator().manual_seed(0))[:2000]]
    scales = sample.scales.double()
    assert bool((scales[:, 2] < 0.1 * scales[:, :2].min(dim=1).values).all())  # one tiny axis: flat
    assert float(scales[:, 0].median()) == pytest.approx(0.75 * geometry.spacing, rel=0.15)
    normal_axis = sample.rotations.double()[:, :, 2]
    eps = 1e-3
    means = sample.means.double()
    front, _ = raycast(geometry.surfaces, means + eps * normal_axis, -normal_axis)
    back, _ = raycast(geometry.surfaces, means - eps * normal_axis, normal_axis)
    # The centre is on a surface and the thin axis is its normal (seen from one side at least: the sphere
    # resting on a box touches it).
    assert bool((torch.minimum((front - eps).abs(), (back - eps).abs()) < 1e-5).all())


def test_artefacts_have_the_configured_counts_and_shapes(geometry):
    config = geometry.preset.artefacts
    counts = torch.bincount(geometry.labels.long(), minlength=len(KINDS)).tolist()
    n = counts[0]
    expected = [config.large, config.needles, config.duplicates, config.floaters, config.haze]
    assert counts[1:] == [round(f * n) for f in expected]
    scales, opacities = geometry.gaussians.scales.double(), geometry.gaussians.opacities.double()
    spacing = geometry.spacing
    by_kind = {kind: geometry.labels == i for i, kind in enumerate(KINDS)}
    assert float(scales[by_kind["large"]].max(dim=1).values.min()) >= 0.99 * config.large_size[0] * spacing
    needle = scales[by_kind["needle"]]
    assert bool((needle[:, 0] >= 0.99 * config.needle_length[0] * spacing).all())
    assert bool((needle[:, 0] >= 6 * needle[:, 1]).all())  # elongated
    assert float(opacities[by_kind["haze"]].max()) <= 0.04 + 1e-6
    assert float(scales[by_kind["haze"]].max(dim=1).values.min()) >= config.haze_size[0] / 3 * 0.99
    # Every duplicate overlaps a surface splat: within 0.3 * sqrt(2) spacings of one.
    duplicates = geometry.gaussians.means[by_kind["duplicate"]][:300].double()
    nearest = torch.cdist(duplicates, geometry.gaussians.means[by_kind["surface"]].double()).min(dim=1).values
    assert float(nearest.max()) <= 0.3 * math.sqrt(2) * spacing * 1.01


def test_no_artefacts_leaves_only_surface_splats():
    scene = make_scene("tiny", seed=0, render=False, artefacts=False, num_gaussians=3000)
    assert bool((scene.labels == 0).all())
    assert len(scene.gaussians) == len(surface_gaussians(3000, seed=0, preset="tiny", artefacts=False))


def test_surface_gaussians_are_make_scene_gaussians():
    cheap = surface_gaussians(5000, seed=3, preset="tiny")
    full = make_scene("tiny", seed=3, num_gaussians=5000, render=False).gaussians
    for field in dataclasses.fields(Gaussians):
        assert torch.equal(getattr(cheap, field.name), getattr(full, field.name)), field.name


def test_texture_images_go_on_the_posters(tmp_path):
    colour = (40, 110, 200)
    photo = tmp_path / "flat.png"
    cv2.imwrite(str(photo), np.full((60, 80, 3), colour[::-1], dtype=np.uint8))
    (texture,) = load_texture_images([photo])
    assert texture.shape == (3, 60, 80)
    layout = room_layout(torch.Generator().manual_seed(0), (3.0, 2.5, 2.2), 1, 0)
    surfaces = texture_surfaces(layout.surfaces, 0.05, torch.Generator().manual_seed(1), [texture])
    posters = [s for s in surfaces if s.style == "poster"]
    assert len(posters) == 4
    target = torch.tensor(colour, dtype=torch.float32)[:, None, None] / 255
    for poster in posters:
        assert torch.allclose(poster.texture, target.expand_as(poster.texture), atol=1e-5)
    procedural = [s for i, s in enumerate(surfaces) if s.style != "poster" and i % 3 != 0]
    assert all(float(s.texture.std()) > 0.02 for s in procedural)


@pytest.mark.skipif(not LUND_IMAGE.is_file(), reason=f"{LUND_IMAGE} is absent")
def test_real_photo_textures_load():
    (texture,) = load_texture_images([LUND_IMAGE], max_size=512)
    assert texture.shape[0] == 3 and max(texture.shape[1:]) == 512
    assert 0.05 < float(texture.mean()) < 0.95 and float(texture.std()) > 0.05


def test_blur_and_degrade_against_closed_forms():
    impulse = torch.zeros(3, 41, 41)
    impulse[:, 20, 20] = 1.0
    blurred = gaussian_blur(impulse, 2.0)
    x = torch.arange(41, dtype=torch.float32) - 20
    assert float(blurred[0].sum()) == pytest.approx(1.0, abs=1e-5)
    assert float((blurred[0].sum(0) * x * x).sum()) == pytest.approx(4.0, rel=2e-3)  # variance sigma^2
    grey = torch.full((3, 16, 16), 0.5)
    gains = [
        float(degrade(grey, torch.Generator().manual_seed(s), 0.0, 0.0, (0.8, 1.2)).mean()) / 0.5 for s in range(20)
    ]
    assert 0.8 <= min(gains) < 0.9 and 1.1 < max(gains) <= 1.2
    noisy = degrade(grey, torch.Generator().manual_seed(0), 0.02, 0.0, (1.0, 1.0))
    assert float((noisy - grey).std()) == pytest.approx(0.02, rel=0.1)


# ---- cameras ----


def test_queries_are_novel_and_close_queries_are_close(geometry):
    train = np.stack([v.camera_center for v in geometry.train_views])
    kinds = geometry.query_kinds
    assert kinds == ["between", "away", "close", "between"]
    for view in geometry.query_views:
        assert np.linalg.norm(train - view.camera_center, axis=1).min() >= 0.05
    median_depth = {
        v.name: float(geometry.depth(v, step=4).median()) for v in geometry.train_views + geometry.query_views
    }
    closest_train = min(median_depth[v.name] for v in geometry.train_views)
    close = [v for v, kind in zip(geometry.query_views, kinds, strict=True) if kind == "close"]
    assert all(median_depth[v.name] < 0.6 * closest_train for v in close)
    assert all(NEAR < median_depth[v.name] < 10 for v in geometry.query_views)


def test_training_views_see_the_room_from_several_sides(geometry):
    K = torch.as_tensor(geometry.train_views[0].K)
    poses = torch.stack([torch.as_tensor(v.cam_from_world) for v in geometry.train_views])
    generator = torch.Generator().manual_seed(0)
    for index, at_least in ((0, 0.15), (2, 0.4), (3, 0.4), (4, 0.4), (5, 0.4)):  # the floor, the four walls
        points = geometry.surfaces[index].random_samples(400, generator).points
        seen = visible(geometry.surfaces, points, K, poses, geometry.preset.width, geometry.preset.height).sum(0)
        assert float((seen >= 2).float().mean()) > at_least
    # and the points3D are seen by at least two training views
    seen = visible(
        geometry.surfaces, torch.as_tensor(geometry.points_xyz), K, poses, geometry.preset.width, geometry.preset.height
    ).sum(0)
    assert bool((seen >= 2).all()) and len(geometry.points_xyz) > 0.7 * geometry.preset.num_points3d


def test_bad_settings_raise():
    with pytest.raises(InvalidConfigError, match="unknown synthetic preset"):
        get_preset("kitchen")
    with pytest.raises(InvalidConfigError, match="num_train"):
        make_scene("tiny", num_train=1, render=False)
    with pytest.raises(InvalidConfigError, match="size"):
        make_scene("tiny", size=(8, 8), render=False)
    with pytest.raises(InvalidConfigError, match="render=True"):
        write_scene(make_scene("tiny", num_gaussians=2000, num_train=2, num_query=1, render=False), "unused")


# ---- written files ----


def file_hashes(root: Path) -> dict[str, str]:
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    scene = make_scene("tiny", seed=0, **SMALL)
    root = write_scene(scene, tmp_path_factory.mktemp("synthetic") / "scene")
    return scene, root


def test_written_files_load_with_pycolmap_and_the_adapters(written):
    scene, root = written
    sparse = pycolmap.Reconstruction(str(root / "sparse"))
    gt = pycolmap.Reconstruction(str(root / "gt"))
    assert sparse.num_images() == len(scene.train_views) and gt.num_images() == len(scene.train_views) + 3
    assert sparse.num_points3D() == gt.num_points3D() == len(scene.points_xyz) > 100
    K = scene.train_views[0].K
    for camera in sparse.cameras.values():
        assert camera.model_name == "PINHOLE" and (camera.width, camera.height) == SMALL["size"]
        assert list(camera.params) == pytest.approx([K[0, 0], K[1, 1], 80.0, 60.0])
    for image in gt.images.values():
        view = next(v for v in scene.train_views + scene.query_views if v.name == image.name)
        assert np.allclose(image.cam_from_world().matrix(), view.cam_from_world[:3], atol=1e-12)
    xyz = np.stack([p.xyz for p in sparse.points3D.values()])
    assert np.allclose(np.sort(xyz, axis=0), np.sort(scene.points_xyz, axis=0))

    views = load_views(root / "sparse", root / "images")
    assert sorted(v.name for v in views) == [v.name for v in scene.train_views]
    queries = read_query_list(root / "queries_with_intrinsics.txt")
    assert [name for name, _ in queries] == [v.name for v in scene.query_views]
    assert all(
        cam.model_name == "PINHOLE" and list(cam.params) == pytest.approx([K[0, 0], K[1, 1], 80, 60])
        for _, cam in queries
    )
    truth = read_results(root / "queries_gt.txt")
    for view in scene.query_views:
        assert np.allclose(truth[view.name], view.cam_from_world, atol=1e-12)
    gaussians = read_ply(root / "gaussians.ply")
    for field in dataclasses.fields(Gaussians):
        assert torch.allclose(getattr(gaussians, field.name), getattr(scene.gaussians, field.name)), field.name
    for view, image in zip(scene.query_views, scene.query_images, strict=True):
        png = cv2.imread(str(root / "images" / view.name))[..., ::-1]
        assert png.shape == (120, 160, 3)
        assert np.abs(png / 255.0 - image.permute(1, 2, 0).numpy()).max() <= 0.5 / 255 + 1e-6


def render_depth(gaussians: Gaussians, view) -> tuple[torch.Tensor, torch.Tensor]:
    """Alpha-normalised depth of each pixel rendered by the project's rasterizer (colour = camera depth)."""
    from gsff_plugin.raster import render

    R = torch.as_tensor(view.cam_from_world[:3, :3], dtype=torch.float32)
    t = torch.as_tensor(view.cam_from_world[:3, 3], dtype=torch.float32)
    z_max = 10.0
    z = (gaussians.means @ R.T + t)[:, 2:3]
    sh = (((z / z_max).clamp(0, 1) - 0.5) / SH_C0).expand(-1, 3)[:, None, :].contiguous()
    coloured = Gaussians(gaussians.means, gaussians.quats, gaussians.log_scales, gaussians.opacity_logits, sh)
    rgb, alpha = render(coloured, view.K, view.cam_from_world, view.width, view.height)
    return rgb[0].double() / alpha.double().clamp_min(1e-6) * z_max, alpha


def project(K: np.ndarray, pose: np.ndarray, xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    cam = xyz @ pose[:3, :3].T + pose[:3, 3]
    return cam[:, :2] / cam[:, 2:] * K[[0, 1], [0, 1]] + K[[0, 1], [2, 2]], cam[:, 2]


def test_ground_truth_poses_reproject_points3d_onto_the_rendered_surfaces(written):
    """points3D (read back from sparse/) through the gt/ poses land on the rendered surface at their depth
    (the scene's surface splats rendered with colour = depth), with their colour in the training images
    (PNG files, artefacts included), in every view where no surface hides them."""
    scene, root = written
    gt = pycolmap.Reconstruction(str(root / "gt"))
    xyz = np.stack([p.xyz for p in gt.points3D.values()])
    rgb = np.stack([p.color for p in gt.points3D.values()]) / 255.0
    K = scene.train_views[0].K
    splats = scene.gaussians[scene.labels == KINDS.index("surface")]
    depth_errors, colour_errors = [], []
    for image in gt.images.values():
        view = next(v for v in scene.train_views + scene.query_views if v.name == image.name)
        pose = np.eye(4)
        pose[:3] = image.cam_from_world().matrix()
        seen = visible(
            scene.surfaces,
            torch.as_tensor(xyz),
            torch.as_tensor(K),
            torch.as_tensor(pose)[None],
            view.width,
            view.height,
        )[0].numpy()
        uv, z = project(K, pose, xyz[seen])
        depth, _ = render_depth(splats, view)
        px = np.floor(uv).astype(int)
        depth_errors.append(np.abs(depth.numpy()[px[:, 1], px[:, 0]] / z - 1))
        if view.name.startswith("train/"):  # queries are degraded on purpose
            png = cv2.imread(str(root / "images" / view.name))[..., ::-1] / 255.0
            colour_errors.append(np.abs(png[px[:, 1], px[:, 0]] - rgb[seen]).mean(axis=1))
    depth_errors, colour_errors = np.concatenate(depth_errors), np.concatenate(colour_errors)
    assert len(depth_errors) > 500
    assert np.median(depth_errors) < 0.015 and np.mean(depth_errors < 0.03) > 0.8
    assert np.median(colour_errors) < 0.07
    # Control: the same points through a pose moved 10 cm sideways (about 7 pixels) land on other colours.
    poses = torch.stack([torch.as_tensor(v.cam_from_world) for v in scene.train_views])
    seen_by = visible(scene.surfaces, torch.as_tensor(xyz), torch.as_tensor(K), poses, 160, 120).numpy()
    best = int(seen_by.sum(axis=1).argmax())
    view, seen = scene.train_views[best], seen_by[best]
    moved = view.cam_from_world.copy()
    moved[0, 3] += 0.10
    uv, _ = project(K, moved, xyz[seen])
    inside = (uv[:, 0] >= 0) & (uv[:, 0] < view.width) & (uv[:, 1] >= 0) & (uv[:, 1] < view.height)
    px = np.floor(uv[inside]).astype(int)
    png = cv2.imread(str(root / "images" / view.name))[..., ::-1] / 255.0
    shifted_errors = np.abs(png[px[:, 1], px[:, 0]] - rgb[seen][inside]).mean(axis=1)
    assert len(shifted_errors) > 100 and np.median(shifted_errors) > 1.5 * np.median(colour_errors)


def test_clean_splats_render_the_analytic_depth():
    scene = make_scene("tiny", seed=1, render=False, artefacts=False, num_train=4, num_query=1, size=(160, 120))
    for view in scene.train_views[:2]:
        depth, alpha = render_depth(scene.gaussians, view)
        truth = scene.depth(view)
        relative = (depth - truth).abs() / truth
        assert float(alpha.median()) > 0.99  # opaque surfaces, no holes
        assert float(relative.median()) < 0.01 and float((relative < 0.03).double().mean()) > 0.95


def test_same_seed_same_files_other_seed_other_files(tmp_path):
    small = {"num_train": 2, "num_query": 1, "size": (64, 48), "num_gaussians": 3000}
    first = write_scene(make_scene("tiny", seed=5, **small), tmp_path / "a")
    assert (
        main(
            [
                "synth",
                "--out",
                str(tmp_path / "b"),
                "--seed",
                "5",
                "--num-train",
                "2",
                "--num-query",
                "1",
                "--size",
                "64",
                "48",
                "--num-gaussians",
                "3000",
            ]
        )
        == 0
    )
    hashes = file_hashes(first)
    assert {
        "sparse/points3D.bin",
        "gt/images.bin",
        "gaussians.ply",
        "images/train/0001.png",
        "images/query/0000.png",
        "queries_with_intrinsics.txt",
        "queries_gt.txt",
    } <= set(hashes)
    assert file_hashes(tmp_path / "b") == hashes
    other = file_hashes(write_scene(make_scene("tiny", seed=6, **small), tmp_path / "c"))
    assert other.keys() == hashes.keys()
    assert all(other[name] != hashes[name] for name in ("gaussians.ply", "images/train/0000.png", "queries_gt.txt"))
    # An existing folder is an error for the CLI (exit code 2) unless --overwrite.
    assert (
        main(
            [
                "synth",
                "--out",
                str(first),
                "--num-train",
                "2",
                "--num-query",
                "1",
                "--size",
                "64",
                "48",
                "--num-gaussians",
                "3000",
            ]
        )
        == 2
    )


SYNTH_SMALL = ["--num-train", "2", "--num-query", "1", "--size", "64", "48", "--num-gaussians", "3000"]


@pytest.mark.parametrize("kind", ["file", "folder"])
def test_synth_overwrite_replaces_only_an_earlier_scene(tmp_path, monkeypatch, kind):
    import gsff_plugin.synthetic as synthetic

    def no_render(*args, **kwargs):
        raise AssertionError("the scene was made before the output was checked")

    out = tmp_path / "out"
    if kind == "file":
        out.write_text("the user's notes")
    else:
        out.mkdir()
        (out / "notes.txt").write_text("the user's notes")
    monkeypatch.setattr(synthetic, "make_scene", no_render)
    assert main(["synth", "--out", str(out), "--overwrite", *SYNTH_SMALL]) == 2
    assert (out if kind == "file" else out / "notes.txt").read_text() == "the user's notes"
    with pytest.raises(OutputExistsError, match="not a synthetic scene folder"):
        write_scene(make_scene("tiny", num_train=2, num_query=1, size=(64, 48), num_gaussians=3000), out,
                    overwrite=True)
    assert (out if kind == "file" else out / "notes.txt").read_text() == "the user's notes"


@pytest.mark.skipif(torch.cuda.is_available(), reason="needs a machine without a GPU")
def test_synth_with_cuda_but_no_gpu_stops_before_rendering(tmp_path, monkeypatch):
    import gsff_plugin.synthetic as synthetic

    def no_render(*args, **kwargs):
        raise AssertionError("the scene was made before the device was checked")

    monkeypatch.setattr(synthetic, "make_scene", no_render)
    assert main(["synth", "--out", str(tmp_path / "s"), "--device", "cuda", *SYNTH_SMALL]) == 2
    assert not (tmp_path / "s").exists()


def test_presets_have_their_scales():
    indoor, outdoor, tiny = get_preset("indoor"), get_preset("outdoor"), get_preset("tiny")
    assert 3 <= indoor.extent[0] <= 6 and indoor.extent[2] == pytest.approx(2.5)  # a room, metres
    assert outdoor.extent[0] >= 20 and outdoor.extent[1] >= 10  # a façade, tens of metres
    assert 20_000 <= tiny.num_gaussians <= 40_000 and (tiny.width, tiny.height) == (320, 240)
    assert tiny.num_train <= 16 and tiny.num_query <= 6
    assert isinstance(indoor.artefacts, ArtefactConfig)


# ---- features (slow): enough texture for learned features, matches agree with the ground truth ----


@pytest.mark.slow
def test_aliked_matches_between_training_views_agree_with_the_ground_truth():
    from gsff_plugin.features import get_extractor

    scene = make_scene("tiny", seed=0, num_query=1)
    extractor = get_extractor("aliked-n16", "cpu")
    for i in (0, 5):
        a, b = scene.train_views[i], scene.train_views[i + 1]
        ka = extractor.detect(scene.train_images[i], 1024)
        kb = extractor.detect(scene.train_images[i + 1], 1024)
        similarity = ka.descriptors @ kb.descriptors.T
        ab, ba = similarity.argmax(1), similarity.argmax(0)
        mutual = ba[ab] == torch.arange(len(ab))
        pa, pb = ka.points[mutual].double(), kb.points[ab[mutual]].double()
        # Lift a's keypoints with the analytic depth and project them into b with the ground-truth poses.
        depth = scene.depth(a)
        z = depth[pa[:, 1].long(), pa[:, 0].long()]
        rays = (
            torch.cat([pa, torch.ones(len(pa), 1, dtype=torch.float64)], 1) @ torch.linalg.inv(torch.as_tensor(a.K)).T
        )
        pose_a = torch.as_tensor(a.cam_from_world)
        world = (rays * z[:, None] - pose_a[:3, 3]) @ pose_a[:3, :3]
        uv, _ = project(b.K, b.cam_from_world, world.numpy())
        error = np.linalg.norm(uv - pb.numpy(), axis=1)
        # Many correct matches (plain mutual nearest neighbours, no RANSAC) near the ground truth. Rendered
        # textures move by up to about one splat std with the view (depth-sorted compositing of coplanar
        # splats, as in any 3DGS): about 3 px here, so the matches are not sub-pixel.
        assert int(mutual.sum()) > 150 and int((error < 5).sum()) > 150
        assert np.median(error[error < 10]) < 4.0
