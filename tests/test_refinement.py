"""Dense refinement (gsff_plugin.query.refine) against closed-form peaks, and in the localizer."""

import numpy as np
import pycolmap
import pytest
import torch

from gsff_plugin.query.refine import project_points, refine_correspondences

WIDTH, HEIGHT, FOCAL = 64, 48, 50.0
SIGMA = 1.2


def camera(model="SIMPLE_PINHOLE", params=None):
    return pycolmap.Camera(model=model, width=WIDTH, height=HEIGHT,
                           params=params if params is not None else [FOCAL, WIDTH / 2, HEIGHT / 2])


def peaked_dense(peaks: np.ndarray, dim: int) -> torch.Tensor:
    """(H, W, dim): point n's descriptor is e_n; channel n at a pixel centre is a Gaussian bump around peak n,
    the last channel a constant. The cosine of e_n with the pixel is then a monotone function of its distance
    to peak n, largest at the peak."""
    ys, xs = np.mgrid[0:HEIGHT, 0:WIDTH] + 0.5
    dense = np.zeros((HEIGHT, WIDTH, dim))
    for n, (px, py) in enumerate(peaks):
        dense[..., n] = np.exp(-((xs - px) ** 2 + (ys - py) ** 2) / (2 * SIGMA**2))
    dense[..., -1] = 0.3
    dense /= np.linalg.norm(dense, axis=2, keepdims=True)
    return torch.from_numpy(dense).float()


def test_projection_matches_pycolmap_with_distortion_and_skips_points_behind():
    cam = camera("SIMPLE_RADIAL", [FOCAL, 31.0, 25.0, 0.05])
    pose = np.eye(4)
    pose[:3, 3] = [0.1, -0.2, 0.5]
    xyz = np.array([[0.2, 0.1, 2.0], [0.0, 0.0, -1.0], [-0.3, 0.2, 1.5]])
    pixels, ids = project_points(xyz, cam, pose)
    assert ids.tolist() == [0, 2]
    for row, index in zip(pixels, ids, strict=True):
        expected = cam.img_from_cam(xyz[index] + pose[:3, 3])
        np.testing.assert_allclose(row, np.asarray(expected).ravel(), atol=1e-9)


def test_points_are_found_at_their_peaks_to_a_tenth_of_a_pixel():
    rng = np.random.default_rng(0)
    # Peaks well apart; the pose puts each point's projection 0.4 to 1.4 px off its peak.
    peaks = np.array([[12.3, 10.8], [30.6, 20.2], [50.1, 35.7], [20.9, 38.4], [44.4, 12.6]])
    projected = peaks + rng.uniform(0.4, 1.0, peaks.shape) * rng.choice([-1, 1], peaks.shape)
    depth = rng.uniform(2.0, 5.0, len(peaks))
    xyz = np.column_stack([(projected - [WIDTH / 2, HEIGHT / 2]) / FOCAL * depth[:, None], depth])
    dense = peaked_dense(peaks, dim=8)
    descriptors = torch.eye(8)[: len(peaks)]
    refined = refine_correspondences(dense, xyz, descriptors, camera(), np.eye(4), radius=2, min_score=0.5)
    assert refined.map_idx.tolist() == list(range(len(peaks)))
    np.testing.assert_allclose(refined.points2d, peaks, atol=0.1)
    # Without the parabola the answer would be the nearest pixel centre, up to 0.5 px off.
    assert np.abs(np.floor(peaks) + 0.5 - peaks).max() > 0.3
    assert (refined.scores > 0.9).all()


@pytest.mark.filterwarnings("error")
def test_weak_cut_off_and_outside_points_are_dropped():
    peaks = np.array([[20.5, 20.5], [40.5, 24.5], [10.5, 10.5]])
    dense = peaked_dense(peaks, dim=6)
    # Point 0 projects 1 px off its peak (kept); point 1 projects 4 px off (its maximum is cut off by a
    # radius-2 window: dropped); point 2 projects at its peak but its descriptor scores at most 0.5
    # (dropped by min_score 0.75); point 3 projects outside the image; point 4 is behind the camera; point 5
    # projects 10^301 px away, beyond any integer (dropped, without an overflow warning).
    projected = np.array([[21.5, 20.5], [44.5, 24.5], [10.5, 10.5], [70.0, 10.0], [30.0, 30.0]])
    depth = np.array([3.0, 3.0, 3.0, 3.0, -3.0])
    xyz = np.column_stack([(projected - [WIDTH / 2, HEIGHT / 2]) / FOCAL * depth[:, None], depth])
    xyz = np.concatenate([xyz, [[1e300, 0.5, 1.0]]])
    descriptors = torch.zeros(6, 6)
    descriptors[0, 0] = descriptors[1, 1] = descriptors[3, 0] = descriptors[4, 0] = descriptors[5, 0] = 1.0
    descriptors[2, 2] = descriptors[2, 4] = 2**-0.5  # half on channel 2, half on an empty channel
    refined = refine_correspondences(dense, xyz, descriptors, camera(), np.eye(4), radius=2, min_score=0.75)
    assert refined.map_idx.tolist() == [0]
    np.testing.assert_allclose(refined.points2d[0], peaks[0], atol=0.05)


def test_bad_arguments_are_clear_errors():
    dense = peaked_dense(np.array([[10.0, 10.0]]), dim=4)
    with pytest.raises(ValueError, match="radius"):
        refine_correspondences(dense, np.zeros((1, 3)), torch.eye(4)[:1], camera(), np.eye(4), radius=0)
    with pytest.raises(ValueError, match="camera"):
        small = pycolmap.Camera(model="SIMPLE_PINHOLE", width=32, height=24, params=[FOCAL, 16, 12])
        refine_correspondences(dense, np.zeros((1, 3)), torch.eye(4)[:1], small, np.eye(4))
    with pytest.raises(ValueError, match="descriptors"):
        refine_correspondences(dense, np.zeros((2, 3)), torch.eye(4)[:1], camera(), np.eye(4))


def window_oracle(dense, xyz, descriptors, cam, pose, radius, min_score):
    """Point by point in float64: each window's cosines, its best pixel, the keep rule and the parabola."""
    dense, descriptors = dense.double().numpy(), descriptors.double().numpy()
    height, width = dense.shape[:2]
    pixels, in_front = project_points(xyz, cam, pose)
    found = {}
    for (px, py), index in zip(pixels, in_front, strict=True):
        cx, cy = int(np.floor(px)), int(np.floor(py))
        if not (radius <= cx < width - radius and radius <= cy < height - radius):
            continue
        window = dense[cy - radius:cy + radius + 1, cx - radius:cx + radius + 1] @ descriptors[index]
        by, bx = np.unravel_index(np.argmax(window), window.shape)
        if window[by, bx] <= min_score or not (0 < by < 2 * radius and 0 < bx < 2 * radius):
            continue

        def offset(left, centre, right):
            return np.clip(0.5 * (left - right) / min(left - 2 * centre + right, -1e-6), -0.5, 0.5)

        dx = offset(window[by, bx - 1], window[by, bx], window[by, bx + 1])
        dy = offset(window[by - 1, bx], window[by, bx], window[by + 1, bx])
        found[int(index)] = (cx - radius + 0.5 + bx + dx, cy - radius + 0.5 + by + dy, window[by, bx])
    return found


@pytest.mark.parametrize(("size", "radius", "blocks_per_step"), [((64, 48), 2, 512), ((61, 45), 2, 7),
                                                                ((61, 45), 3, 512)])
def test_tile_products_give_the_windows_of_a_per_point_oracle(monkeypatch, size, radius, blocks_per_step):
    """Thousands of points (several row blocks per tile, tiles cut by the image's edge, steps of a few blocks)
    on a smooth random descriptor map: the same points, pixels and scores as the per-point float64 oracle."""
    from gsff_plugin.query import refine as refinement

    monkeypatch.setattr(refinement, "BLOCKS_PER_STEP", blocks_per_step)
    width, height = size
    rng = np.random.default_rng(3)
    noise = torch.from_numpy(rng.standard_normal((1, 16, height + 2, width + 2))).float()
    dense = torch.nn.functional.avg_pool2d(noise, 3, stride=1)[0].permute(1, 2, 0)
    dense = torch.nn.functional.normalize(dense, dim=-1).contiguous()
    count = 3000
    pixels = rng.uniform([0, 0], [width, height], size=(count, 2))
    near = np.clip(np.floor(pixels + rng.integers(-1, 2, size=(count, 2))), 0, [width - 1, height - 1]).astype(int)
    descriptors = dense[near[:, 1], near[:, 0]] + 0.3 * torch.from_numpy(rng.standard_normal((count, 16))).float()
    descriptors = torch.nn.functional.normalize(descriptors, dim=1)
    depth = rng.uniform(2.0, 5.0, count)
    cam = pycolmap.Camera(model="SIMPLE_PINHOLE", width=width, height=height, params=[FOCAL, width / 2, height / 2])
    xyz = np.column_stack([(pixels - [width / 2, height / 2]) / FOCAL * depth[:, None], depth])
    refined = refine_correspondences(dense, xyz, descriptors, cam, np.eye(4), radius=radius, min_score=0.75)
    expected = window_oracle(dense, xyz, descriptors, cam, np.eye(4), radius, min_score=0.75)
    assert len(expected) > 500
    assert refined.map_idx.tolist() == sorted(expected)
    oracle = np.array([expected[index] for index in refined.map_idx])
    np.testing.assert_allclose(refined.points2d, oracle[:, :2], atol=1e-4)
    np.testing.assert_allclose(refined.scores, oracle[:, 2], atol=1e-5)


def turns_oracle(pixels: np.ndarray, max_points: int, cell: int) -> list[int]:
    """``spread_points`` by its definition: cells (row-major, ``cell`` px) take turns, one point each per turn."""
    columns = int(pixels[:, 0].max()) // cell + 1
    queues: dict[int, list[int]] = {}
    for index, (x, y) in enumerate(pixels):
        queues.setdefault(int(y // cell) * columns + int(x // cell), []).append(index)
    taken: list[int] = []
    turn = 0
    while len(taken) < min(max_points, len(pixels)):
        for key in sorted(queues):
            if turn < len(queues[key]) and len(taken) < max_points:
                taken.append(queues[key][turn])
        turn += 1
    return sorted(taken)


@pytest.mark.parametrize(("max_points", "cell"), [(1, 16), (37, 16), (400, 8), (999, 16), (5000, 16)])
def test_spread_points_lets_the_cells_take_turns(max_points, cell):
    from gsff_plugin.query.refine import spread_points

    rng = np.random.default_rng(5)
    # Uneven density: most points in one corner, a few everywhere else.
    crowd = rng.uniform([0, 0], [20, 15], size=(800, 2))
    spread = rng.uniform([0, 0], [WIDTH, HEIGHT], size=(200, 2))
    pixels = np.floor(np.concatenate([crowd, spread])).astype(np.int64)
    chosen = spread_points(pixels, max_points, cell)
    assert chosen.tolist() == turns_oracle(pixels, max_points, cell)
    assert len(chosen) == min(max_points, len(pixels))


def test_a_capped_round_looks_for_the_spread_points_only():
    """``max_points`` below the points in view: the result is the uncapped one restricted to the points the
    cells' turns choose (``turns_oracle`` on their projections' pixels), with the same pixels and scores."""
    from gsff_plugin.query.refine import CELL

    rng = np.random.default_rng(7)
    noise = torch.from_numpy(rng.standard_normal((1, 16, HEIGHT + 2, WIDTH + 2))).float()
    dense = torch.nn.functional.normalize(torch.nn.functional.avg_pool2d(noise, 3, stride=1)[0].permute(1, 2, 0),
                                          dim=-1).contiguous()
    count = 2000
    pixels = rng.uniform([0, 0], [WIDTH, HEIGHT], size=(count, 2))
    near = np.clip(np.floor(pixels), 0, [WIDTH - 1, HEIGHT - 1]).astype(int)
    descriptors = torch.nn.functional.normalize(dense[near[:, 1], near[:, 0]], dim=1)
    depth = rng.uniform(2.0, 5.0, count)
    xyz = np.column_stack([(pixels - [WIDTH / 2, HEIGHT / 2]) / FOCAL * depth[:, None], depth])
    full = refine_correspondences(dense, xyz, descriptors, camera(), np.eye(4), radius=2, min_score=0.75)
    capped = refine_correspondences(dense, xyz, descriptors, camera(), np.eye(4), radius=2, min_score=0.75,
                                    max_points=300)
    corner = np.floor(project_points(xyz, camera(), np.eye(4))[0]).astype(np.int64)
    in_window = np.nonzero(((corner >= 2) & (corner < [WIDTH - 2, HEIGHT - 2])).all(axis=1))[0]
    looked_for = set(in_window[turns_oracle(corner[in_window], 300, CELL)].tolist())
    assert 0 < len(capped) <= 300 < len(full)
    expected = [i for i, index in enumerate(full.map_idx) if index in looked_for]
    assert capped.map_idx.tolist() == full.map_idx[expected].tolist()
    np.testing.assert_allclose(capped.points2d, full.points2d[expected], atol=1e-9)
    np.testing.assert_allclose(capped.scores, full.scores[expected], atol=1e-7)
