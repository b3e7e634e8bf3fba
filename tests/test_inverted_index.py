"""The approximate matcher (adapters.inverted_index) against the exact one, its index in descriptors.h5, and the
demo map localized through it."""

from __future__ import annotations

import h5py
import numpy as np
import pytest
import torch
from gsff_plugin.adapters.inverted_index import build_index, default_lists, match_ivf, train_coarse
from gsff_plugin.adapters.map_io import read_map, write_map
from test_codec import NUM_POINTS, make_map

from gsff_plugin.errors import InvalidConfigError, MapFormatError
from gsff_plugin.query.coarse import AUTO_MIN_POINTS, uses_index
from gsff_plugin.query.match import match_descriptors


def clustered(rng, centres: int, per_centre: int, dim: int, noise: float) -> np.ndarray:
    """Unit rows: ``per_centre`` noisy copies of each of ``centres`` random directions."""
    base = rng.normal(size=(centres, dim))
    rows = np.repeat(base, per_centre, axis=0) + noise * rng.normal(size=(centres * per_centre, dim))
    return (rows / np.linalg.norm(rows, axis=1, keepdims=True)).astype(np.float32)


def noisy_copies(rng, rows: np.ndarray, count: int, noise: float) -> np.ndarray:
    picked = rows[rng.integers(0, len(rows), count)] + noise * rng.normal(size=(count, rows.shape[1]))
    return (picked / np.linalg.norm(picked, axis=1, keepdims=True)).astype(np.float32)


@pytest.mark.parametrize(("threshold", "mutual"), [(-1.0, False), (0.5, False), (0.0, True)])
def test_with_every_list_probed_the_index_gives_the_exact_matches(threshold, mutual):
    rng = np.random.default_rng(0)
    rows = clustered(rng, 60, 50, 32, 0.5)
    # Noisy copies (clear matches), random rows (low scores), and exact duplicates of map rows (ties broken
    # towards the smaller map index).
    rows[100] = rows[2500]
    query = np.concatenate([noisy_copies(rng, rows, 300, 0.2), clustered(rng, 100, 1, 32, 0.0), rows[[2500, 100]]])
    coarse = train_coarse(rows, 64, seed=1)
    found = match_ivf(torch.from_numpy(query), build_index(rows, coarse), threshold, nprobe=64, mutual=mutual)
    exact = match_descriptors(torch.from_numpy(query), torch.from_numpy(rows), threshold=threshold, mutual=mutual)
    assert len(exact) > 300 if not mutual else len(exact) > 100
    for ours, theirs in zip((found.query_idx, found.map_idx, found.scores),
                            (exact.query_idx, exact.map_idx, exact.scores), strict=True):
        assert ours.dtype == theirs.dtype and torch.equal(ours, theirs)
    if not mutual:
        assert found.map_idx[-2:].tolist() == [100, 100]


def test_on_clustered_vectors_a_few_lists_find_the_nearest_neighbours():
    rng = np.random.default_rng(2)
    rows = clustered(rng, 400, 50, 64, 1.5)
    query = noisy_copies(rng, rows, 1000, 0.1)
    coarse = train_coarse(rows, default_lists(len(rows)), seed=0)
    assert len(coarse) == 512 and np.bincount(coarse.lists, minlength=512).min() >= 1
    held = build_index(rows, coarse)
    exact = match_descriptors(torch.from_numpy(query), torch.from_numpy(rows), threshold=-1.0).map_idx
    recalls = [float((match_ivf(torch.from_numpy(query), held, -1.0, nprobe).map_idx == exact).float().mean())
               for nprobe in (1, 4, 16)]
    print("recall at nprobe 1, 4, 16:", recalls)
    assert recalls[0] <= recalls[1] <= recalls[2]
    assert recalls[1] > 0.88 and recalls[2] > 0.95  # measured 0.913 and 0.977
    assert recalls[0] < 0.85  # one list is not enough (0.739): the test sees the index at work


def test_training_is_seeded_and_the_list_count_checked():
    rows = clustered(np.random.default_rng(3), 20, 30, 16, 0.4)
    first, again = train_coarse(rows, 16, seed=5), train_coarse(rows, 16, seed=5)
    assert np.array_equal(first.centroids, again.centroids) and np.array_equal(first.lists, again.lists)
    # Each point sits in the list of its largest inner product.
    assert np.array_equal(first.lists, np.argmax(rows @ first.centroids.T, axis=1))
    with pytest.raises(InvalidConfigError, match="ivf lists = 601: must be between 1 and the map's 600 points"):
        train_coarse(rows, 601)


def test_auto_matches_exactly_below_its_size_or_without_a_stored_index():
    assert not uses_index(AUTO_MIN_POINTS - 1, True, "auto") and not uses_index(AUTO_MIN_POINTS, False, "auto")
    assert uses_index(AUTO_MIN_POINTS, True, "auto") and uses_index(10, False, "ivf")
    assert not uses_index(10**9, True, "exact")


@pytest.fixture
def indexed_folder(tmp_path):
    import dataclasses

    gsff_map = make_map()
    indexed = dataclasses.replace(gsff_map, coarse=train_coarse(gsff_map.descriptors, 8, seed=0))
    write_map(indexed, tmp_path / "map")
    return tmp_path / "map", indexed


def test_a_map_written_with_an_index_reads_back_with_it(indexed_folder):
    folder, written = indexed_folder
    back = read_map(folder)
    assert np.array_equal(back.coarse.centroids, written.coarse.centroids)
    assert np.array_equal(back.coarse.lists, written.coarse.lists) and back.coarse.lists.dtype == np.int32
    assert read_map(folder).coarse is not None and make_map().coarse is None


def _replace(f, name, data):
    del f[name]
    f.create_dataset(name, data=data)


@pytest.mark.parametrize(("damage", "message"), [
    (lambda f: _replace(f, "ivf_lists", np.full(NUM_POINTS, 8, np.int32)), "list numbers 8..8 outside the 8 lists"),
    (lambda f: _replace(f, "ivf_lists", np.zeros(NUM_POINTS - 1, np.int32)), "index of 599 points"),
    (lambda f: _replace(f, "ivf_centroids", f["ivf_centroids"][:, :16]), "16-D centroids"),
    (lambda f: _replace(f, "ivf_centroids", np.full((8, 32), np.nan, np.float32)), "centroids hold non-finite"),
    (lambda f: f.__delitem__("ivf_lists"), "ivf_centroids and ivf_lists must both be stored"),
])
def test_a_corrupt_index_is_refused_with_its_message(indexed_folder, damage, message):
    folder, _ = indexed_folder
    with h5py.File(folder / "descriptors.h5", "a") as f:
        damage(f)
    with pytest.raises(MapFormatError, match=message):
        read_map(folder)


@pytest.mark.slow
def test_the_demo_map_localizes_its_queries_through_the_index_as_with_the_exact_matcher(demo_run, tmp_path):
    from gsff_plugin.adapters.hloc_io import read_results
    from gsff_plugin.eval.metrics import compute_errors

    from gsff_plugin.config import LocalizerConfig, RunSettings
    from gsff_plugin.pipelines.compress import compress_folder
    from gsff_plugin.pipelines.localize import localize

    out_dir, _ = demo_run
    indexed = compress_folder(out_dir / "map", tmp_path / "map", "float16", ivf_lists=64)
    assert indexed.coarse is not None and len(indexed.coarse) == 64
    scene = out_dir / "scene"
    poses = {}
    for matcher in ("exact", "ivf"):
        localize(tmp_path / "map", scene / "queries_with_intrinsics.txt", scene / "images",
                 tmp_path / f"{matcher}.txt", LocalizerConfig(matcher=matcher, nprobe=8), RunSettings(device="cpu"))
        poses[matcher] = read_results(tmp_path / f"{matcher}.txt")
    errors = compute_errors(poses["exact"], poses["ivf"])
    print("ivf against exact (cm, deg):", np.round(errors.t_err * 100, 3).tolist(), np.round(errors.r_err, 3).tolist())
    assert errors.localized.all() and len(errors.t_err) == len(poses["exact"]) > 0
    assert np.max(errors.t_err) < 0.01 and np.max(errors.r_err) < 0.5
