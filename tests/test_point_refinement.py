"""Point refinement (gsff_plugin.build.refine_points) on a plane of known geometry seen by an analytic descriptor field.

The surface is the plane Z = DEPTH; every view's dense map is, at each pixel centre, the descriptor of the plane
point its ray meets: random Fourier features of (X, Y), so a plane point has the same descriptor in every view
and nowhere else near it. Map points are plane points pushed off the plane towards the cameras by OFFSET; the
refinement must bring them back onto it.
"""

import pickle
import re
import shutil
import tempfile
import types
from types import SimpleNamespace

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from gsff_plugin.adapters.map_io import read_map
from gsff_plugin.adapters.synthetic_io import write_scene

from gsff_plugin.build.aggregate import WeightSets
from gsff_plugin.build.refine_points import RefinePointsSettings
from gsff_plugin.build.select import Selection
from gsff_plugin.build.triangulation import triangulate
from gsff_plugin.build.window_cache import SPILL_MARGIN_MB, WindowCache, chunk_bounds, make_caches, searched_pairs
from gsff_plugin.config import BuildConfig, RunSettings
from gsff_plugin.features.base import Extractor, sample_dense
from gsff_plugin.gaussians import Gaussians
from gsff_plugin.pipelines.build import build_map, map_from_selection
from gsff_plugin.synthetic import make_scene
from gsff_plugin.views import View, project_to_view

WIDTH, HEIGHT, FOCAL = 128, 96, 100.0
DEPTH, OFFSET, DIM = 2.0, 0.15, 48
K = np.array([[FOCAL, 0, WIDTH / 2], [0, FOCAL, HEIGHT / 2], [0, 0, 1.0]])
RNG = np.random.default_rng(3)
FREQUENCIES = torch.from_numpy(RNG.normal(size=(DIM, 2)) * 22.0)  # wavelengths about 10 px on the plane
PHASES = torch.from_numpy(RNG.uniform(0, 2 * np.pi, DIM))


def make_views() -> list[View]:
    """Six views at off-grid positions, each looking at the plane point (0, 0, DEPTH)."""
    views = []
    centres = [(-0.53, -0.37, 0.05), (-0.47, 0.41, -0.08), (0.02, -0.43, 0.11), (0.07, 0.38, 0.0),
               (0.49, -0.35, -0.04), (0.56, 0.44, 0.09)]
    for index, centre in enumerate(np.array(centres)):
        forward = np.array([0.0, 0.0, DEPTH]) - centre
        forward /= np.linalg.norm(forward)
        right = np.cross([0.0, 1.0, 0.0], forward)
        right /= np.linalg.norm(right)
        rotation = np.stack([right, np.cross(forward, right), forward])
        pose = np.eye(4)
        pose[:3, :3], pose[:3, 3] = rotation, -rotation @ centre
        views.append(View(f"v{index}.png", f"v{index}.png", K, pose, WIDTH, HEIGHT))
    return views


def window_inside(points: np.ndarray, views: list[View], radius: int) -> tuple[np.ndarray, np.ndarray]:
    """Per (point, view) ``(N, V)``: whether the point is in front of the view with its window of ``radius`` px
    around the pixel holding its projection inside the image, and that pixel ``(N, V, 2)`` (x, y); in numpy."""
    inside = np.zeros((len(points), len(views)), dtype=bool)
    pixel = np.zeros((len(points), len(views), 2), dtype=np.int64)
    for v, view in enumerate(views):
        camera = points @ view.cam_from_world[:3, :3].T + view.cam_from_world[:3, 3]
        with np.errstate(divide="ignore", invalid="ignore"):
            xy = np.floor((camera @ view.K.T)[:, :2] / camera[:, 2:])
        inside[:, v] = (camera[:, 2] > 0) & np.all((xy >= radius) & (xy < np.array([WIDTH, HEIGHT]) - radius), 1)
        pixel[inside[:, v], v] = xy[inside[:, v]].astype(np.int64)
    return inside, pixel


def plane_descriptors(xy: torch.Tensor) -> torch.Tensor:
    return F.normalize(torch.cos(xy.double() @ FREQUENCIES.T + PHASES), dim=-1).float()


class PlaneExtractor(Extractor):
    """Dense maps of the plane; the image's first value names its view (``load``)."""

    name, dim, has_dense_descriptors = "plane", DIM, True

    def __init__(self, views):
        super().__init__("cpu")
        self.views = views

    def dense_descriptors(self, image):
        view = self.views[int(round(float(image[0, 0, 0]) * 100))]
        ys, xs = torch.meshgrid(torch.arange(HEIGHT) + 0.5, torch.arange(WIDTH) + 0.5, indexing="ij")
        rays = torch.stack([xs, ys, torch.ones_like(xs)], -1).double() @ torch.from_numpy(np.linalg.inv(K)).T
        centre = torch.from_numpy(view.camera_center)
        rays = rays @ torch.from_numpy(view.cam_from_world[:3, :3])  # to world directions
        hits = centre[:2] + rays[..., :2] * (DEPTH - centre[2]) / rays[..., 2:]
        return plane_descriptors(hits).permute(2, 0, 1).contiguous()

    def describe(self, image, points):
        return sample_dense(self.dense_descriptors(image), points)

    def detect(self, image, num_keypoints=2048, with_dense=False):
        raise NotImplementedError


def load(views):
    return lambda view: torch.full((3, HEIGHT, WIDTH), views.index(view) / 100)


def make_selection(views, surface, extents, view_lists):
    """Gaussians at ``surface`` points moved OFFSET towards the cameras, seen in ``view_lists`` (weights fall with
    the list position); the argmax pixel is the centre's projection."""
    means = surface - torch.tensor([0.0, 0.0, OFFSET], dtype=torch.float64)
    entries = [(n, v) for n, ids in enumerate(view_lists) for v in ids]
    rows = torch.tensor([n for n, _ in entries])
    view_ids = torch.tensor([v for _, v in entries], dtype=torch.int32)
    pixels = torch.zeros(len(entries), dtype=torch.int32)
    for v in range(len(views)):
        at = view_ids == v
        xy = project_to_view(means[rows[at]], views[v])[0].floor().long()
        pixels[at] = (xy[:, 1] * WIDTH + xy[:, 0]).int()
    counts = torch.bincount(rows, minlength=len(surface))
    offsets = torch.cat([torch.zeros(1, dtype=torch.int64), torch.cumsum(counts, 0)])
    weights = torch.tensor([0.9 - 0.05 * i for ids in view_lists for i in range(len(ids))])
    sets = WeightSets(offsets, view_ids, weights, pixels, counts, torch.full((len(surface),), 0.5))
    number = len(surface)
    gaussians = Gaussians(
        means=means.float(), quats=torch.tensor([[1.0, 0, 0, 0]]).repeat(number, 1),
        log_scales=torch.log(extents.float())[:, None].repeat(1, 3), opacity_logits=torch.zeros(number),
        sh=torch.zeros(number, 1, 3),
    )
    return Selection(gaussians, sets, torch.full((number,), -1), torch.arange(number), {}, {})


def build(views, surface, extents, view_lists, **settings):
    """The map of a selection, its points refined with ``RefinePointsSettings(**settings)``."""
    selection = make_selection(views, surface, extents, view_lists)
    return map_from_selection(selection, views, PlaneExtractor(views), load(views), {}, WIDTH, sample_at="centre",
                              refine=RefinePointsSettings(enabled=True, **settings))


def caches_of(selection, views, settings, spill_dir=None):
    """``make_caches`` of a selection with the point refinement's ``settings``."""
    return make_caches(selection.weight_sets, selection.gaussians.means, views, DIM, views_per_point=settings.views,
                       radius=settings.radius, memory_mb=settings.memory_mb, spill_mb=settings.spill_mb,
                       spill_dir=spill_dir)


@pytest.fixture(scope="module")
def scene():
    views = make_views()
    grid = torch.stack(torch.meshgrid(torch.linspace(-0.25, 0.25, 6), torch.linspace(-0.18, 0.18, 5),
                                      indexing="ij"), -1).reshape(-1, 2).double()
    surface = torch.cat([grid, torch.full((len(grid), 1), DEPTH, dtype=torch.float64)], 1)
    return views, surface


def test_displaced_centres_return_to_the_surface(scene):
    views, surface = scene
    gsff_map = build(views, surface, torch.full((len(surface),), 0.1), [list(range(6))] * len(surface))
    stats = gsff_map.stats["point_refinement"]
    assert stats["points_moved"] == len(surface)
    off_plane = np.abs(gsff_map.xyz[:, 2] - DEPTH)
    # Started OFFSET = 0.15 off; back within 0.02, median 0.004 (0.1 px of parallax at a 1 unit baseline).
    assert off_plane.max() < 0.02 and np.median(off_plane) < 0.004, off_plane
    # Sideways they move by about what the views' average parallax shifts the registered descriptor: up to
    # |X - mean camera| OFFSET / (DEPTH - OFFSET) = 0.025 at the grid's corners.
    assert np.abs(gsff_map.xyz[:, :2] - surface[:, :2].numpy()).max() < 0.04
    assert stats["residual_px_after_median"] < 0.25 and stats["residual_px_before_median"] > 1.5
    # The tracks are the refined observations: they reproject within a pixel.
    obs = gsff_map.observations
    for entry, (row, view) in enumerate(zip(obs.point_rows, obs.view_ids, strict=True)):
        pixel = project_to_view(torch.from_numpy(gsff_map.xyz[row : row + 1]), views[view])[0][0].numpy()
        assert np.linalg.norm(pixel - obs.pixels_xy[entry]) < 1.0
    # The descriptor is re-registered at the refined projections: that of the plane point the map point is at.
    truth = plane_descriptors(torch.from_numpy(gsff_map.xyz[:, :2])).numpy()
    cosine = np.sum(truth * gsff_map.descriptors, axis=1)
    assert cosine.min() > 0.95 and np.median(cosine) > 0.995


def test_points_with_few_views_or_a_small_extent_stay(scene):
    views, surface = scene
    view_lists = [[2]] * 5 + [[1, 4]] * 5 + [list(range(6))] * (len(surface) - 10)
    extents = torch.full((len(surface),), 0.1)
    extents[10:15] = 0.01  # move bound 3 x 0.01 = 0.03 < OFFSET
    gsff_map = build(views, surface, extents, view_lists)
    centres = (surface - torch.tensor([0.0, 0.0, OFFSET], dtype=torch.float64)).numpy()
    still = np.abs(gsff_map.xyz - centres).max(axis=1) < 1e-6
    assert still[:15].all() and not still[15:].any()
    assert gsff_map.stats["point_refinement"]["points_moved"] == len(surface) - 15
    # Unmoved points keep their argmax-pixel tracks.
    obs = gsff_map.observations
    for entry in np.nonzero(obs.point_rows < 15)[0]:
        pixel = project_to_view(torch.from_numpy(centres[obs.point_rows[entry]][None]), views[obs.view_ids[entry]])[0]
        np.testing.assert_allclose(obs.pixels_xy[entry], np.floor(pixel[0].numpy()) + 0.5)


def test_a_small_memory_budget_gives_the_same_points_from_disk_or_in_more_passes(scene, tmp_path, monkeypatch):
    """Chunks beyond the memory budget go to temporary files filled by registration's pass (one pass of the
    extractor), or, past ``spill_mb``, cost a pass each; the refined map is the same every way, and no
    temporary file is left behind."""
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    views, surface = scene
    lists = [list(range(6))] * len(surface)
    extents = torch.full((len(surface),), 0.1)
    one = build(views, surface, extents, lists, radius=10)  # 42 kB a pair: 24 pairs = 4 points a MB
    chunks = {spill_mb: build(views, surface, extents, lists, radius=10, memory_mb=1, spill_mb=spill_mb,
                              max_passes=8) for spill_mb in (16384, 3, 0)}
    stats = {key: built.stats["point_refinement"] for key, built in [("one", one), *chunks.items()]}
    assert (stats["one"]["window_chunks"], stats["one"]["passes_over_views"], stats["one"]["spilled_mb"]) == (1, 1, 0)
    chunk_mb = 4 * 6 * WindowCache.pair_bytes(10, DIM) / 2**20  # 4 points of 6 pairs; the 8th chunk has 2 points
    # spill_mb 3: the first three further chunks fit, the other four cost a pass each.
    for spill_mb, passes, spilled_mb in ((16384, 1, 6.5 * chunk_mb), (3, 5, 3 * chunk_mb), (0, 8, 0.0)):
        assert stats[spill_mb]["window_chunks"] == 8
        assert stats[spill_mb]["passes_over_views"] == passes
        assert stats[spill_mb]["spilled_mb"] == pytest.approx(spilled_mb, abs=0.05)
        assert stats[spill_mb]["points_moved"] == stats["one"]["points_moved"] > 20
        np.testing.assert_array_equal(chunks[spill_mb].xyz, one.xyz)
        np.testing.assert_array_equal(chunks[spill_mb].descriptors, one.descriptors)
        np.testing.assert_array_equal(chunks[spill_mb].observations.pixels_xy, one.observations.pixels_xy)
    assert list(tmp_path.iterdir()) == []


def test_without_a_temporary_folder_the_chunks_cost_passes(scene, tmp_path, monkeypatch, caplog):
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path / "missing"))
    views, surface = scene
    lists = [list(range(6))] * len(surface)
    extents = torch.full((len(surface),), 0.1)
    built = build(views, surface, extents, lists, radius=10, memory_mb=1, max_passes=8)
    stats = built.stats["point_refinement"]
    assert (stats["window_chunks"], stats["passes_over_views"], stats["spilled_mb"]) == (8, 8, 0)
    assert "no temporary folder for the descriptor windows" in caplog.text
    np.testing.assert_array_equal(built.xyz, build(views, surface, extents, lists, radius=10).xyz)


def test_a_spilled_cache_reads_back_its_windows_into_spare_memory_or_new(scene, tmp_path):
    views, surface = scene
    selection = make_selection(views, surface, torch.full((len(surface),), 0.1), [list(range(6))] * len(surface))
    extractor = PlaneExtractor(views)
    dense = [extractor.dense_descriptors(load(views)(view)) for view in views]
    settings = RefinePointsSettings(radius=4)
    held = caches_of(selection, views, settings)[0]
    held.fill(lambda v: dense[v], "test")
    size = held.windows.numel()
    for spare_size, shared in ((size + 7, True), (size - 1, False), (None, False)):
        spilled = caches_of(selection, views, settings)[0]
        spilled.spill = tmp_path / "windows.f16"
        spilled.fill(lambda v: dense[v], "test")
        assert spilled.windows is None and spilled.spill.stat().st_size == 2 * size
        spare = None if spare_size is None else torch.full((spare_size,), 7.0, dtype=torch.float16)
        spilled.load(spare)
        assert torch.equal(spilled.windows, held.windows)
        if spare is not None:
            assert (spilled.windows.data_ptr() == spare.data_ptr()) == shared
        spilled.release()
        assert not spilled.spill.exists()


def test_chunks_spill_only_while_the_disk_keeps_its_margin(scene, tmp_path, monkeypatch):
    """Seven further chunks of 0.97 MB: as many spill, in order, as the free disk less the margin holds."""
    views, surface = scene
    selection = make_selection(views, surface, torch.full((len(surface),), 0.1), [list(range(6))] * len(surface))
    settings = RefinePointsSettings(radius=10, memory_mb=1)
    chunk_bytes = 4 * 6 * WindowCache.pair_bytes(10, DIM)
    for free_mb, spilled in ((10**6, 7), (SPILL_MARGIN_MB + 2, 2), (SPILL_MARGIN_MB, 0), (0, 0)):
        usage = types.SimpleNamespace(free=free_mb * 2**20)
        monkeypatch.setattr(shutil, "disk_usage", lambda path, usage=usage: usage)
        caches = caches_of(selection, views, settings, tmp_path)
        assert caches[0].spill is None and [c.size_bytes() for c in caches[:7]] == [chunk_bytes] * 7
        assert [c.spill is not None for c in caches[1:]] == [True] * spilled + [False] * (len(caches) - 1 - spilled)


def wide_grid(columns: int, rows: int, half_x: float, half_y: float) -> torch.Tensor:
    """A grid of plane points over [-half_x, half_x] x [-half_y, half_y], wide enough that the outer ones are near
    or past the images' borders (invalid in some or all views)."""
    grid = torch.stack(torch.meshgrid(torch.linspace(-half_x, half_x, columns), torch.linspace(-half_y, half_y, rows),
                                      indexing="ij"), -1).reshape(-1, 2).double()
    return torch.cat([grid, torch.full((len(grid), 1), DEPTH, dtype=torch.float64)], 1)


def test_windows_gathered_by_chunks_of_views_and_written_equal_the_collected_ones(scene):
    """What a distributed build does (``pipelines.mapreduce``): workers ``gather`` and ``join`` the windows of their
    chunk of views, the driver ``write``s the (pickled) parts; the cache equals one filled by ``collect``. Only the
    valid pairs (in front, window inside the image: the numpy oracle ``window_inside``) get a window, and each
    window is the dense map's (2r+1)^2 block around the projection's pixel."""
    views, _ = scene
    surface = wide_grid(7, 5, 1.3, 1.0)
    selection = make_selection(views, surface, torch.full((35,), 0.1), [list(range(6))] * 35)
    extractor = PlaneExtractor(views)
    dense = [extractor.dense_descriptors(load(views)(view)) for view in views]
    r = 4
    settings = RefinePointsSettings(radius=r)
    collected, written, worker = (caches_of(selection, views, settings)[0]
                                  for _ in range(3))
    collected.fill(lambda v: dense[v], "test")
    for chunk in ([0, 1], [2, 3, 4], [5]):
        written.write(pickle.loads(pickle.dumps(worker.join([worker.gather(v, dense[v]) for v in chunk]))))
    inside, pixel = window_inside(selection.gaussians.means.double().numpy(), views, r)
    assert 0 < inside.sum() < inside.size  # 210 searched pairs, some invalid
    assert worker.windows is None and written.filled
    assert collected.windows.shape == (inside.sum(), (2 * r + 1) ** 2, DIM)  # one window per valid pair, no more
    assert torch.equal(written.windows, collected.windows)
    pairs = collected.pairs
    searched = sorted(zip(pairs.rows.tolist(), pairs.view_ids.tolist(), strict=True))
    assert searched == list(zip(*np.nonzero(inside), strict=True))
    for i, (row, v) in enumerate(zip(pairs.rows.tolist(), pairs.view_ids.tolist(), strict=True)):
        x, y = pixel[row, v]
        block = dense[v][:, y - r : y + r + 1, x - r : x + r + 1].permute(1, 2, 0).reshape(-1, DIM)
        assert torch.equal(collected.windows[i], block.half()), (row, v)


def test_the_memory_budget_counts_the_valid_pairs_only(scene):
    """Many searched pairs are invalid (the wide grid's outer points project near or past some views' borders):
    a budget that holds the valid pairs' windows but not all pairs' gives one pass (registration's) and the
    refined map of a huge budget."""
    views, _ = scene
    surface = wide_grid(9, 7, 1.5, 1.1)
    centres = (surface - torch.tensor([0.0, 0.0, OFFSET], dtype=torch.float64)).numpy()
    seen = window_inside(centres, views, 0)[0]  # the weight sets: the views the centre projects into
    surface, centres, seen = surface[seen.any(1)], centres[seen.any(1)], seen[seen.any(1)]
    lists, extents = [np.nonzero(row)[0].tolist() for row in seen], torch.full((len(surface),), 0.1)
    r = 10
    inside = window_inside(centres, views, r)[0] & seen
    pair_bytes = (2 * r + 1) ** 2 * DIM * 2
    memory_mb = -(-int(inside.sum()) * pair_bytes // 2**20)
    assert memory_mb * 2**20 // pair_bytes < 0.7 * seen.sum()  # the budget holds under 70% of all pairs
    tight = build(views, surface, extents, lists, radius=r, memory_mb=memory_mb)
    huge = build(views, surface, extents, lists, radius=r)
    for built in (tight, huge):
        assert built.stats["point_refinement"]["passes_over_views"] == 1
        assert built.stats["point_refinement"]["searched_pairs"] == inside.sum()
    assert tight.stats["point_refinement"] == huge.stats["point_refinement"]
    assert tight.stats["point_refinement"]["points_moved"] > 10
    np.testing.assert_array_equal(tight.xyz, huge.xyz)
    np.testing.assert_array_equal(tight.descriptors, huge.descriptors)
    np.testing.assert_array_equal(tight.observations.pixels_xy, huge.observations.pixels_xy)


def test_triangulation_recovers_a_point_from_exact_projections():
    views = make_views()
    point = torch.tensor([[0.1, -0.05, 1.7]], dtype=torch.float64)
    Ks = torch.from_numpy(np.stack([v.K for v in views]))[None]
    poses = torch.from_numpy(np.stack([v.cam_from_world for v in views]))[None]
    observations = torch.stack([project_to_view(point, v)[0][0] for v in views])[None]
    mask = torch.ones(1, len(views), dtype=torch.bool)
    np.testing.assert_allclose(triangulate(observations, mask, Ks, poses).numpy(), point.numpy(), atol=1e-9)


def test_searched_pairs_take_the_largest_weights_and_drop_the_invalid_ones_and_chunks_keep_points_whole():
    sets = WeightSets(
        offsets=torch.tensor([0, 3, 4, 8]), view_ids=torch.tensor([0, 1, 2, 0, 0, 1, 2, 3], dtype=torch.int32),
        weights=torch.tensor([0.2, 0.9, 0.5, 0.3, 0.1, 0.4, 0.8, 0.6]), pixels=torch.zeros(8, dtype=torch.int32),
        counts=torch.tensor([3, 1, 4]), psi=torch.zeros(3),
    )
    means = torch.tensor([[0.0, 0.0, DEPTH]] * 3)  # at the centre of views at the origin: pixel (64, 48)
    facing = [View(f"v{i}", f"v{i}.png", K, np.eye(4), WIDTH, HEIGHT) for i in range(4)]
    pairs = searched_pairs(sets, means, facing, 2, radius=3)
    assert pairs.entries.tolist() == [1, 2, 3, 6, 7]
    assert pairs.rows.tolist() == [0, 0, 1, 2, 2]
    assert pairs.ranks.tolist() == [0, 1, 0, 0, 1]
    assert pairs.corners.tolist() == [[WIDTH // 2, HEIGHT // 2]] * 5
    assert chunk_bounds(pairs, pair_bytes=2**20, memory_mb=2) == [(0, 2), (2, 3), (3, 5)]
    assert chunk_bounds(pairs, pair_bytes=2**20, memory_mb=1) == [(0, 2), (2, 3), (3, 5)]
    assert chunk_bounds(pairs, pair_bytes=2**20, memory_mb=3) == [(0, 3), (3, 5)]
    # view 2 moved 1.19 units right: the points at x = 64 - 100 * 1.19 / 2 = 4.5 (pixel 4), inside a window of radius
    # 4, 1 px short of one of radius 5; view 3 turned round (the points behind it)
    shifted, behind = np.eye(4), np.diag([-1.0, 1.0, -1.0, 1.0])
    shifted[0, 3] = -1.19
    views = facing[:2] + [View("v2", "v2.png", K, shifted, WIDTH, HEIGHT), View("v3", "v3.png", K, behind, WIDTH,
                                                                                    HEIGHT)]
    pairs = searched_pairs(sets, means, views, 2, radius=4)
    assert pairs.entries.tolist() == [1, 2, 3, 6] and pairs.ranks.tolist() == [0, 1, 0, 0]
    assert pairs.corners.tolist() == [[64, 48], [4, 48], [64, 48], [4, 48]]
    pairs = searched_pairs(sets, means, views, 2, radius=5)
    assert pairs.entries.tolist() == [1, 3] and pairs.ranks.tolist() == [0, 0]


def test_refined_tracks_are_the_exported_model_and_features(scene, tmp_path):
    """The map folder stays a drop-in for hloc's localize_sfm: every point3D's track names keypoints of
    features.h5 (hloc = COLMAP - 0.5) that hold the refined observations, and the refined point reprojects
    onto them."""
    import h5py
    import pycolmap
    from gsff_plugin.adapters.map_io import write_map

    views, surface = scene
    gsff_map = build(views, surface, torch.full((len(surface),), 0.1), [list(range(6))] * len(surface))
    folder = write_map(gsff_map, tmp_path / "map")
    rec = pycolmap.Reconstruction(folder / "sparse")
    row_of = {int(i): r for r, i in enumerate(gsff_map.point_ids)}
    obs = gsff_map.observations
    expected = {(int(gsff_map.point_ids[r]), views[v].name): xy
                for r, v, xy in zip(obs.point_rows, obs.view_ids, obs.pixels_xy, strict=True)}
    seen = 0
    with h5py.File(folder / "features.h5", "r") as features:
        for point_id, point in rec.points3D.items():
            np.testing.assert_allclose(point.xyz, gsff_map.xyz[row_of[point_id]], atol=0)
            for element in point.track.elements:
                image = rec.image(element.image_id)
                keypoint = features[image.name]["keypoints"][element.point2D_idx] + 0.5
                assert image.points2D[element.point2D_idx].point3D_id == point_id
                np.testing.assert_allclose(keypoint, expected[(point_id, image.name)], atol=1e-4)
                view = views[element.image_id - 1]
                pixel = project_to_view(torch.from_numpy(point.xyz[None]), view)[0][0].numpy()
                assert np.linalg.norm(pixel - keypoint) < 1.0
                seen += 1
    assert seen == len(obs) and rec.num_points3D() == len(surface)


def test_cli_flags_and_settings_reach_the_build(monkeypatch):
    import gsff_plugin.pipelines.build as build_module
    from gsff_plugin.cli import build_parser
    from gsff_plugin.errors import InvalidConfigError

    seen = {}
    monkeypatch.setattr(build_module, "build_map", lambda *args, **kwargs: seen.update(kwargs))
    common = ["build", "--colmap", "c", "--images", "i", "--gaussians", "g.ply", "--out", "o"]
    for flag, expected in (["--refine-points"], True), (["--no-refine-points"], False), ([], None):
        seen.clear()
        args = build_parser("build").parse_args(common + flag)
        assert args.func(args) == 0 and seen["config"].refine_points.enabled is expected
    seen.clear()
    args = build_parser("build").parse_args(common + ["--refine-points-views", "5", "--refine-points-radius", "4"])
    assert args.func(args) == 0 and (seen["config"].refine_points.views, seen["config"].refine_points.radius) == (5, 4)
    config = BuildConfig.preset("split", refine_points={"enabled": True, "views": 5, "move_scale": 2.0})
    assert config.refine_points == RefinePointsSettings(enabled=True, views=5, move_scale=2.0)
    assert BuildConfig.from_dict(config.to_dict()) == config
    for bad in ({"enabled": "yes"}, {"min_views": 1}, {"move_scale": 0.0}, {"radius": 0}):
        with pytest.raises(InvalidConfigError):
            RefinePointsSettings(**bad)
        with pytest.raises(InvalidConfigError):
            BuildConfig.preset("split", refine_points=bad)


def test_the_default_refines_with_dense_extractors_only_and_build_json_says_what_ran(tmp_path):
    """refine_points None (the default): on for an extractor with dense descriptors, off for one without;
    explicit values win; the map's config records what ran, not None."""
    assert BuildConfig().refine_points.enabled is None
    assert RefinePointsSettings().runs(True) and not RefinePointsSettings().runs(False)
    assert not RefinePointsSettings(enabled=False).runs(True)
    assert RefinePointsSettings(enabled=True).runs(False)  # map_from_selection then refuses the extractor
    scene = write_scene(make_scene("tiny", seed=0, num_train=4, num_query=1), tmp_path / "scene")
    for extractor, expected in (("disk", True), ("aliked-t16", False)):
        out = tmp_path / extractor
        build_map(scene / "sparse", scene / "images", scene / "gaussians.ply", out, run=RunSettings(device="cpu"),
                  config=BuildConfig.preset("plug", select={"anchors": 512},
                                            register={"extractor": extractor, "max_size": 160}))
        recorded = read_map(out).config
        assert recorded["refine_points"]["enabled"] is expected, recorded
        assert ("point_refinement" in read_map(out).stats) is expected


def test_a_temporary_folder_without_room_is_said_with_the_passes_it_costs(scene, tmp_path, monkeypatch, caplog):
    # before: a full TMPDIR silently turned the spill into one pass of the extractor per further chunk
    import gsff_plugin.build.window_cache as window_cache
    from gsff_plugin import logger

    views, surface = scene
    selection = make_selection(views, surface, torch.full((len(surface),), 0.1), [list(range(6))] * len(surface))
    settings = RefinePointsSettings(radius=10, memory_mb=1)
    free = (window_cache.SPILL_MARGIN_MB + 1) * 2**20  # room for one further chunk of about 0.98 MB
    monkeypatch.setattr(window_cache.shutil, "disk_usage", lambda path: SimpleNamespace(free=free))
    logger.addHandler(caplog.handler)
    try:
        caches = caches_of(selection, views, settings, spill_dir=tmp_path)
        spilled = [cache.spill is not None for cache in caches]
        assert len(caches) == 8 and spilled == [False, True] + [False] * 6
        (warning,) = [r.getMessage() for r in caplog.records if r.levelname == "WARNING"]
        assert re.fullmatch(
            rf"point refinement: the descriptor windows take \d+ MB: 8 chunks of refine_points.memory_mb = 1, 6 of "
            rf"them not fitting in {re.escape(str(tmp_path))} \({window_cache.SPILL_MARGIN_MB + 1} MB free, "
            rf"{window_cache.SPILL_MARGIN_MB} MB of them kept free\), so the extractor passes over the views 7 "
            r"times: give TMPDIR .*", warning), warning
        caplog.clear()
        caches_of(selection, views, RefinePointsSettings(radius=10, memory_mb=1, spill_mb=0), spill_dir=tmp_path)
        assert not [r for r in caplog.records if r.levelname == "WARNING"]  # asked for: no warning
    finally:
        logger.removeHandler(caplog.handler)
