"""Map-reduce over chunks of views equals the single-process build; the Ray backend (local Ray, 2 CPUs) gives the
same maps and poses, survives a killed task, and the default path never imports Ray."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest
import torch

from gsff_plugin.build.aggregate import WeightSets, aggregate_hits, merge_weight_sets
from gsff_plugin.build.register import descriptor_sums, finish_descriptors, merge_descriptor_sums, register_descriptors
from gsff_plugin.build.view_agreement import sample_pairs
from gsff_plugin.executors import LocalExecutor, tree_reduce, view_chunks
from gsff_plugin.raster import ViewHits
from gsff_plugin.views import View


def random_hits(generator: torch.Generator, num_gaussians: int, num_views: int, pixels: int):
    """Per view a random subset of the Gaussians with weights in [0.1, 1] and random pixels."""
    hits = []
    for view_id in range(num_views):
        ids = torch.randperm(num_gaussians, generator=generator)[: int(torch.randint(1, num_gaussians, (1,),
                                                                                        generator=generator))]
        weights = 0.1 + 0.9 * torch.rand(len(ids), generator=generator)
        hits.append((view_id, ViewHits(ids, weights, torch.randint(0, pixels, (len(ids),), generator=generator))))
    return hits


def assert_same_sets(a: WeightSets, b: WeightSets) -> None:
    for field in ("offsets", "view_ids", "weights", "pixels", "counts", "psi"):
        assert torch.equal(getattr(a, field), getattr(b, field)), field


def test_merged_chunks_equal_the_weight_sets_of_all_views():
    generator = torch.Generator().manual_seed(0)
    hits = random_hits(generator, num_gaussians=300, num_views=23, pixels=64 * 48)
    whole = aggregate_hits(300, hits)
    chunks = view_chunks(23, slots=3, chunk_views=4)
    assert [v for chunk in chunks for v in chunk] == list(range(23)) and max(map(len, chunks)) <= 4
    # Chunks aggregated in shuffled order and merged in a two-level tree: the same sets, bit for bit.
    parts = [aggregate_hits(300, [hits[v] for v in reversed(chunk)]) for chunk in chunks]
    assert_same_sets(tree_reduce(merge_weight_sets, parts, fan_in=2), whole)
    with pytest.raises(ValueError, match="two parts"):
        merge_weight_sets([parts[0], parts[0]])


def test_registration_sums_of_chunks_add_up_to_the_descriptors():
    generator = torch.Generator().manual_seed(1)
    width, height, num_views = 16, 12, 7
    sets = aggregate_hits(50, random_hits(generator, 50, num_views, width * height))
    views = [View(f"v{i}", f"v{i}.png", np.eye(3), np.eye(4), width, height) for i in range(num_views)]
    images = {f"v{i}": torch.rand(3, height, width, generator=generator) for i in range(num_views)}
    table = torch.randn(num_views, height, width, 8, generator=generator)

    def describe(image, points):  # a fixed feature per (view, pixel): the view is found by its image
        view = next(i for i in range(num_views) if images[f"v{i}"] is image)
        xy = (points - 0.5).long()
        return table[view, xy[:, 1], xy[:, 0]]

    def load(view):
        return images[view.name]

    pairs = sample_pairs(sets, seed=0, points=20)
    whole = register_descriptors(sets, describe, load, views, pairs=pairs)
    parts = [descriptor_sums(sets, describe, load, views, view_ids=chunk, pair_entries=pairs.entries)
             for chunk in ([0, 1], [2], [3, 4, 5], [6])]
    total = tree_reduce(merge_descriptor_sums, parts, fan_in=2)
    merged = finish_descriptors(total, len(sets))
    torch.testing.assert_close(merged, whole, rtol=0, atol=1e-6)
    assert pairs.points == 20 and torch.equal(total.pairs, pairs.features)  # each entry's feature from one chunk
    # The oracle: softmax over each W_n of the features at the argmax pixels, summed in float64 and normalised.
    expected = torch.zeros(len(sets), 8, dtype=torch.float64)
    for n in range(len(sets)):
        entries = range(int(sets.offsets[n]), int(sets.offsets[n + 1]))
        coefficients = torch.softmax(sets.weights[list(entries)].double(), 0)
        for c, e in zip(coefficients, entries, strict=True):
            pixel = int(sets.pixels[e])
            feature = table[int(sets.view_ids[e]), pixel // width, pixel % width].double()
            expected[n] += c * feature / feature.norm()
    torch.testing.assert_close(merged.double(), torch.nn.functional.normalize(expected, dim=1), rtol=0, atol=1e-6)


@pytest.fixture(scope="module")
def tiny_scene_dir(small_scene, tmp_path_factory):
    """``small_scene`` written as a scene folder: a few seconds per build."""
    from gsff_plugin.adapters.synthetic_io import write_scene

    scene_dir = tmp_path_factory.mktemp("tiny") / "scene"
    write_scene(small_scene, scene_dir)
    return scene_dir


def build(scene_dir, out, workers=None, executor=None, **settings):
    from gsff_plugin.config import BuildConfig, RunSettings
    from gsff_plugin.pipelines.build import build_map

    return build_map(scene_dir / "sparse", scene_dir / "images", scene_dir / "gaussians.ply", out,
                     config=BuildConfig().with_(**settings), run=RunSettings(device="cpu", workers=workers),
                     executor=executor)


@pytest.fixture(scope="module")
def tiny_reference_dir(tiny_scene_dir, tmp_path_factory):
    """The folder of the single-process map of the tiny scene (no executor) and the map."""
    map_dir = tmp_path_factory.mktemp("reference") / "map"
    return map_dir, build(tiny_scene_dir, map_dir)


@pytest.fixture(scope="module")
def tiny_reference(tiny_reference_dir):
    return tiny_reference_dir[1]


def assert_same_map(built, reference, descriptor_atol: float = 1e-6, point_atol: float = 0.0,
                    pixel_atol: float = 0.0) -> None:
    """The same selected Gaussians, scores and tracks, descriptors within ``descriptor_atol``; the points within
    ``point_atol`` (map units) and the tracks within ``pixel_atol`` (px) where the point refinement moved them."""
    assert len(built) == len(reference) > 0
    np.testing.assert_allclose(built.xyz, reference.xyz, rtol=0, atol=point_atol)
    np.testing.assert_array_equal(built.parent_ids, reference.parent_ids)
    np.testing.assert_array_equal(built.scores, reference.scores)
    for field in ("offsets", "view_ids", "weights"):
        np.testing.assert_array_equal(getattr(built.observations, field), getattr(reference.observations, field))
    np.testing.assert_allclose(built.observations.pixels_xy, reference.observations.pixels_xy, rtol=0,
                               atol=pixel_atol)
    np.testing.assert_allclose(built.descriptors, reference.descriptors, rtol=0, atol=descriptor_atol)


@pytest.mark.slow
def test_chunked_build_in_this_process_equals_the_single_process_build(tiny_scene_dir, tiny_reference, tmp_path):
    executor = LocalExecutor()
    executor.slots = 2  # 4 chunks of 1 or 2 views
    assert_same_map(build(tiny_scene_dir, tmp_path / "map", executor=executor), tiny_reference)


@pytest.mark.slow
def test_chunked_build_without_the_point_refinement_has_the_view_agreement_of_one_process(tiny_scene_dir, tmp_path):
    executor = LocalExecutor()
    executor.slots = 2
    plain = {"refine_points.enabled": False}
    single = build(tiny_scene_dir, tmp_path / "single", **plain).stats["view_agreement"]
    chunked = build(tiny_scene_dir, tmp_path / "chunked", executor=executor, **plain).stats["view_agreement"]
    assert single["judged"] and chunked["points"] == single["points"] > 1000
    for key in ("same_point", "other_point", "agreement"):
        assert chunked[key] == pytest.approx(single[key], abs=1e-6), key


def scaled_on_actors(executor):
    """``executor.actor_map`` of an actor that scales by its init argument and counts its calls: the items and
    the results ``(values * 2.5 + offset, actor's pid, its call count)``."""

    class Scaler:
        def __init__(self, factor):
            self.factor, self.calls = factor, 0

        def scale(self, values, offset):
            self.calls += 1
            return values * self.factor + offset, os.getpid(), self.calls

    items = [(np.arange(n), float(n)) for n in (5, 1, 3, 0, 2)]
    return items, list(executor.actor_map(Scaler, (2.5,), "scale", items))


def test_local_actor_map_calls_one_actor_in_the_items_order():
    items, results = scaled_on_actors(LocalExecutor())
    assert [r[0].tolist() for r in results] == [[2.5 * v + offset for v in values] for values, offset in items]
    assert [r[1:] for r in results] == [(os.getpid(), call) for call in range(1, 6)]


def test_make_executor_without_ray_installed_is_one_line_saying_how_to_install_it():
    """ray_backend (and the pipelines that import it) load without Ray; asking for workers says what to install."""
    script = (
        "import sys\nsys.modules['ray'] = None  # import ray raises ImportError\n"
        "from gsff_plugin.config import RunSettings\n"
        "from gsff_plugin.errors import GSFFError\n"
        "from gsff_plugin.pipelines import build, localize, ray_backend\n"
        "assert ray_backend.make_executor(RunSettings()) is None\n"
        "try:\n    ray_backend.make_executor(RunSettings(workers=2))\nexcept GSFFError as error:\n    print(error)\n"
    )
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, check=True, timeout=300)
    assert out.stdout == ("--workers / --ray-address need Ray: pip install 'gsff-plugin[distributed]' (or pip "
                          "install 'ray>=2.40')\n")


# ----- Ray (skipped without the distributed extra; conftest's local_ray) -----


def test_ray_actor_map_spreads_the_calls_over_the_slots_in_the_items_order(local_ray):
    from gsff_plugin.pipelines.ray_backend import RayExecutor

    executor = RayExecutor()
    assert executor.slots == 2  # conftest's local Ray: 2 CPUs
    items, results = scaled_on_actors(executor)
    assert [r[0].tolist() for r in results] == [[2.5 * v + offset for v in values] for values, offset in items]
    calls = {}
    for _, pid, call in results:
        assert pid != os.getpid() and call == calls.get(pid, 0) + 1  # each actor counts its own calls
        calls[pid] = call
    assert len(calls) <= 2 and sum(calls.values()) == len(items)


def test_ray_map_returns_the_results_in_the_items_order(local_ray):
    """What the dataset pipelines run their scenes with: one task per item, results in the items' order."""
    import operator

    from gsff_plugin.pipelines.ray_backend import RayExecutor

    items = [np.arange(n) for n in (5, 1, 3, 0, 2)]
    results = RayExecutor().map(operator.mul, items, shared=np.float64(2.5))
    assert [r.tolist() for r in results] == [(2.5 * i).tolist() for i in items]


@pytest.mark.slow
def test_build_on_two_ray_workers_equals_the_single_process_build(local_ray, tiny_scene_dir, tiny_reference, tmp_path):
    assert_same_map(build(tiny_scene_dir, tmp_path / "map", workers=2), tiny_reference)


REFINE = {"enabled": True, "min_views": 2}
"""Point refinement on the tiny scene: its weight sets hold 1.3 views on average, so points need 2 (not 3) found
views to move; 1482 of its 8023 points do."""


@pytest.fixture(scope="module")
def refined_references(tiny_scene_dir, tmp_path_factory):
    """Single-process refined maps of the tiny scene by ``refine_points.memory_mb``: 2048 (one window cache, filled
    during registration) and 40 (3 caches of at most 3343 of its about 9100 valid pairs, 12.5 kB each), with the
    further caches in 2 more passes over the views (``spill_mb`` 0, as a distributed build does) and, "spilled",
    written to temporary files by registration's pass."""
    out = tmp_path_factory.mktemp("refined")
    references = {mb: build(tiny_scene_dir, out / str(mb), refine_points={**REFINE, "memory_mb": mb, "spill_mb": 0})
                  for mb in (2048, 40)}
    references["spilled"] = build(tiny_scene_dir, out / "spilled", refine_points={**REFINE, "memory_mb": 40})
    return references


def assert_same_refined(built, single, unrefined) -> None:
    """The same moved points (more than 1000) and refinement counts, xyz and tracks within 1e-9, descriptors 1e-6."""
    stats = single.stats["point_refinement"]
    for key in ("points_moved", "passes_over_views", "searched_pairs", "found_pairs"):
        assert built.stats["point_refinement"][key] == stats[key], key
    moved = np.any(single.xyz != unrefined.xyz, axis=1)  # the unrefined map's points are the centres
    assert moved.sum() == stats["points_moved"] > 1000
    np.testing.assert_array_equal(np.any(built.xyz != unrefined.xyz, axis=1), moved)
    np.testing.assert_allclose(built.xyz, single.xyz, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(built.parent_ids, single.parent_ids)
    for field in ("offsets", "view_ids", "weights"):
        np.testing.assert_array_equal(getattr(built.observations, field), getattr(single.observations, field))
    np.testing.assert_allclose(built.observations.pixels_xy, single.observations.pixels_xy, rtol=0, atol=1e-9)
    np.testing.assert_allclose(built.descriptors, single.descriptors, rtol=0, atol=1e-6)


@pytest.mark.slow
@pytest.mark.parametrize("memory_mb, passes", [(2048, 1), (40, 3)])
def test_refined_build_on_two_ray_workers_equals_the_single_process_build(local_ray, tiny_scene_dir, tiny_reference,
                                                                          refined_references, tmp_path, memory_mb,
                                                                          passes):
    """Windows gathered by the registration tasks (one pass) and by tasks of the further passes."""
    single = refined_references[memory_mb]
    assert single.stats["point_refinement"]["passes_over_views"] == passes
    assert single.stats["point_refinement"]["searched_pairs"] > 9000
    built = build(tiny_scene_dir, tmp_path / "ray", workers=2, refine_points={**REFINE, "memory_mb": memory_mb})
    assert_same_refined(built, single, tiny_reference)


@pytest.mark.slow
def test_window_chunks_written_to_disk_give_the_map_of_more_passes(refined_references):
    spilled, passes = refined_references["spilled"], refined_references[40]
    assert spilled.stats["point_refinement"]["passes_over_views"] == 1
    assert spilled.stats["point_refinement"]["spilled_mb"] > 50
    for key in ("points_moved", "window_chunks", "searched_pairs", "found_pairs", "displacement_median"):
        assert spilled.stats["point_refinement"][key] == passes.stats["point_refinement"][key], key
    np.testing.assert_array_equal(spilled.xyz, passes.xyz)
    np.testing.assert_array_equal(spilled.descriptors, passes.descriptors)
    np.testing.assert_array_equal(spilled.observations.pixels_xy, passes.observations.pixels_xy)


@pytest.mark.slow
def test_build_on_ray_equals_the_demo_map(local_ray, demo_run, tmp_path):
    from gsff_plugin.adapters.map_io import read_map

    out_dir, _ = demo_run
    built = build(out_dir / "scene", tmp_path / "map", workers=2)
    # The demo's map as written (descriptors stored in float16): the same points and tracks; descriptors to
    # within float16 storage (the exact 1e-6 comparison is the tiny scene's). The refined points come from
    # peaks scored with those descriptors: measured within 3.5e-7 units and 1e-4 px (tracks stored in float32)
    # of the single-process ones.
    assert built.stats["point_refinement"]["points_moved"] > 0
    assert_same_map(built, read_map(out_dir / "map"), descriptor_atol=2e-3, point_atol=1e-5, pixel_atol=1e-3)


def kill_first_attempt(marker):
    """A wrapper of a chunk function whose first call anywhere kills its worker process (``marker`` records it)."""

    def wrap(fn):
        def chunk(shared, item):
            if not os.path.exists(marker):
                open(marker, "w").close()
                os._exit(1)
            return fn(shared, item)

        return chunk

    return wrap


@pytest.mark.slow
def test_a_killed_task_is_retried_and_the_build_is_unchanged(local_ray, tiny_scene_dir, tiny_reference, tmp_path):
    from gsff_plugin.pipelines.ray_backend import RayExecutor

    marker = tmp_path / "killed"
    wrap = kill_first_attempt(str(marker))

    class Killing(RayExecutor):
        def map_reduce(self, fn, merge, items, shared):
            return super().map_reduce(wrap(fn), merge, items, shared)

    built = build(tiny_scene_dir, tmp_path / "map", executor=Killing())
    assert marker.exists()  # a worker did die
    assert_same_map(built, tiny_reference)


@pytest.mark.slow
def test_a_killed_task_of_a_refined_build_is_retried(local_ray, tiny_scene_dir, tiny_reference, refined_references,
                                                     tmp_path):
    """The first registration task, which also gathers windows (``imap``: results written as they come), dies once."""
    from gsff_plugin.pipelines.ray_backend import RayExecutor

    marker = tmp_path / "killed"
    wrap = kill_first_attempt(str(marker))

    class Killing(RayExecutor):
        def imap(self, fn, items, shared):
            return super().imap(wrap(fn), items, shared)

    built = build(tiny_scene_dir, tmp_path / "map", executor=Killing(), refine_points={**REFINE, "memory_mb": 40})
    assert marker.exists()
    assert_same_refined(built, refined_references[40], tiny_reference)


@pytest.mark.slow
def test_localization_on_ray_actors_gives_the_same_poses_in_query_order(local_ray, tiny_scene_dir,
                                                                        tiny_reference_dir, tmp_path):
    import json

    from gsff_plugin.adapters import read_results

    from gsff_plugin.config import LocalizerConfig, RunSettings
    from gsff_plugin.pipelines.localize import localize

    map_dir, _ = tiny_reference_dir
    lines = (tiny_scene_dir / "queries_with_intrinsics.txt").read_text().splitlines()
    # A query whose image is missing fails as in the single-process path, in its place in the list.
    lines = lines[:1] + ["missing.png " + lines[0].split(" ", 1)[1]] + lines[1:]
    (tmp_path / "queries.txt").write_text("\n".join(lines) + "\n")
    names = [line.split()[0] for line in lines]
    runs = {}
    for label, workers in (("single", None), ("ray", 2)):
        out = tmp_path / label / "results.txt"
        out.parent.mkdir()
        # the gate is off: the tiny 160x120 scene's queries have too few inliers to pass it (26 and 60 < 70)
        results = localize(map_dir, tmp_path / "queries.txt", tiny_scene_dir / "images", out,
                           config=LocalizerConfig(confidence_gate=False),
                           run=RunSettings(device="cpu", workers=workers))
        assert [r.name for r in results] == names
        stats = [json.loads(line) for line in (out.parent / "results_stats.jsonl").read_text().splitlines()]
        assert [s["name"] for s in stats] == names
        assert not stats[1]["success"] and "missing.png" in stats[1]["reason"]
        runs[label] = read_results(out)
    assert sorted(runs["ray"]) == sorted(runs["single"]) == sorted(names[:1] + names[2:])
    for name, pose in runs["single"].items():
        np.testing.assert_allclose(runs["ray"][name], pose, rtol=0, atol=1e-9)


def test_a_default_build_never_imports_ray(tiny_scene_dir, tmp_path):
    script = (
        "import sys\nfrom gsff_plugin.cli import main\n"
        f"code = main(['--quiet', 'build', '--colmap', r'{tiny_scene_dir / 'sparse'}', '--images', "
        f"r'{tiny_scene_dir / 'images'}', '--gaussians', r'{tiny_scene_dir / 'gaussians.ply'}', '--out', "
        f"r'{tmp_path / 'map'}', '--preset', 'plug-fast', '--device', 'cpu'])\n"
        "ray = sorted(m for m in sys.modules if m.split('.')[0] == 'ray')\n"
        "assert code == 0 and not ray, ray\n"
    )
    subprocess.run([sys.executable, "-c", script], check=True, timeout=600)
    assert (tmp_path / "map" / "descriptors.h5").exists()


def test_a_tasks_own_error_comes_back_as_itself_a_bug_as_rays(local_ray):
    # before: an unreadable training image on a worker was Ray's remote traceback, 15 frames with colour codes
    from gsff_plugin.errors import InputFileError
    from gsff_plugin.pipelines.ray_backend import RayExecutor

    message = "view 2: cannot decode the image; copy or export it again"

    def read(scale, item):
        if item == 2:
            raise InputFileError(message)
        if item == 4:
            raise ValueError("a bug")
        return item * scale

    class Reader:
        def __init__(self, scale):
            self.scale = scale

        def read(self, item):
            return read(self.scale, item)

    executor = RayExecutor()
    assert executor.map(read, [1, 3], 10) == [10, 30]
    calls = [lambda: executor.map(read, [1, 2, 3], 10), lambda: list(executor.actor_map(Reader, (10,), "read",
                                                                                         [(1,), (2,), (3,)])),
             lambda: executor.map_reduce(read, sum, [1, 2, 3], 10)]
    for call in calls:
        with pytest.raises(InputFileError) as error:
            call()
        assert type(error.value) is InputFileError and str(error.value) == message
    with pytest.raises(local_ray.exceptions.RayTaskError, match="a bug"):  # a bug keeps Ray's traceback
        executor.map(read, [4], 10)
