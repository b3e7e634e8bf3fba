"""gsff_plugin.raster (torch backend) against the float64 sequential oracle in gsff_plugin/raster/reference.py."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from gsff_plugin.errors import InvalidConfigError, InvalidViewError
from gsff_plugin.gaussians import Gaussians, matrix_to_quaternion
from gsff_plugin.raster import gaussian_shapes, project, projection, render, view_max_weights
from gsff_plugin.raster import weights as raster_weights
from gsff_plugin.raster.reference import oracle_project, oracle_rasterize
from gsff_plugin.raster.render import sh_colors


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    """One torch thread: on a shared 2-core machine OpenMP waits make two threads far slower."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


WIDTH, HEIGHT = 40, 30
K = np.array([[38.0, 0.0, 19.3], [0.0, 41.0, 15.6], [0.0, 0.0, 1.0]])  # off-centre principal point
SMALL_BUDGET = 4 * 256  # chunks of 4 entries, one tile per step: many steps and rounds


def look_at(eye, target) -> np.ndarray:
    """cam_from_world of a camera at ``eye`` looking at ``target`` (y down)."""
    forward = np.asarray(target, float) - eye
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, [0.0, -1.0, 0.0])
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    R = np.stack([right, down, forward])
    pose = np.eye(4)
    pose[:3, :3], pose[:3, 3] = R, -R @ np.asarray(eye, float)
    return pose


POSE = look_at(np.array([0.3, -0.2, -0.5]), np.array([0.0, 0.1, 4.0]))


def make(means, log_scales, quats=None, logits=None, seed=0) -> Gaussians:
    rng = np.random.default_rng(seed)
    n = len(means)
    quats = rng.normal(size=(n, 4)) if quats is None else quats
    logits = rng.normal(1.0, 2.0, size=n) if logits is None else logits
    return Gaussians(
        means=torch.tensor(means, dtype=torch.float32),
        quats=torch.tensor(quats, dtype=torch.float32),
        log_scales=torch.tensor(log_scales, dtype=torch.float32),
        opacity_logits=torch.tensor(logits, dtype=torch.float32),
        sh=torch.tensor(rng.normal(0, 1.2, size=(n, 1, 3)), dtype=torch.float32),
    )


def random_scene(n=3000, seed=1) -> Gaussians:
    rng = np.random.default_rng(seed)
    means = rng.uniform([-3, -2.5, 0.0], [3, 2.5, 8.0], size=(n, 3))
    return make(means, rng.normal(-2.5, 0.8, size=(n, 3)), seed=seed)


def surface_scene(side=55, seed=2, layers=1) -> Gaussians:
    """Flat, opaque Gaussians on jittered grids (side^2 each) tiling ``layers`` parallel tilted planes 0.6
    apart; the first fills the view, so the ones behind it are hidden (surface-like)."""
    rng = np.random.default_rng(seed)
    grid = np.stack(np.meshgrid(np.linspace(-4, 4, side), np.linspace(-4, 4, side)), -1).reshape(-1, 2)
    grid = np.tile(grid, (layers, 1))
    uv = grid + rng.normal(0, 0.02, grid.shape)
    n = len(uv)
    depth = np.repeat(0.6 * np.arange(layers), side * side)[:, None] + rng.normal(0, 0.01, (n, 1))
    normal = np.array([0.2, -0.3, 1.0])
    normal /= np.linalg.norm(normal)
    e1 = np.cross(normal, [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(normal, e1)
    means = np.array([0.0, 0.0, 4.0]) + uv[:, :1] * e1 + uv[:, 1:] * e2 + depth * normal
    R = np.stack([e1, e2, normal], axis=1)  # columns: the Gaussian's axes, thin along the normal
    quat = matrix_to_quaternion(torch.tensor(R)[None]).numpy()[0]
    log_scales = np.log(np.c_[rng.uniform(0.08, 0.18, (n, 2)), np.full((n, 1), 1e-3)])
    return make(means, log_scales, np.tile(quat, (n, 1)), rng.normal(2.0, 1.0, n), seed=seed)


def check_against_oracle(gaussians, pose=POSE, tau=0.1, budget=None, **kwargs):
    extra = {} if budget is None else {"budget": budget}
    hits = view_max_weights(gaussians, K, pose, WIDTH, HEIGHT, tau=tau, backend="torch", **extra)
    expected = oracle_rasterize(gaussians, K, pose, WIDTH, HEIGHT, tau=tau)["hits"]
    ids = sorted(expected)
    assert hits.gaussian_ids.tolist() == ids
    assert hits.pixels.tolist() == [expected[i][1] for i in ids]
    np.testing.assert_allclose(hits.weights.numpy(), [expected[i][0] for i in ids], rtol=0, atol=1e-6)
    assert hits.gaussian_ids.dtype == torch.int64 and hits.pixels.dtype == torch.int64
    assert hits.weights.dtype == torch.float32
    return hits


def test_projection_matches_oracle():
    gaussians = random_scene(800)
    projected = project(gaussians, K, POSE, WIDTH, HEIGHT)
    expected = oracle_project(gaussians, K, POSE, WIDTH, HEIGHT)
    valid = expected["valid"]
    assert projected.valid.numpy().tolist() == valid.tolist()
    assert 100 < valid.sum() < 800  # some culled: behind the camera or off-screen
    np.testing.assert_allclose(projected.means2d.numpy()[valid], expected["means2d"][valid], rtol=1e-12)
    np.testing.assert_allclose(projected.depths.numpy()[valid], expected["depth"][valid], rtol=1e-12)
    np.testing.assert_allclose(projected.conics.numpy()[valid], expected["conic"][valid], rtol=1e-6)
    assert projected.radii.numpy()[valid].tolist() == expected["radius"][valid].tolist()
    rects = projected.tile_rects(WIDTH, HEIGHT).numpy()
    assert rects[valid].tolist() == expected["rect"][valid].tolist()


def test_jacobian_clamp_outside_the_field_of_view():
    """A big Gaussian far left of the view: the clamp changes its covariance (and the oracle agrees)."""
    gaussians = make([[-6.0, 0.0, 2.0]], [[np.log(2.0)] * 3], [[1.0, 0, 0, 0]], [0.0])
    pose = np.eye(4)
    projected = project(gaussians, K, pose, WIDTH, HEIGHT)
    expected = oracle_project(gaussians, K, pose, WIDTH, HEIGHT)
    assert projected.valid.item() and expected["valid"][0]
    np.testing.assert_allclose(projected.conics.numpy()[0], expected["conic"][0], rtol=1e-6)
    # Without the clamp (x/z = -3 instead of -1.3 cx / fx) the x variance would be far larger.
    fx, z, s = K[0, 0], 2.0, 2.0
    unclamped_var_x = (fx / z) ** 2 * s**2 * (1 + 9.0) + 0.3
    a, b, c = expected["conic"][0]
    assert c / (a * c - b * b) < 0.5 * unclamped_var_x


@pytest.mark.parametrize("budget", [None, SMALL_BUDGET])
def test_random_scene_matches_oracle(budget):
    hits = check_against_oracle(random_scene(), budget=budget)
    assert len(hits) > 40


def test_surface_scene_matches_oracle():
    hits = check_against_oracle(surface_scene(layers=3), budget=SMALL_BUDGET)
    assert len(hits) > 300
    # The early stop did its job: the planes behind the first are not composited.
    assert hits.stats["elements"] < 0.5 * hits.stats["pairs"] * 256


def test_small_tau_keeps_the_inria_pixel_stop():
    """tau = 0.002 is below 0.0099, where the T < 1e-4 stop can drop a weight: it must match the oracle."""
    scene = surface_scene(40, seed=5)
    check_against_oracle(scene, tau=0.002, budget=SMALL_BUDGET)


def test_behind_camera_near_plane_and_border():
    rng = np.random.default_rng(3)
    n = 1200
    # Depths around the near plane (0.2) and behind the camera, and centres around / outside the border.
    depth = rng.uniform(-1.0, 1.5, n)
    u = rng.uniform(-0.3, 1.3, n) * WIDTH
    v = rng.uniform(-0.3, 1.3, n) * HEIGHT
    means_cam = np.c_[(u - K[0, 2]) / K[0, 0] * np.abs(depth), (v - K[1, 2]) / K[1, 1] * np.abs(depth), depth]
    means = (means_cam - POSE[:3, 3]) @ POSE[:3, :3]  # world = R^T (cam - t)
    gaussians = make(means, rng.normal(-3.5, 0.6, (n, 3)), seed=3)
    hits = check_against_oracle(gaussians)
    assert len(hits) > 20
    projected = project(gaussians, K, POSE, WIDTH, HEIGHT)
    depths_cam = (gaussians.means.double().numpy() @ POSE[:3, :3].T + POSE[:3, 3])[:, 2]
    assert not projected.valid.numpy()[depths_cam <= 0.2].any()


def test_huge_and_tiny_gaussians():
    rng = np.random.default_rng(4)
    n = 600
    means = rng.uniform([-2, -1.5, 1.0], [2, 1.5, 6.0], size=(n, 3))
    huge = rng.uniform(size=(n, 1)) < 0.05
    log_scales = np.where(huge, rng.uniform(0.0, 1.5, (n, 3)), rng.uniform(-12, -8, (n, 3)))
    logits = np.where(huge[:, 0], rng.normal(-2.0, 1.0, n), rng.normal(3.0, 1.0, n))
    gaussians = make(means, log_scales, logits=logits, seed=4)
    hits = check_against_oracle(gaussians, budget=SMALL_BUDGET)
    hit_huge = huge[hits.gaussian_ids.numpy(), 0]
    assert hit_huge.any() and (~hit_huge).sum() > 20  # tiny ones hit too (through the 0.3 px^2 low-pass)


def test_opacity_clamp_plateau_ties_to_smallest_pixel():
    """Opaque, huge Gaussians: alpha = 0.99 over whole tiles, so max weights tie; smallest pixel wins."""
    means = np.array([[0.0, 0.0, 3.0], [-0.8, 0.5, 5.0], [0.9, -0.4, 6.0]])
    log_scales = np.log([[40.0, 40.0, 40.0], [0.9, 0.6, 0.9], [0.8, 0.8, 0.8]])
    quats = np.array([[1.0, 0, 0, 0], [0.9, 0.1, 0.3, 0.2], [1.0, 0, 0, 0]])
    # Behind the clamped first one, opacities < 0.99 keep T (1 - alpha) clear of the 1e-4 stop.
    gaussians = make(means, log_scales, quats, [12.0, 2.0, 2.0])
    pose = np.eye(4)
    hits = check_against_oracle(gaussians, pose=pose)
    # The first covers the whole image at alpha 0.99 (weight 0.99 everywhere): pixel 0 wins.
    assert hits.gaussian_ids.tolist() == [0]
    assert hits.pixels.tolist() == [0]
    assert hits.weights.item() == pytest.approx(0.99, abs=1e-7)
    # Behind it nothing reaches tau = 0.1, but with tau = 0.005 the second layer (weights < 0.0099) appears.
    low = check_against_oracle(gaussians, pose=pose, tau=0.005)
    assert low.gaussian_ids.tolist() == [0, 1, 2]


def test_plateau_inside_the_image_ties_to_its_first_pixel():
    """A clamped plateau strictly inside the image: the argmax is its top-left-most (smallest index) pixel."""
    gaussians = make([[0.0, 0.0, 4.0]], [[np.log(1.5)] * 3], [[1.0, 0, 0, 0]], [15.0])
    pose = np.eye(4)
    hits = check_against_oracle(gaussians, pose=pose)
    oracle = oracle_rasterize(gaussians, K, pose, WIDTH, HEIGHT)
    plateau = np.flatnonzero(oracle["alpha"].reshape(-1) == 0.99)
    assert plateau.size > 10 and plateau.min() > 0
    assert hits.pixels.tolist() == [plateau.min()]


def test_render_matches_oracle_colour_and_alpha():
    gaussians = random_scene(2000, seed=7)
    background = (0.2, 0.5, 0.9)
    rgb, alpha = render(gaussians, K, POSE, WIDTH, HEIGHT, background=background, budget=SMALL_BUDGET)
    expected = oracle_rasterize(gaussians, K, POSE, WIDTH, HEIGHT, background=background)
    assert rgb.shape == (3, HEIGHT, WIDTH) and alpha.shape == (HEIGHT, WIDTH) and rgb.dtype == torch.float32
    # float32 sums of up to a few hundred contributions per pixel against float64
    np.testing.assert_allclose(rgb.numpy(), expected["rgb"], rtol=0, atol=3e-5)
    np.testing.assert_allclose(alpha.numpy(), expected["alpha"], rtol=0, atol=3e-5)
    assert 0.2 < alpha.mean() < 0.99  # neither empty nor saturated: the check means something


def test_render_surface_runs_to_the_pixel_stop():
    gaussians = surface_scene(40, seed=8, layers=2)
    rgb, alpha = render(gaussians, K, POSE, WIDTH, HEIGHT)
    expected = oracle_rasterize(gaussians, K, POSE, WIDTH, HEIGHT)
    np.testing.assert_allclose(rgb.numpy(), expected["rgb"], rtol=0, atol=3e-5)
    np.testing.assert_allclose(alpha.numpy(), expected["alpha"], rtol=0, atol=3e-5)
    assert expected["stopped"].mean() > 0.1  # many pixels reached the T < 1e-4 stop


def test_nan_rows_and_zero_quaternions_are_skipped_not_fatal():
    gaussians = random_scene(500, seed=9)
    clean = view_max_weights(gaussians, K, POSE, WIDTH, HEIGHT, backend="torch")
    broken = random_scene(500, seed=9)
    bad = torch.arange(0, 500, 7)
    keep = torch.ones(500, dtype=torch.bool)
    keep[bad] = False
    broken.means[bad[0::4]] = float("nan")
    broken.quats[bad[1::4]] = 0.0
    broken.opacity_logits[bad[2::4]] = float("nan")
    broken.log_scales[bad[3::4]] = float("nan")
    hits = view_max_weights(broken, K, POSE, WIDTH, HEIGHT, backend="torch")
    expected = view_max_weights(gaussians[keep], K, POSE, WIDTH, HEIGHT, backend="torch")
    assert hits.gaussian_ids.tolist() == torch.nonzero(keep).squeeze(1)[expected.gaussian_ids].tolist()
    assert torch.equal(hits.weights, expected.weights) and torch.equal(hits.pixels, expected.pixels)
    assert len(clean) > 0


def test_empty_sets_and_views_that_see_nothing():
    empty = random_scene(10)[torch.zeros(10, dtype=torch.bool)]
    hits = view_max_weights(empty, K, POSE, WIDTH, HEIGHT)
    assert len(hits) == 0 and hits.pixels.dtype == torch.int64 and hits.weights.dtype == torch.float32
    rgb, alpha = render(empty, K, POSE, WIDTH, HEIGHT, background=(1.0, 0.0, 0.5))
    assert torch.equal(alpha, torch.zeros(HEIGHT, WIDTH))
    assert torch.equal(rgb[:, 3, 4], torch.tensor([1.0, 0.0, 0.5]))
    away = look_at(np.array([0.3, -0.2, -0.5]), np.array([0.3, -0.2, -5.0]))  # the scene is behind it
    assert len(view_max_weights(random_scene(300), K, away, WIDTH, HEIGHT)) == 0
    degenerate = make([[0.0, 0.0, 3.0]], [[-40.0, -40.0, -40.0]], [[1.0, 0, 0, 0]], [5.0])
    point = view_max_weights(degenerate, K, np.eye(4), WIDTH, HEIGHT)  # zero extent: the low-pass 0.3 px^2
    assert point.pixels.tolist() == [15 * WIDTH + 19] and point.weights.item() > 0.5


@pytest.mark.parametrize(
    ("K_bad", "pose_bad", "size"),
    [
        (K, np.full((4, 4), np.nan), (WIDTH, HEIGHT)),
        (np.array([[38.0, 0.5, 19.0], [0, 41.0, 15.0], [0, 0, 1]]), np.eye(4), (WIDTH, HEIGHT)),
        (np.diag([-1.0, 1.0, 1.0]), np.eye(4), (WIDTH, HEIGHT)),
        (K, np.diag([1.0, 1.0, 2.0, 1.0]), (WIDTH, HEIGHT)),
        (K, np.eye(4), (0, HEIGHT)),
    ],
)
def test_bad_views_raise_clear_errors(K_bad, pose_bad, size):
    with pytest.raises(InvalidViewError):
        view_max_weights(random_scene(20), K_bad, pose_bad, *size)


def test_bad_settings_raise_clear_errors():
    with pytest.raises(InvalidConfigError, match="tau"):
        view_max_weights(random_scene(20), K, POSE, WIDTH, HEIGHT, tau=0.0)
    with pytest.raises(InvalidConfigError, match="backend"):
        view_max_weights(random_scene(20), K, POSE, WIDTH, HEIGHT, backend="cuda")
    with pytest.raises(InvalidConfigError, match="sh_degree"):
        render(random_scene(20), K, POSE, WIDTH, HEIGHT, sh_degree=2)


def test_torch_pose_and_intrinsics_give_the_same_hits():
    gaussians = random_scene(500, seed=11)
    a = view_max_weights(gaussians, K, POSE, WIDTH, HEIGHT)
    b = view_max_weights(gaussians, torch.tensor(K), torch.tensor(POSE), WIDTH, HEIGHT)
    assert torch.equal(a.gaussian_ids, b.gaussian_ids) and torch.equal(a.pixels, b.pixels)


def test_kept_shapes_give_the_projection_bit_for_bit(monkeypatch):
    """``gaussian_shapes`` kept across views (as ``aggregate_weights`` does) gives every output of ``project`` to
    the bit, over many chunks (a small ``PROJECTION_CHUNK``), in views that see different subsets."""
    monkeypatch.setattr(projection, "PROJECTION_CHUNK", 256)
    gaussians = random_scene(3000, seed=41)
    shapes = gaussian_shapes(gaussians)
    poses = [POSE, look_at(np.array([2.0, -1.0, -3.0]), np.array([0.5, 0.0, 4.0]))]
    for pose in poses:
        plain, kept = project(gaussians, K, pose, WIDTH, HEIGHT), project(gaussians, K, pose, WIDTH, HEIGHT, shapes)
        assert 100 < int(plain.valid.sum()) < 3000
        for name in ("means2d", "depths", "conics", "radii", "valid"):
            assert torch.equal(getattr(plain, name), getattr(kept, name)), name
    assert not torch.equal(project(gaussians, K, poses[0], WIDTH, HEIGHT).valid,
                           project(gaussians, K, poses[1], WIDTH, HEIGHT).valid)


@pytest.mark.parametrize("block", [1, 2, 8, 16])
def test_every_block_size_matches_oracle(monkeypatch, block):
    """Block lists are Inria's tile lists split by block: any block size gives the oracle's hits."""
    monkeypatch.setattr(raster_weights, "TORCH_BLOCK", block)
    check_against_oracle(random_scene(1500, seed=31), budget=SMALL_BUDGET)
    check_against_oracle(surface_scene(35, seed=32, layers=2))


def test_sh_colours_closed_form():
    """Degree-1 SH along the axes: colour = 0.5 + C0 dc + C1 (-y s1 + z s2 - x s3), clamped to [0, 1]."""
    sh = torch.zeros(3, 4, 3)
    sh[:, 0] = 0.3
    sh[:, 1, 0], sh[:, 2, 1], sh[:, 3, 2] = 0.4, -0.5, 0.6
    directions = torch.tensor([[1.0, 0, 0], [0, 2.0, 0], [0, 0, -3.0]], dtype=torch.float64)
    colors = sh_colors(sh, directions, 1)
    c0, c1 = 0.28209479177387814, 0.4886025119029199
    base = 0.5 + c0 * 0.3
    expected = torch.tensor([[base, base, base - c1 * 0.6], [base - c1 * 0.4, base, base],
                             [base, base + c1 * 0.5, base]])
    torch.testing.assert_close(colors, expected.float(), rtol=0, atol=1e-6)
    assert torch.equal(sh_colors(sh[:, :1], directions, 0), torch.full((3, 3), base, dtype=torch.float32))


def test_render_with_sh_uses_the_view_direction():
    """A degree-1 term that only shows when seen from +x: two views of the same Gaussian differ as predicted."""
    gaussians = make([[0.0, 0.0, 0.0]], [[np.log(5.0)] * 3], [[1.0, 0, 0, 0]], [12.0])
    gaussians.sh = torch.zeros(1, 4, 3)
    gaussians.sh[0, 3, 0] = -0.8  # red gets -C1 * x * (-0.8): brighter seen along +x (camera on -x)
    from_left = look_at(np.array([-4.0, 0.0, 0.0]), np.zeros(3))
    from_front = look_at(np.array([0.0, 0.0, -4.0]), np.zeros(3))
    red_left = render(gaussians, K, from_left, WIDTH, HEIGHT, sh_degree=1)[0][0, 15, 19].item()
    red_front = render(gaussians, K, from_front, WIDTH, HEIGHT, sh_degree=1)[0][0, 15, 19].item()
    assert red_front == pytest.approx(0.99 * 0.5, abs=1e-6)
    assert red_left == pytest.approx(0.99 * (0.5 + 0.4886025119029199 * 0.8), abs=1e-6)


SNOWMIKU = Path(__file__).resolve().parents[2] / "shared" / "data" / "real" / "snowmiku_colmap"


@pytest.mark.slow
@pytest.mark.skipif(not SNOWMIKU.is_dir(), reason="real data ../shared/data/real/snowmiku_colmap is absent")
def test_real_3dgs_renders_its_held_out_photos():
    """A photometrically fitted 3DGS (fitted at 320x240) against 4 held-out photos at 320x240: the rendering
    matches (PSNR > 16 dB, about 18 measured), and half-pixel shifts of the principal point or a 2 degree
    turn of the pose all match worse: the pixel convention and pose direction are right."""
    import cv2
    import pycolmap
    from gsff_plugin.adapters.ply import read_ply

    gaussians = read_ply(SNOWMIKU / "gaussians_fit.ply")
    model = pycolmap.Reconstruction(str(SNOWMIKU / "sparse"))
    held_out = sorted(model.images.values(), key=lambda image: image.name)[::8][:4]
    turn = np.eye(4)
    turn[:3, :3] = cv2.Rodrigues(np.array([0.0, np.deg2rad(2.0), 0.0]))[0]
    variants = {"true": (0.0, np.eye(4)), "+0.5 px": (0.5, np.eye(4)), "-0.5 px": (-0.5, np.eye(4)),
                "turned": (0.0, turn)}
    psnr = {name: [] for name in variants}
    for image in held_out:
        camera = model.cameras[image.camera_id]
        K_small = np.diag([0.5, 0.5, 1.0]) @ camera.calibration_matrix()
        pose = np.eye(4)
        pose[:3] = image.cam_from_world().matrix()
        photo = cv2.imread(str(SNOWMIKU / "images" / image.name))[:, :, ::-1].astype(np.float32) / 255.0
        photo = cv2.resize(photo, (camera.width // 2, camera.height // 2), interpolation=cv2.INTER_AREA)
        for name, (shift, change) in variants.items():
            K_view = K_small + np.array([[0, 0, shift], [0, 0, shift], [0, 0, 0]])
            rgb, _ = render(gaussians, K_view, change @ pose, camera.width // 2, camera.height // 2)
            psnr[name].append(-10 * np.log10(np.mean((rgb.permute(1, 2, 0).numpy() - photo) ** 2)))
    mean = {name: float(np.mean(values)) for name, values in psnr.items()}
    assert mean["true"] > 16.0, mean
    assert mean["true"] > max(mean["+0.5 px"], mean["-0.5 px"]) + 0.03, mean
    assert mean["true"] > mean["turned"] + 1.0, mean
