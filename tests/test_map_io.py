"""GSFFMap and its folder: a hand-made map written, read by pycolmap / h5py as outside readers, read back."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import h5py
import numpy as np
import pycolmap
import pytest
import torch
from gsff_plugin.adapters import hloc_export
from gsff_plugin.adapters.map_io import read_map, write_map

from gsff_plugin.errors import MapFormatError, OutputExistsError
from gsff_plugin.gsff_map import GSFFMap, Observations
from gsff_plugin.views import View

NUM_POINTS, DIM = 50, 16
VIEW_SPECS = [  # name, (fx, fy, cx, cy), width, height; the first two share one camera
    ("seq1/a.png", (60.0, 61.0, 32.0, 24.0), 64, 48),
    ("seq1/b.png", (60.0, 61.0, 32.0, 24.0), 64, 48),
    ("c.png", (70.0, 70.0, 40.5, 30.25), 80, 60),
]


def _rotation(rng) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def make_map(seed: int = 0) -> GSFFMap:
    rng = np.random.default_rng(seed)
    views = []
    for i, (name, (fx, fy, cx, cy), width, height) in enumerate(VIEW_SPECS):
        pose = np.eye(4)
        pose[:3, :3], pose[:3, 3] = _rotation(rng), rng.normal(size=3)
        K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
        views.append(
            View(
                name=name,
                image_path=Path(f"/data/images/{name}"),
                K=K,
                cam_from_world=pose,
                width=width,
                height=height,
                source_size=(4 * width, 4 * height) if i else None,
            )
        )
    seen = rng.random((NUM_POINTS, len(views))) < 0.6
    seen[np.arange(NUM_POINTS), rng.integers(0, len(views), NUM_POINTS)] = (
        True  # every point seen at least once
    )
    rows, view_ids = np.nonzero(seen)  # sorted by point, then view
    sizes = np.array([(w, h) for *_, w, h in VIEW_SPECS], dtype=np.float64)
    pixels = rng.random((len(rows), 2)) * sizes[view_ids]  # arbitrary continuous COLMAP coordinates
    observations = Observations(
        offsets=np.concatenate([[0], np.cumsum(seen.sum(1))]),
        view_ids=view_ids,
        pixels_xy=pixels,
        weights=rng.uniform(0.1, 1.0, len(rows)),
    )
    descriptors = rng.normal(size=(NUM_POINTS, DIM))
    return GSFFMap(
        point_ids=rng.permutation(NUM_POINTS) + 1,  # row != id - 1: catches a lost id mapping
        xyz=rng.normal(size=(NUM_POINTS, 3)),
        descriptors=descriptors / np.linalg.norm(descriptors, axis=1, keepdims=True),
        scores=rng.random(NUM_POINTS),
        parent_ids=np.where(rng.random(NUM_POINTS) < 0.3, -1, rng.integers(0, 1000, NUM_POINTS)),
        rgb=rng.integers(0, 256, (NUM_POINTS, 3)),
        extractor="aliked-n16",
        max_size=80,
        views=views,
        observations=observations,
        config={"method": "split", "tau": 0.1, "beta": 1.4, "seed": 3, "inputs": {"gaussians": "abc123"}},
        stats={"timings_s": {"split": np.float64(0.25)}, "counts": {"input": np.int64(1000)}, "mean_W": 2.5},
    )


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    gsff_map = make_map()
    folder = write_map(gsff_map, tmp_path_factory.mktemp("maps") / "map")
    return gsff_map, folder


def _entries(gsff_map: GSFFMap) -> dict:
    """(point id, view name) -> (xy, weight) from the map's own CSR arrays."""
    obs = gsff_map.observations
    ids = gsff_map.point_ids[obs.point_rows]
    return {
        (int(i), gsff_map.views[v].name): (xy, w)
        for i, v, xy, w in zip(ids, obs.view_ids, obs.pixels_xy, obs.weights, strict=True)
    }


def test_sparse_model_loads_with_cameras_images_and_tracks(written):
    gsff_map, folder = written
    rec = pycolmap.Reconstruction(folder / "sparse")
    assert rec.num_cameras() == 2 and rec.num_images() == 3 and rec.num_points3D() == NUM_POINTS
    by_name = {image.name: image for image in rec.images.values()}
    for view in gsff_map.views:
        image = by_name[view.name]
        camera = rec.camera(image.camera_id)
        assert camera.model_name == "PINHOLE" and (camera.width, camera.height) == (view.width, view.height)
        np.testing.assert_allclose(camera.calibration_matrix(), view.K, atol=1e-12)
        np.testing.assert_allclose(image.cam_from_world().matrix(), view.cam_from_world[:3], atol=1e-12)
    expected = _entries(gsff_map)
    found = {}
    rows = {int(i): r for r, i in enumerate(gsff_map.point_ids)}
    for point_id, point in rec.points3D.items():
        assert point.track.length() > 0
        np.testing.assert_allclose(point.xyz, gsff_map.xyz[rows[point_id]], atol=0)
        np.testing.assert_array_equal(point.color, gsff_map.rgb[rows[point_id]])
        for element in point.track.elements:
            image = rec.image(element.image_id)
            point2D = image.points2D[element.point2D_idx]
            assert point2D.point3D_id == point_id
            found[(point_id, image.name)] = point2D.xy
    assert found.keys() == expected.keys()
    for key, xy in found.items():
        np.testing.assert_array_equal(xy, expected[key][0])
    assert sum(image.num_points2D() for image in rec.images.values()) == len(gsff_map.observations)


def test_descriptors_h5_holds_the_points(written):
    gsff_map, folder = written
    with h5py.File(folder / "descriptors.h5", "r") as f:
        assert f["descriptors"].dtype == np.float16 and f["descriptors"].shape == (NUM_POINTS, DIM)
        assert f["point3D_ids"].dtype == np.int64 and f["xyz"].dtype == np.float64
        np.testing.assert_array_equal(f["point3D_ids"][()], gsff_map.point_ids)
        np.testing.assert_array_equal(f["xyz"][()], gsff_map.xyz)
        np.testing.assert_array_equal(f["descriptors"][()], gsff_map.descriptors.astype(np.float16))
        np.testing.assert_array_equal(f["scores"][()], gsff_map.scores)
        np.testing.assert_array_equal(f["parent_ids"][()], gsff_map.parent_ids)
        assert (
            f.attrs["extractor"] == "aliked-n16"
            and f.attrs["max_size"] == 80
            and f.attrs["format_version"] == 1
        )


def test_features_h5_agrees_with_the_model_and_descriptors(written):
    gsff_map, folder = written
    rec = pycolmap.Reconstruction(folder / "sparse")
    expected = _entries(gsff_map)
    with h5py.File(folder / "descriptors.h5", "r") as fd, h5py.File(folder / "features.h5", "r") as ff:
        row_of_id = {int(i): r for r, i in enumerate(fd["point3D_ids"][()])}
        stored = fd["descriptors"][()]
        assert set(ff.keys()) == {"seq1", "c.png"} and set(ff["seq1"].keys()) == {"a.png", "b.png"}
        for image in rec.images.values():
            group = ff[image.name]
            keypoints, descriptors, scores = (
                group["keypoints"][()],
                group["descriptors"][()],
                group["scores"][()],
            )
            assert keypoints.dtype == np.float32 and descriptors.dtype == np.float16
            assert descriptors.shape == (DIM, image.num_points2D()) and keypoints.shape == (
                image.num_points2D(),
                2,
            )
            np.testing.assert_array_equal(
                group["image_size"][()],
                [rec.camera(image.camera_id).width, rec.camera(image.camera_id).height],
            )
            for i, point2D in enumerate(image.points2D):
                np.testing.assert_allclose(keypoints[i] + 0.5, point2D.xy, atol=1e-4)  # hloc = COLMAP - 0.5
                np.testing.assert_array_equal(descriptors[:, i], stored[row_of_id[point2D.point3D_id]])
                assert scores[i] == np.float32(expected[(point2D.point3D_id, image.name)][1])


def test_build_json_records_config_stats_and_counts(written):
    gsff_map, folder = written
    record = json.loads((folder / "build.json").read_text())
    assert record["format_version"] == 1 and record["extractor"] == "aliked-n16"
    assert record["config"] == gsff_map.config
    assert record["stats"] == {"timings_s": {"split": 0.25}, "counts": {"input": 1000}, "mean_W": 2.5}
    assert record["counts"] == {"points": NUM_POINTS, "views": 3, "observations": len(gsff_map.observations)}
    assert record["map_size_mb"] == pytest.approx((NUM_POINTS * 3 * 8 + NUM_POINTS * DIM * 2) / 1e6)
    assert record["mean_track_length"] == pytest.approx(len(gsff_map.observations) / NUM_POINTS)


def test_read_map_round_trip(written):
    gsff_map, folder = written
    loaded = read_map(folder, expected_extractor="aliked-n16")
    for name in ("point_ids", "xyz", "scores", "parent_ids", "rgb"):
        np.testing.assert_array_equal(getattr(loaded, name), getattr(gsff_map, name), err_msg=name)
    assert loaded.descriptors.dtype == np.float32
    np.testing.assert_allclose(loaded.descriptors, gsff_map.descriptors, atol=2e-3)
    np.testing.assert_allclose(np.linalg.norm(loaded.descriptors, axis=1), 1.0, atol=1e-6)
    assert (loaded.extractor, loaded.max_size) == ("aliked-n16", 80)
    assert loaded.config == gsff_map.config and loaded.stats["timings_s"] == {"split": 0.25}
    for a, b in zip(loaded.views, gsff_map.views, strict=True):
        assert (a.name, a.image_path, a.width, a.height, a.source_size) == (
            b.name,
            b.image_path,
            b.width,
            b.height,
            b.source_size,
        )
        np.testing.assert_allclose(a.K, b.K, atol=1e-12)
        np.testing.assert_allclose(a.cam_from_world, b.cam_from_world, atol=1e-12)
    for name in ("offsets", "view_ids", "pixels_xy", "weights"):
        np.testing.assert_array_equal(
            getattr(loaded.observations, name), getattr(gsff_map.observations, name)
        )


def test_read_without_tracks_needs_no_features_file(written, tmp_path):
    _, folder = written
    copy = shutil.copytree(folder, tmp_path / "map")
    (copy / "features.h5").unlink()
    loaded = read_map(copy, with_tracks=False)
    assert loaded.observations is None and len(loaded.views) == 3 and len(loaded) == NUM_POINTS
    with pytest.raises(MapFormatError, match="features.h5 is missing"):
        read_map(copy)


def test_existing_folder_and_overwrite(written, tmp_path):
    gsff_map, _ = written
    out = write_map(gsff_map, tmp_path / "map")
    with pytest.raises(OutputExistsError):
        write_map(gsff_map, out)
    other = make_map(seed=1)
    write_map(other, out, overwrite=True)
    np.testing.assert_array_equal(read_map(out).xyz, other.xyz)
    (tmp_path / "notes").mkdir()
    (tmp_path / "notes" / "keep.txt").write_text("k")
    with pytest.raises(OutputExistsError, match="not a map folder"):
        write_map(gsff_map, tmp_path / "notes", overwrite=True)
    assert (tmp_path / "notes" / "keep.txt").exists()


@pytest.mark.parametrize("overwrite", [False, True])
def test_failure_mid_write_leaves_nothing_behind(written, tmp_path, monkeypatch, overwrite):
    gsff_map, _ = written
    out = tmp_path / "map"
    if overwrite:
        old = make_map(seed=2)
        write_map(old, out)

    def fail_half_way(path, *args):
        h5py.File(path, "w").close()
        raise RuntimeError("disk full")

    monkeypatch.setattr(hloc_export, "_write_features", fail_half_way)
    with pytest.raises(RuntimeError, match="disk full"):
        write_map(gsff_map, out, overwrite=overwrite)
    assert [p.name for p in tmp_path.iterdir()] == (["map"] if overwrite else [])
    if overwrite:
        monkeypatch.undo()
        np.testing.assert_array_equal(read_map(out).xyz, old.xyz)


@pytest.mark.parametrize(
    "damage, message",
    [
        (lambda d: shutil.rmtree(d), "no such map folder"),
        (lambda d: (d / "descriptors.h5").unlink(), "descriptors.h5 is missing"),
        (lambda d: (d / "sparse" / "points3D.bin").unlink(), "points3D.bin is missing"),
        (lambda d: (d / "build.json").write_text("{"), "build.json: unreadable"),
        (lambda d: (d / "build.json").write_text('{"format_version": 99}'), "format version 99"),
        (lambda d: _edit_h5(d, lambda f: f.attrs.__setitem__("format_version", 0)), "format version 0"),
        (
            lambda d: _edit_h5(d, lambda f: f.__delitem__("scores")),
            "descriptors.h5: unreadable or incomplete",
        ),
        (lambda d: _edit_h5(d, lambda f: f["point3D_ids"].__setitem__(0, 999)), "different point3D ids"),
        (
            lambda d: _edit_h5(
                d, lambda f: f.__delitem__("rgb") or f.create_dataset("rgb", data=np.zeros((3, 3)))
            ),
            "GSFFMap.rgb: shape",
        ),
        (lambda d: (d / "descriptors.h5").write_bytes(b"not hdf5"), "descriptors.h5: unreadable"),
        # descriptors.h5 of another build than build.json or sparse/ beside it
        (lambda d: _edit_h5(d, lambda f: f.attrs.__setitem__("extractor", "disk")),
         r"descriptors.h5 has extractor 'disk' but build.json records 'aliked-n16'"),
        (lambda d: _replace_h5(d, "descriptors", np.eye(NUM_POINTS, 8, dtype=np.float16) + 0.5),
         rf"descriptors.h5 has descriptor dimension 8 but build.json records {DIM}"),
        (lambda d: _edit_build(d, lambda r: r["counts"].__setitem__("points", NUM_POINTS - 1)),
         rf"descriptors.h5 has point count {NUM_POINTS} but build.json records {NUM_POINTS - 1}"),
        (lambda d: _edit_h5(d, lambda f: f["xyz"].__setitem__(7, f["xyz"][7] + [0, 0.01, 0])),
         r"point3D \d+ is at .* in descriptors.h5 but at .* in sparse/"),
    ],
)
def test_bad_folders_raise_map_format_error(written, tmp_path, damage, message):
    _, folder = written
    copy = shutil.copytree(folder, tmp_path / "map")
    damage(copy)
    with pytest.raises(MapFormatError, match=message) as info:
        read_map(copy)
    assert str(copy) in str(info.value)


def _edit_h5(folder: Path, edit) -> None:
    with h5py.File(folder / "descriptors.h5", "r+") as f:
        edit(f)


def _edit_build(folder: Path, edit) -> None:
    record = json.loads((folder / "build.json").read_text())
    edit(record)
    (folder / "build.json").write_text(json.dumps(record))


def _replace_h5(folder: Path, name: str, data) -> None:
    _edit_h5(folder, lambda f: f.__delitem__(name) or f.create_dataset(name, data=data))


def test_another_extractor_is_an_error_naming_both(written):
    _, folder = written
    with pytest.raises(MapFormatError, match="'aliked-n16'.*'disk'.*--extractor disk"):
        read_map(folder, expected_extractor="disk")


def test_export_needs_a_track_for_every_point_and_a_pinhole_K(tmp_path):
    gsff_map = make_map()
    obs = gsff_map.observations
    first = int(obs.counts[0])
    no_track = GSFFMap(
        point_ids=gsff_map.point_ids,
        xyz=gsff_map.xyz,
        descriptors=gsff_map.descriptors,
        extractor="disk",
        max_size=80,
        views=gsff_map.views,
        observations=Observations(
            np.concatenate([[0], obs.offsets[1:] - first]),
            obs.view_ids[first:],
            obs.pixels_xy[first:],
            obs.weights[first:],
        ),
    )
    with pytest.raises(MapFormatError, match=f"first ids \\[{gsff_map.point_ids[0]}\\]"):
        write_map(no_track, tmp_path / "map")
    skewed = [
        View(
            v.name,
            v.image_path,
            v.K + np.array([[0, 0.1, 0], [0, 0, 0], [0, 0, 0]]),
            v.cam_from_world,
            v.width,
            v.height,
        )
        for v in gsff_map.views
    ]
    with pytest.raises(MapFormatError, match="not a pinhole"):
        write_map(
            GSFFMap(
                xyz=gsff_map.xyz,
                descriptors=gsff_map.descriptors,
                extractor="disk",
                max_size=80,
                views=skewed,
                observations=obs,
            ),
            tmp_path / "map",
        )
    assert not any(tmp_path.iterdir())


def test_map_defaults_size_and_descriptor_tensor():
    rng = np.random.default_rng(4)
    descriptors = torch.nn.functional.normalize(torch.from_numpy(rng.normal(size=(7, 128))).float(), dim=1)
    gsff_map = GSFFMap(
        xyz=torch.from_numpy(rng.normal(size=(7, 3))), descriptors=descriptors, extractor="disk", max_size=640
    )
    assert len(gsff_map) == 7 and gsff_map.descriptor_dim == 128 and gsff_map.xyz.dtype == np.float64
    np.testing.assert_array_equal(gsff_map.point_ids, np.arange(1, 8))
    np.testing.assert_array_equal(gsff_map.parent_ids, -np.ones(7))
    assert gsff_map.size_mb() == pytest.approx((7 * 3 * 8 + 7 * 128 * 2) / 1e6)
    prepared = gsff_map.descriptors_on("cpu")
    tensor = prepared.descriptors
    assert tensor.dtype == torch.float32 and prepared is gsff_map.descriptors_on("cpu")
    torch.testing.assert_close(tensor, descriptors)


def test_flat_pixels_become_colmap_centres():
    obs = Observations.from_flat_pixels(
        offsets=[0, 2, 3],
        view_ids=[0, 1, 1],
        pixels=[3 * 10 + 7, 0, 5 * 4 + 3],
        weights=[0.5, 0.2, 0.9],
        view_widths=[10, 4],
    )
    np.testing.assert_array_equal(obs.pixels_xy, [[7.5, 3.5], [0.5, 0.5], [3.5, 5.5]])
    np.testing.assert_array_equal(obs.counts, [2, 1])
    np.testing.assert_array_equal(obs.point_rows, [0, 0, 1])


@pytest.mark.parametrize(
    "change, message",
    [
        (dict(descriptors=np.ones((NUM_POINTS, DIM))), "L2-normalised"),
        (dict(point_ids=np.ones(NUM_POINTS, dtype=np.int64)), "unique positive"),
        (dict(xyz=np.zeros((NUM_POINTS, 2))), r"xyz: shape \(50, 2\), expected \(\*, 3\)"),
        (dict(rgb=np.full((NUM_POINTS, 3), 300)), "0..255"),
        (dict(views=[]), "must index the 0 views"),
        (dict(extractor=""), "extractor"),
    ],
)
def test_invalid_maps_are_rejected(change, message):
    base = make_map()
    fields = {
        name: getattr(base, name)
        for name in (
            "point_ids",
            "xyz",
            "descriptors",
            "scores",
            "parent_ids",
            "rgb",
            "extractor",
            "max_size",
            "views",
            "observations",
        )
    }
    with pytest.raises(MapFormatError, match=message):
        GSFFMap(**{**fields, **change})


def test_invalid_observations_are_rejected():
    view = View("a.png", Path("a.png"), np.eye(3), np.eye(4), 10, 10)
    kwargs = dict(
        xyz=np.zeros((1, 3)), descriptors=np.ones((1, 1)), extractor="disk", max_size=10, views=[view]
    )
    with pytest.raises(MapFormatError, match="increase strictly"):
        Observations([0, 2], [0, 0], [[1, 1], [2, 2]], [0.5, 0.5])
    with pytest.raises(MapFormatError, match="inside their view"):
        GSFFMap(**kwargs, observations=Observations([0, 1], [0], [[10.5, 1]], [0.5]))
    with pytest.raises(MapFormatError, match="1 points, the map has 2"):
        GSFFMap(
            **{**kwargs, "xyz": np.zeros((2, 3)), "descriptors": np.ones((2, 1))},
            observations=Observations([0, 1], [0], [[1, 1]], [0.5]),
        )



def test_strongest_keeps_each_points_largest_weights_in_view_order():
    # point 0: 4 views, weights 0.2 0.9 0.5 0.9 -> the two 0.9 (views 1 and 3); point 1: one view; point 2: 0.3 0.7
    obs = Observations(offsets=[0, 4, 5, 7], view_ids=[0, 1, 2, 3, 2, 0, 3],
                       pixels_xy=np.arange(14, dtype=np.float64).reshape(7, 2),
                       weights=[0.2, 0.9, 0.5, 0.9, 0.4, 0.3, 0.7])
    two = obs.strongest(2)
    assert two.offsets.tolist() == [0, 2, 3, 5]
    assert two.view_ids.tolist() == [1, 3, 2, 0, 3]
    assert two.weights.tolist() == pytest.approx([0.9, 0.9, 0.4, 0.3, 0.7])
    assert two.pixels_xy.tolist() == obs.pixels_xy[[1, 3, 4, 5, 6]].tolist()
    one = obs.strongest(1)  # a tie goes to the lower view id
    assert one.view_ids.tolist() == [1, 2, 3]
    assert obs.strongest(10).view_ids.tolist() == obs.view_ids.tolist()
