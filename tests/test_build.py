"""The map builder end to end on the tiny synthetic scene (through ``gsff demo``), and its bad-input behaviour."""

from __future__ import annotations

import json
import shutil

import h5py
import numpy as np
import pycolmap
import pytest
import torch

from gsff_plugin.errors import FrameMismatchError, InputFileError, OutputExistsError

pytestmark = pytest.mark.slow


def test_demo_localizes_every_query_within_5cm_5deg(demo_run):
    out_dir, summary = demo_run
    assert summary["num_queries"] > 0
    assert summary["num_localized"] == summary["num_queries"]
    assert summary["recall"]["5cm5deg"] == 1.0
    assert "recall at 5 cm / 5 deg | 100.0 %" in (out_dir / "demo.md").read_text()


def test_exported_model_tracks_are_argmax_pixels_inside_the_gaussians_footprint(demo_run):
    from gsff_plugin.adapters import load_gaussians
    from gsff_plugin.adapters.map_io import read_map

    from gsff_plugin import raster
    from gsff_plugin.splitting import split_gaussians

    out_dir, _ = demo_run
    gsff_map = read_map(out_dir / "map")
    rec = pycolmap.Reconstruction(out_dir / "map" / "sparse")
    assert rec.num_points3D() == len(gsff_map) > 0
    assert sorted(rec.points3D) == sorted(gsff_map.point_ids.tolist())

    # The map's Gaussians: split children of the scene's Gaussians, found by parent id and centre.
    children, _ = split_gaussians(load_gaussians(out_dir / "scene" / "gaussians.ply"), beta=1.4)
    candidates = 3 * torch.as_tensor(gsff_map.parent_ids)[:, None] + torch.arange(3)
    gaps = (children.means[candidates].double() - torch.as_tensor(gsff_map.xyz)[:, None]).norm(dim=2)
    assert float(gaps.min(dim=1).values.max()) < 1e-6
    map_gaussians = children[candidates.gather(1, gaps.argmin(dim=1, keepdim=True)).squeeze(1)]

    image_ids = {image.name: image_id for image_id, image in rec.images.items()}
    obs = gsff_map.observations
    checked = 0
    for row, point_id in enumerate(gsff_map.point_ids.tolist()):
        track = rec.points3D[point_id].track
        entries = range(obs.offsets[row], obs.offsets[row + 1])
        assert track.length() == len(entries) > 0
        stored = {image_ids[gsff_map.views[obs.view_ids[e]].name]: obs.pixels_xy[e] for e in entries}
        for element in track.elements:
            xy = rec.images[element.image_id].points2D[element.point2D_idx].xy
            np.testing.assert_array_equal(xy, stored[element.image_id])
            assert np.all(xy % 1 == 0.5)  # pixel centres, COLMAP convention
            checked += 1
    assert checked == len(obs.view_ids)

    # Each observation pixel lies inside the 3-sigma footprint of its Gaussian in that view.
    for view_id, view in enumerate(gsff_map.views):
        entries = np.flatnonzero(obs.view_ids == view_id)
        rows = torch.as_tensor(obs.point_rows[entries])
        projected = raster.project(map_gaussians[rows], view.K, view.cam_from_world, view.width, view.height)
        d = torch.as_tensor(obs.pixels_xy[entries]) - projected.means2d.double()
        a, b, c = projected.conics.double().unbind(1)
        mahalanobis = a * d[:, 0] ** 2 + 2 * b * d[:, 0] * d[:, 1] + c * d[:, 1] ** 2
        assert bool(projected.valid.all()) and float(mahalanobis.max()) <= 9.0


def test_descriptor_files_agree_and_build_record_is_complete(demo_run):
    out_dir, summary = demo_run
    map_dir = out_dir / "map"
    rec = pycolmap.Reconstruction(map_dir / "sparse")
    with h5py.File(map_dir / "descriptors.h5") as f:
        rows = {int(i): r for r, i in enumerate(f["point3D_ids"][()])}
        descriptors = f["descriptors"][()]
    norms = np.linalg.norm(descriptors.astype(np.float32), axis=1)
    np.testing.assert_allclose(norms, 1.0, atol=2e-3)
    with h5py.File(map_dir / "features.h5") as f:
        for image in rec.images.values():
            group = f[image.name]
            keypoints, image_descriptors = group["keypoints"][()], group["descriptors"][()]
            assert keypoints.shape[0] == image_descriptors.shape[1] == len(image.points2D)
            for k, point2d in enumerate(image.points2D):
                np.testing.assert_allclose(keypoints[k], point2d.xy - 0.5)  # hloc: pixel centres at integers
                np.testing.assert_array_equal(image_descriptors[:, k], descriptors[rows[point2d.point3D_id]])
    record = json.loads((map_dir / "build.json").read_text())
    stats = record["stats"]
    assert set(stats["timings"]) >= {"split", "pre_filter", "aggregation", "sampling", "registration"}
    counts = stats["counts"]
    assert counts["input"] >= counts["after_prefilter"] and counts["children"] == 3 * counts["after_prefilter"]
    assert counts["valid"] >= counts["selected"] == summary["map_points"]
    assert record["config"]["method"] == "split" and record["config"]["beta"] == 1.4


def test_gaussians_in_another_frame_stop_the_build_with_a_clear_error(demo_run, tmp_path):
    from gsff_plugin.adapters import load_gaussians, write_ply

    from gsff_plugin.pipelines.build import build_map

    scene = demo_run[0] / "scene"
    gaussians = load_gaussians(scene / "gaussians.ply")
    gaussians.means = gaussians.means * 0.01 + 1000.0  # a normalised, shifted frame
    write_ply(tmp_path / "moved.ply", gaussians)
    with pytest.raises(FrameMismatchError, match="coordinate frame"):
        build_map(scene / "sparse", scene / "images", tmp_path / "moved.ply", tmp_path / "map", device="cpu")
    assert not (tmp_path / "map").exists()


@pytest.mark.parametrize("damage", ["missing", "unreadable"])
def test_bad_training_image_fails_before_any_work(demo_run, tmp_path, monkeypatch, damage):
    import gsff_plugin.pipelines.build as build

    scene = demo_run[0] / "scene"
    images = tmp_path / "images"
    shutil.copytree(scene / "images", images)
    victim = images / "train" / "0003.png"
    if damage == "missing":
        victim.unlink()
    else:
        victim.write_bytes(b"not an image")

    def no_work(*args, **kwargs):
        raise AssertionError("heavy work started before the inputs were checked")

    monkeypatch.setattr(build, "select_map_gaussians", no_work)
    with pytest.raises(InputFileError, match="0003.png"):
        build.build_map(scene / "sparse", images, scene / "gaussians.ply", tmp_path / "map", device="cpu")
    assert not (tmp_path / "map").exists()


def test_interrupted_build_leaves_no_map_and_existing_output_is_kept(demo_run, tmp_path, monkeypatch):
    import gsff_plugin.pipelines.build as build

    scene = demo_run[0] / "scene"

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(build, "register_descriptors", interrupted)
    with pytest.raises(KeyboardInterrupt):
        build.build_map(scene / "sparse", scene / "images", scene / "gaussians.ply", tmp_path / "map",
                        device="cpu", method="plug", anchors=64)
    assert list(tmp_path.iterdir()) == []

    existing = demo_run[0] / "map"
    with pytest.raises(OutputExistsError, match="--overwrite"):
        build.build_map(scene / "sparse", scene / "images", scene / "gaussians.ply", existing, device="cpu")
