"""The descriptor codecs: the quantizer, descriptors.h5 in each codec, gsff compress against a build with that codec."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import h5py
import numpy as np
import pytest
from gsff_plugin.adapters.map_io import read_map, write_map
from gsff_plugin.adapters.quantizer import compress_map, train_pq

from gsff_plugin.codec import Encoding
from gsff_plugin.errors import InvalidConfigError, MapFormatError
from gsff_plugin.gsff_map import GSFFMap, Observations
from gsff_plugin.views import View

NUM_POINTS, DIM = 600, 32


def make_map(seed: int = 0) -> GSFFMap:
    """A hand-made map: ``NUM_POINTS`` points far from the world origin, each seen once in one of two views."""
    rng = np.random.default_rng(seed)
    K = np.array([[50.0, 0, 32], [0, 50.0, 24], [0, 0, 1]])
    views = [View(name=f"v{i}.png", image_path=Path(f"v{i}.png"), K=K, cam_from_world=np.eye(4), width=64, height=48)
             for i in range(2)]
    descriptors = rng.normal(size=(NUM_POINTS, DIM))
    observations = Observations(np.arange(NUM_POINTS + 1), rng.integers(0, 2, NUM_POINTS),
                                rng.random((NUM_POINTS, 2)) * (64, 48), rng.random(NUM_POINTS))
    return GSFFMap(
        point_ids=rng.permutation(NUM_POINTS) + 7, xyz=rng.normal(size=(NUM_POINTS, 3)) * 5 + (1000.0, -2000.0, 30.0),
        descriptors=descriptors / np.linalg.norm(descriptors, axis=1, keepdims=True), scores=rng.random(NUM_POINTS),
        parent_ids=rng.integers(-1, 10**6, NUM_POINTS), rgb=rng.integers(0, 256, (NUM_POINTS, 3)),
        extractor="disk", max_size=64, views=views, observations=observations, config={"select": {"seed": 3}},
    )


@pytest.mark.parametrize("codec", ["pq32", "pq16"])  # pq32: 4-D parts, zero-padded for faiss
def test_a_quantizer_trained_on_clustered_vectors_recovers_their_clusters(codec):
    rng = np.random.default_rng(0)
    centres = rng.normal(size=(40, 128))
    centres /= np.linalg.norm(centres, axis=1, keepdims=True)
    labels = rng.integers(0, len(centres), 4000)
    vectors = centres[labels] + rng.normal(scale=0.03, size=(len(labels), 128))
    vectors = (vectors / np.linalg.norm(vectors, axis=1, keepdims=True)).astype(np.float32)
    codes, books = train_pq(vectors, codec, seed=0)
    parts = int(codec[2:])
    assert codes.shape == (4000, parts) and codes.dtype == np.uint8 and books.shape == (parts, 256, 128 // parts)
    decoded = Encoding(codec, codes, books, np.zeros(3)).decode()
    nearest = np.argmax(decoded @ centres.T, axis=1)
    assert np.mean(nearest == labels) == 1.0
    # the codes keep the cluster and some of each vector's own noise: nearer the input than its cluster centre is
    assert np.median(np.sum(decoded * vectors, axis=1)) > np.median(np.sum(centres[labels] * vectors, axis=1)) + 0.01
    np.testing.assert_allclose(np.linalg.norm(decoded, axis=1), 1.0, atol=1e-6)


def test_decoding_puts_each_sub_quantizers_centroid_in_its_components():
    books = (np.arange(8 * 256 * 2) % 7 + 1).astype(np.float16).reshape(8, 256, 2)
    codes = np.random.default_rng(1).integers(0, 256, (5, 8)).astype(np.uint8)
    expected = np.array([[books[j, codes[i, j], k] for j in range(8) for k in range(2)] for i in range(5)], np.float64)
    expected /= np.linalg.norm(expected, axis=1, keepdims=True)
    np.testing.assert_allclose(Encoding("pq8", codes, books, np.zeros(3)).decode(), expected, rtol=0, atol=1e-7)


@pytest.mark.parametrize("codec", ["pq32", "pq16", "pq8"])
def test_a_pq_map_reads_back_as_it_was_compressed(tmp_path, codec):
    gsff_map = make_map()
    compressed = compress_map(gsff_map, codec, seed=3)
    write_map(compressed, tmp_path / "map")
    back = read_map(tmp_path / "map")
    assert back.codec == codec and back.encoding.codes.shape == (NUM_POINTS, int(codec[2:]))
    np.testing.assert_array_equal(back.descriptors, compressed.descriptors)
    np.testing.assert_array_equal(back.xyz, compressed.xyz)
    np.testing.assert_array_equal(back.encoding.codes, compressed.encoding.codes)
    for name in ("point_ids", "scores", "parent_ids", "rgb"):
        np.testing.assert_array_equal(getattr(back, name), getattr(gsff_map, name))
        assert getattr(back, name).dtype == getattr(gsff_map, name).dtype
    # positions: float32 offsets from the bounding box's centre, within 3e-8 of the extent
    assert np.abs(back.xyz - gsff_map.xyz).max() <= 3e-8 * np.ptp(gsff_map.xyz, axis=0).max()
    cosines = np.sum(back.descriptors * gsff_map.descriptors, axis=1)
    stats = back.stats["descriptor_codec"]
    assert stats["codec"] == codec and stats["cosine_median"] == pytest.approx(np.median(cosines), abs=1e-3)
    assert back.config["export"] == {"descriptors": codec}
    stored = (tmp_path / "map" / "descriptors.h5").stat().st_size
    assert back.size_mb() * 1e6 == NUM_POINTS * (int(codec[2:]) + 12) + 256 * DIM * 2 + 24 < stored


def test_a_pq_maps_per_point_datasets_are_stored_gzip_compressed_in_one_chunk_each(tmp_path):
    gsff_map = make_map()
    compressed = compress_map(gsff_map, "pq16", seed=3)
    write_map(compressed, tmp_path / "map")
    with h5py.File(tmp_path / "map" / "descriptors.h5") as f:
        for name in ("xyz_offsets", "point3D_ids", "parent_ids", "scores", "rgb"):
            assert (f[name].compression, f[name].compression_opts, f[name].shuffle) == ("gzip", 9, True), name
            assert f[name].chunks == f[name].shape, name
        assert f["codes"].compression is None and f["codebooks"].compression is None
        np.testing.assert_array_equal(f["xyz_offsets"][()], compressed.encoding.offsets(gsff_map.xyz))


def test_a_float16_map_keeps_todays_layout_and_arrays(tmp_path):
    gsff_map = make_map()
    write_map(gsff_map, tmp_path / "map")
    with h5py.File(tmp_path / "map" / "descriptors.h5") as f:
        assert "codec" not in f.attrs
        assert {name: str(f[name].dtype) for name in f} == {
            "point3D_ids": "int64", "xyz": "float64", "descriptors": "float16", "scores": "float32",
            "parent_ids": "int64", "rgb": "uint8"}
        assert all(f[name].compression is None for name in f)
    back = read_map(tmp_path / "map")
    stored = gsff_map.descriptors.astype(np.float16).astype(np.float64)
    np.testing.assert_allclose(back.descriptors, stored / np.linalg.norm(stored, axis=1, keepdims=True), atol=1e-7)
    np.testing.assert_array_equal(back.xyz, gsff_map.xyz)
    assert back.encoding is None and back.codec == "float16"
    assert back.size_mb() == pytest.approx(NUM_POINTS * (24 + 2 * DIM) / 1e6)


@pytest.fixture
def pq_folder(tmp_path):
    write_map(compress_map(make_map(), "pq16", seed=3), tmp_path / "map")
    return tmp_path / "map"


def _edit(folder: Path, edit) -> None:
    with h5py.File(folder / "descriptors.h5", "a") as f:
        edit(f)


def _replace(f, name, data):
    del f[name]
    f.create_dataset(name, data=data)


@pytest.mark.parametrize(("damage", "message"), [
    (lambda f: f.attrs.modify("codec", "pq12"), "codec 'pq12' is unknown; use one of float16, pq32, pq16, pq8"),
    (lambda f: _replace(f, "codebooks", f["codebooks"][:, :128]), r"codebooks: shape \(16, 128, 2\) do not fit codes"),
    (lambda f: _replace(f, "codebooks", f["codebooks"][()].reshape(8, 256, 4)), "do not fit codes of codec pq16"),
    (lambda f: _replace(f, "codes", f["codes"][:, :8]), r"codes: uint8 \(600, 8\), codec pq16 needs \(M, 16\) uint8"),
    (lambda f: _replace(f, "codes", f["codes"][()].astype(np.int16)), "needs \\(M, 16\\) uint8"),
    (lambda f: _replace(f, "xyz_offsets", f["xyz_offsets"][:-1]), "xyz_offsets of shape \\(599, 3\\)"),
    (lambda f: _replace(f, "codebooks", np.full((16, 256, 2), np.nan, np.float16)), "codebooks: hold non-finite"),
    (lambda f: _replace(f, "codebooks", np.zeros((16, 256, 4), np.float16)), "descriptor dimension 64 but build"),
    (lambda f: f.__delitem__("origin"), "unreadable or incomplete"),
])
def test_a_corrupt_or_mismatched_pq_file_is_refused_with_its_message(pq_folder, damage, message):
    _edit(pq_folder, damage)
    with pytest.raises(MapFormatError, match=message):
        read_map(pq_folder)


def test_a_map_too_small_for_the_quantizer_or_of_another_dimension_is_refused():
    rows = np.random.default_rng(0).normal(size=(100, 32)).astype(np.float32)
    with pytest.raises(InvalidConfigError, match="a map of 100 points is too small to train 256 centroids"):
        train_pq(rows, "pq16")
    with pytest.raises(InvalidConfigError, match="24-D descriptors do not split into 16 equal parts; use one of pq8"):
        train_pq(np.zeros((300, 24), np.float32), "pq16")


@pytest.fixture(scope="module")
def small_scene_dir(small_scene, tmp_path_factory):
    """``small_scene`` written as a scene folder: a few seconds per build."""
    from gsff_plugin.adapters.synthetic_io import write_scene

    scene_dir = tmp_path_factory.mktemp("small") / "scene"
    write_scene(small_scene, scene_dir)
    return scene_dir


def _build(scene_dir: Path, out: Path, codec: str, track_views: int = 0) -> GSFFMap:
    from gsff_plugin.config import BuildConfig, RunSettings
    from gsff_plugin.pipelines.build import build_map

    settings = {"export.descriptors": codec, "select.seed": 5, "export.track_views": track_views}
    return build_map(scene_dir / "sparse", scene_dir / "images", scene_dir / "gaussians.ply", out,
                     config=BuildConfig.preset("plug", **settings), run=RunSettings(device="cpu"))


@pytest.mark.slow
def test_compress_gives_the_build_with_that_codec_and_a_seeded_build_repeats_byte_for_byte(small_scene_dir, tmp_path):
    from gsff_plugin.pipelines.compress import compress_folder

    built = _build(small_scene_dir, tmp_path / "pq16", "pq16")
    assert len(built) >= 256 and built.codec == "pq16"
    _build(small_scene_dir, tmp_path / "pq16_again", "pq16")
    for name in ("descriptors.h5", "features.h5", "sparse/points3D.bin", "sparse/images.bin"):
        assert (tmp_path / "pq16" / name).read_bytes() == (tmp_path / "pq16_again" / name).read_bytes(), name
    _build(small_scene_dir, tmp_path / "float16", "float16")
    compressed = compress_folder(tmp_path / "float16", tmp_path / "compressed", "pq16")
    for name in ("features.h5", "sparse/points3D.bin", "sparse/images.bin", "sparse/cameras.bin"):
        assert (tmp_path / "compressed" / name).read_bytes() == (tmp_path / "float16" / name).read_bytes(), name
        # the build's hloc export holds the points before the codec, as the compressed copy does
        assert (tmp_path / "pq16" / name).read_bytes() == (tmp_path / "float16" / name).read_bytes(), name
    back, reference = read_map(tmp_path / "compressed"), read_map(tmp_path / "pq16")
    assert compressed.stats["descriptor_codec"]["seed"] == 5  # the map's select.seed, as its build used
    np.testing.assert_array_equal(back.encoding.codes, reference.encoding.codes)
    np.testing.assert_array_equal(back.descriptors, reference.descriptors)
    np.testing.assert_array_equal(back.xyz, reference.xyz)
    np.testing.assert_array_equal(back.descriptors, compressed.descriptors)
    assert (tmp_path / "compressed" / "descriptors.h5").stat().st_size < (
        tmp_path / "float16" / "descriptors.h5").stat().st_size / 4


EXPORT_FILES = ("features.h5", "sparse/points3D.bin", "sparse/images.bin", "sparse/cameras.bin")


def _same_export(folder: Path, reference: Path) -> None:
    for name in EXPORT_FILES:
        assert (folder / name).read_bytes() == (reference / name).read_bytes(), name


@pytest.mark.slow
def test_compress_track_views_gives_the_build_with_that_cap(small_scene_dir, tmp_path):
    from gsff_plugin.pipelines.compress import compress_folder

    full = _build(small_scene_dir, tmp_path / "full", "float16")
    assert full.observations.counts.max() > 2
    _build(small_scene_dir, tmp_path / "two", "float16", track_views=2)
    compressed = compress_folder(tmp_path / "full", tmp_path / "compressed", "pq16", track_views=2)
    _same_export(tmp_path / "compressed", tmp_path / "two")
    record = json.loads((tmp_path / "compressed" / "build.json").read_text())
    assert record["config"]["export"] == {"descriptors": "pq16", "track_views": 2}
    assert record["counts"] == json.loads((tmp_path / "two" / "build.json").read_text())["counts"]
    assert compressed.observations.counts.max() == 2


def tracked_map(seed: int = 0, track_views: int = 0) -> GSFFMap:
    """``make_map``'s points seen in 1 to 4 of 4 turned and moved views, weights with ties; with ``track_views``,
    as a build with that cap stores it (its tracks cut to their strongest views, the cap in its config)."""
    rng = np.random.default_rng(seed)
    gsff_map = make_map(seed)
    views = []
    for i in range(4):
        rotation, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        pose = np.eye(4)
        pose[:3, :3], pose[:3, 3] = rotation * np.sign(np.linalg.det(rotation)), rng.normal(size=3) * 10
        views.append(dataclasses.replace(gsff_map.views[0], name=f"views/v{i}.png", cam_from_world=pose))
    seen = rng.random((NUM_POINTS, 4)) < 0.6
    seen[np.arange(NUM_POINTS), rng.integers(0, 4, NUM_POINTS)] = True
    rows, view_ids = np.nonzero(seen)
    observations = Observations(np.concatenate([[0], np.cumsum(seen.sum(axis=1))]), view_ids,
                                rng.random((len(rows), 2)) * (64, 48), rng.integers(1, 5, len(rows)) / 4)
    config = {**gsff_map.config, "export": {"descriptors": "float16", "track_views": track_views}}
    if track_views:
        observations = observations.strongest(track_views)
    return dataclasses.replace(gsff_map, views=views, observations=observations, config=config)


def test_compress_track_views_of_a_map_folder_writes_the_export_of_that_cap(tmp_path):
    from gsff_plugin.pipelines.compress import compress_folder

    write_map(tracked_map(), tmp_path / "full")
    write_map(tracked_map(track_views=2), tmp_path / "two")
    compressed = compress_folder(tmp_path / "full", tmp_path / "pq16", "pq16", track_views=2)
    _same_export(tmp_path / "pq16", tmp_path / "two")  # the export keeps the points before the codec
    back, expected = read_map(tmp_path / "pq16"), tracked_map(track_views=2)
    for key in ("offsets", "view_ids", "pixels_xy", "weights"):
        np.testing.assert_array_equal(getattr(back.observations, key), getattr(expected.observations, key))
    assert back.config["export"] == {"descriptors": "pq16", "track_views": 2} == compressed.config["export"]
    assert json.loads((tmp_path / "pq16" / "build.json").read_text())["counts"]["observations"] == len(
        expected.observations) < len(tracked_map().observations)
    # a map capped at 2 views is cut further alike, and refused a cap it cannot give
    compress_folder(tmp_path / "two", tmp_path / "one", "float16", track_views=1)
    compress_folder(tmp_path / "full", tmp_path / "one_of_full", "float16", track_views=1)
    _same_export(tmp_path / "one", tmp_path / "one_of_full")
    compress_folder(tmp_path / "two", tmp_path / "two_again", "float16", track_views=2)
    _same_export(tmp_path / "two_again", tmp_path / "two")
    with pytest.raises(InvalidConfigError, match=r"three is not written: the hloc export of .*two keeps at most 2 "
                                                 r"views per point .* give --track-views 2 or less \(0: as it is\), "
                                                 r"or rebuild the map with gsff build --track-views 3"):
        compress_folder(tmp_path / "two", tmp_path / "three", "float16", track_views=3)
    assert not (tmp_path / "three").exists()


@pytest.mark.slow
def test_the_demo_map_compressed_to_pq16_still_localizes_its_queries(demo_run, tmp_path):
    from gsff_plugin.adapters.hloc_io import read_results
    from gsff_plugin.eval.metrics import compute_errors

    from gsff_plugin.config import RunSettings
    from gsff_plugin.pipelines.compress import compress_folder
    from gsff_plugin.pipelines.localize import localize

    out_dir, _ = demo_run
    compress_folder(out_dir / "map", tmp_path / "map", "pq16")
    scene = out_dir / "scene"
    localize(tmp_path / "map", scene / "queries_with_intrinsics.txt", scene / "images", tmp_path / "results.txt",
             run=RunSettings(device="cpu"))
    errors = compute_errors(read_results(scene / "queries_gt.txt"), read_results(tmp_path / "results.txt"))
    print("pq16 demo errors (cm, deg):", np.round(errors.t_err * 100, 2).tolist(), np.round(errors.r_err, 3).tolist())
    assert errors.localized.all()  # the float16 demo map: median 0.6 cm / 0.17 deg (docs/RESULTS.md)
    assert np.max(errors.t_err) < 0.03 and np.max(errors.r_err) < 1.0 and np.median(errors.t_err) < 0.015


def test_gsff_compress_writes_a_map_in_the_codec_asked_for_and_never_into_its_input(pq_folder, tmp_path, caplog):
    from gsff_plugin.cli import main

    assert main(["compress", str(pq_folder), "--out", str(tmp_path / "pq8"), "--descriptors", "pq8"]) == 0
    back = read_map(tmp_path / "pq8")
    assert back.codec == "pq8" and back.stats["descriptor_codec"]["seed"] == 3  # the map's select.seed
    assert main(["compress", str(tmp_path / "pq8"), "--out", str(tmp_path / "pq8"), "--descriptors", "pq8",
                 "--overwrite"]) == 2
    assert "pq8 is the map folder" in caplog.text and "an output never replaces" in caplog.text
    assert main(["compress", str(pq_folder), "--out", str(tmp_path / "pq8"), "--descriptors", "pq16"]) == 2
    assert "already exists" in caplog.text and read_map(tmp_path / "pq8").codec == "pq8"
