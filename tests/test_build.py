"""The map builder end to end on the tiny synthetic scene (through ``gsff demo``), and its bad-input behaviour."""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import h5py
import numpy as np
import pycolmap
import pytest
import torch

from gsff_plugin.config import BuildConfig, RunSettings
from gsff_plugin.errors import FrameMismatchError, InputFileError, OutputExistsError

CPU = RunSettings(device="cpu")

pytestmark = pytest.mark.slow


def test_demo_localizes_every_query_within_5cm_5deg(demo_run):
    out_dir, summary = demo_run
    assert summary["num_queries"] > 0
    assert summary["num_localized"] == summary["num_queries"]
    assert summary["recall"]["5cm5deg"] == 1.0
    assert "recall at 5 cm / 5 deg | 100.0 %" in (out_dir / "demo.md").read_text()


def test_exported_model_tracks_are_argmax_pixels_inside_the_gaussians_footprint(demo_run):
    """The paper's tracks: a point the point refinement did not move is its Gaussian's centre, and its tracks are
    the argmax pixel centres, inside the Gaussian's footprint (moved points: ``test_point_refinement``)."""
    from gsff_plugin.adapters import load_gaussians
    from gsff_plugin.adapters.map_io import read_map

    from gsff_plugin import raster
    from gsff_plugin.build.split import split_gaussians

    out_dir, _ = demo_run
    gsff_map = read_map(out_dir / "map")
    rec = pycolmap.Reconstruction(out_dir / "map" / "sparse")
    assert rec.num_points3D() == len(gsff_map) > 0
    assert sorted(rec.points3D) == sorted(gsff_map.point_ids.tolist())

    # The map's Gaussians: split children of the scene's Gaussians, found by parent id and centre.
    children, _ = split_gaussians(load_gaussians(out_dir / "scene" / "gaussians.ply"), beta=1.4)
    candidates = 3 * torch.as_tensor(gsff_map.parent_ids)[:, None] + torch.arange(3)
    gaps = (children.means[candidates].double() - torch.as_tensor(gsff_map.xyz)[:, None]).norm(dim=2)
    at_centre = (gaps.min(dim=1).values < 1e-6).numpy()
    assert int((~at_centre).sum()) == gsff_map.stats["point_refinement"]["points_moved"] < len(gsff_map) // 2
    map_gaussians = children[candidates.gather(1, gaps.argmin(dim=1, keepdim=True)).squeeze(1)]

    image_ids = {image.name: image_id for image_id, image in rec.images.items()}
    obs = gsff_map.observations
    checked = 0
    for row, point_id in enumerate(gsff_map.point_ids.tolist()):
        if not at_centre[row]:
            continue
        track = rec.points3D[point_id].track
        entries = range(obs.offsets[row], obs.offsets[row + 1])
        assert track.length() == len(entries) > 0
        stored = {image_ids[gsff_map.views[obs.view_ids[e]].name]: obs.pixels_xy[e] for e in entries}
        for element in track.elements:
            xy = rec.images[element.image_id].points2D[element.point2D_idx].xy
            np.testing.assert_array_equal(xy, stored[element.image_id])
            assert np.all(xy % 1 == 0.5)  # pixel centres, COLMAP convention
            checked += 1
    assert checked == int(obs.counts[at_centre].sum()) > 0

    # Each observation pixel lies inside the 3-sigma footprint of its Gaussian in that view.
    for view_id, view in enumerate(gsff_map.views):
        entries = np.flatnonzero((obs.view_ids == view_id) & at_centre[obs.point_rows])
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
    assert record["config"]["method"] == "split" and record["config"]["split"]["beta"] == 1.4


def test_gaussians_in_another_frame_stop_the_build_with_a_clear_error(demo_run, tmp_path):
    from gsff_plugin.adapters import load_gaussians, write_ply

    from gsff_plugin.pipelines.build import build_map

    scene = demo_run[0] / "scene"
    gaussians = load_gaussians(scene / "gaussians.ply")
    gaussians.means = gaussians.means * 0.01 + 1000.0  # a normalised, shifted frame
    write_ply(tmp_path / "moved.ply", gaussians)
    with pytest.raises(FrameMismatchError, match="coordinate frame"):
        build_map(scene / "sparse", scene / "images", tmp_path / "moved.ply", tmp_path / "map", run=CPU)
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
        build.build_map(scene / "sparse", images, scene / "gaussians.ply", tmp_path / "map", run=CPU)
    assert not (tmp_path / "map").exists()


def test_interrupted_build_leaves_no_map_and_existing_output_is_kept(demo_run, tmp_path, monkeypatch):
    import gsff_plugin.pipelines.build as build

    scene = demo_run[0] / "scene"

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(build, "register_descriptors", interrupted)
    with pytest.raises(KeyboardInterrupt):
        build.build_map(scene / "sparse", scene / "images", scene / "gaussians.ply", tmp_path / "map",
                        config=BuildConfig.preset("plug", select={"anchors": 64}), run=CPU)
    assert list(tmp_path.iterdir()) == []

    existing = demo_run[0] / "map"
    with pytest.raises(OutputExistsError, match="--overwrite"):
        build.build_map(scene / "sparse", scene / "images", scene / "gaussians.ply", existing, run=CPU)


@pytest.fixture
def scene_copy(demo_run, tmp_path):
    """A writable copy of the demo scene in tmp_path/scene (files hard-linked: replacing one never touches the
    session's scene; the COLMAP folder is copied)."""
    import os

    source, scene = demo_run[0] / "scene", tmp_path / "scene"
    shutil.copytree(source, scene, copy_function=os.link, ignore=shutil.ignore_patterns("sparse"))
    shutil.copytree(source / "sparse", scene / "sparse")
    return scene


@pytest.fixture
def no_work(monkeypatch):
    """``gsff_plugin.build`` with its heavy work replaced by an AssertionError."""
    import gsff_plugin.pipelines.build as build

    def fail(*args, **kwargs):
        raise AssertionError("heavy work started before the inputs and the output were checked")

    monkeypatch.setattr(build, "select_map_gaussians", fail)
    return build


def _build(build, scene, out, overwrite=False, **settings):
    return build.build_map(scene / "sparse", scene / "images", scene / "gaussians.ply", out,
                           config=BuildConfig().with_(**settings), run=RunSettings(device="cpu", overwrite=overwrite))


@pytest.mark.parametrize("target, reason", [
    ("gaussians.ply", "is the 3DGS file"),
    ("sparse", "is the COLMAP folder"),
    ("images", "is the images folder"),
    ("images/train", "lies inside the images folder"),
    ("sparse/map", "lies inside the COLMAP folder"),
    (".", "holds the 3DGS file"),
])
def test_an_output_on_an_input_is_refused_before_work(scene_copy, no_work, target, reason):
    from gsff_plugin.errors import GSFFError

    before = sorted(p.relative_to(scene_copy) for p in scene_copy.rglob("*"))
    with pytest.raises(GSFFError, match=reason):
        _build(no_work, scene_copy, scene_copy / target, overwrite=True)
    assert sorted(p.relative_to(scene_copy) for p in scene_copy.rglob("*")) == before


@pytest.mark.parametrize("kind", ["file", "folder"])
def test_overwrite_replaces_only_a_map_folder(scene_copy, tmp_path, no_work, kind):
    out = tmp_path / "out"
    if kind == "file":
        out.write_text("the user's notes")
        match = "is a file, not a map folder"
    else:
        out.mkdir()
        (out / "notes.txt").write_text("the user's notes")
        match = "not a map folder .no build.json"
    with pytest.raises(OutputExistsError, match=match):
        _build(no_work, scene_copy, out, overwrite=True)
    assert (out if kind == "file" else out / "notes.txt").read_text() == "the user's notes"


@pytest.mark.parametrize("case, match", [
    ("dangling", "symbolic link to .*does not exist"),
    ("under_file", "is a file, not a folder, so nothing can be created under it"),
    ("unwritable", "cannot create anything in /proc"),
    ("too_long", "longer than the 255 bytes"),
])
def test_output_problems_are_found_before_work(scene_copy, tmp_path, no_work, case, match):
    from gsff_plugin.errors import OutputPathError

    out = {"dangling": tmp_path / "link", "under_file": tmp_path / "notes.txt" / "map",
           "unwritable": Path("/proc/gsff-map"), "too_long": tmp_path / ("m" * 256)}[case]
    if case == "dangling":
        out.symlink_to(tmp_path / "nowhere")
    if case == "under_file":
        out.parent.write_text("n")
    with pytest.raises(OutputPathError, match=match):
        _build(no_work, scene_copy, out)


def test_a_killed_builds_temporary_is_removed_and_a_foreign_one_reported(scene_copy, tmp_path, no_work, caplog):
    import json
    import os
    import socket
    import subprocess
    import sys

    from gsff_plugin import logger

    child = subprocess.Popen([sys.executable, "-c", "pass"])
    child.wait()
    killed = tmp_path / ".map.0123456789ab.tmp"
    (killed / "sparse").mkdir(parents=True)
    (killed / ".gsff-owner.json").write_text(json.dumps({"host": socket.gethostname(), "pid": child.pid}))
    foreign = tmp_path / ".map.abcdefabcdef.tmp"
    foreign.mkdir()
    logger.addHandler(caplog.handler)
    try:
        with pytest.raises(AssertionError, match="heavy work"):
            _build(no_work, scene_copy, tmp_path / "map")
    finally:
        logger.removeHandler(caplog.handler)
    assert not killed.exists() and foreign.is_dir()
    assert any(str(foreign) in r.getMessage() and r.levelname == "WARNING" for r in caplog.records)
    assert os.path.basename(str(killed)) not in " ".join(r.getMessage() for r in caplog.records
                                                          if r.levelname == "WARNING")


def _cut(path, keep):
    data = path.read_bytes()
    path.write_bytes(data[: keep if keep >= 0 else len(data) + keep])


@pytest.mark.parametrize("damage", ["truncated_png", "truncated_jpeg", "aspect", "empty"])
def test_images_are_decoded_at_their_cameras_size_before_any_work(scene_copy, no_work, damage):
    import cv2

    victim = scene_copy / "images" / "train" / "0003.png"
    image = cv2.imread(str(victim))
    victim.unlink()  # a hard link: the session's scene keeps its file
    if damage == "truncated_png":
        victim.write_bytes(cv2.imencode(".png", image)[1].tobytes())
        _cut(victim, -5000)
    elif damage == "truncated_jpeg":
        victim.write_bytes(cv2.imencode(".jpg", image)[1].tobytes())  # content decides, not the name
        _cut(victim, 3 * victim.stat().st_size // 4)
    elif damage == "aspect":
        cv2.imwrite(str(victim), cv2.resize(image, (image.shape[1], image.shape[0] // 2)))
    else:
        victim.write_bytes(b"")
    match = {"truncated_png": "truncated PNG", "truncated_jpeg": "truncated JPEG", "aspect": "aspect ratio",
             "empty": "empty file"}[damage]
    with pytest.raises(InputFileError, match=f"0003.png.*{match}"):
        _build(no_work, scene_copy, scene_copy.parent / "map")


FRAMES = "different coordinate frames.*--allow-misaligned"


@pytest.mark.parametrize("change, message", [
    ("scale 10", FRAMES), ("scale 1.3", FRAMES), ("shift 0.3", FRAMES),
    ("focal 1e9", r"do not fit: the camera of .* has a focal length of 1e\+09 px for a 640x480 image \(a 3.7e-05 deg "
                  r"field of view\): check the COLMAP cameras' intrinsics"),
    ("10 Gaussians", r"do not fit: the 3DGS holds only 10 Gaussians \(a trained one has thousands or more\)"),
])
def test_misaligned_gaussians_stop_the_build_unless_allowed(scene_copy, no_work, change, message):
    # each named as what it is: another frame, absurd intrinsics, a 3DGS far too small
    import pycolmap
    from gsff_plugin.adapters import load_gaussians, similarity_transform, write_ply

    if change == "focal 1e9":
        rec = pycolmap.Reconstruction(scene_copy / "sparse")
        for camera in rec.cameras.values():
            camera.params = [1e9, 1e9, *camera.params[2:]]
        rec.write(scene_copy / "sparse")
    else:
        gaussians = load_gaussians(scene_copy / "gaussians.ply")
        (scene_copy / "gaussians.ply").unlink()
        if change == "10 Gaussians":
            write_ply(scene_copy / "gaussians.ply", gaussians[:10])
        else:
            scale, shift = (float(change.split()[1]), 0.0) if change.startswith("scale") else (1.0, 0.3)
            write_ply(scene_copy / "gaussians.ply", similarity_transform(gaussians, scale, np.eye(3), [shift, 0, 0]))
    with pytest.raises(FrameMismatchError, match=message):
        _build(no_work, scene_copy, scene_copy.parent / "map")
    with pytest.raises(AssertionError, match="heavy work"):  # allowed: the build goes on
        _build(no_work, scene_copy, scene_copy.parent / "map", allow_misaligned=True)


@pytest.mark.parametrize("share", [0.1, 1.0])
def test_gaussians_far_larger_than_the_scene_stop_the_build_before_the_rasterizer_unless_allowed(scene_copy, no_work,
                                                                                                  share):
    # before: a warning, then a 12-point map and exit 0 (all of them: 233 s and 7 GB instead of 28 s and 1.9)
    from gsff_plugin.adapters import load_gaussians, write_ply

    from gsff_plugin.errors import InvalidGaussiansError

    gaussians = load_gaussians(scene_copy / "gaussians.ply")
    count = round(share * len(gaussians))
    gaussians.log_scales[:count] += 30.0  # 30 log-units: scales stored without their log, say
    (scene_copy / "gaussians.ply").unlink()
    write_ply(scene_copy / "gaussians.ply", gaussians)
    with pytest.raises(InvalidGaussiansError, match=rf"{100 * count / len(gaussians):.1f}% of the {len(gaussians)} "
                                                    r"Gaussians are over 100 times larger than the whole scene "
                                                    r"\(.* units across\).*--allow-large-gaussians"):
        _build(no_work, scene_copy, scene_copy.parent / "map")
    with pytest.raises(AssertionError, match="heavy work"):  # allowed: the build goes on
        _build(no_work, scene_copy, scene_copy.parent / "map", allow_large_gaussians=True, allow_misaligned=True)


def test_build_stops_on_max_size_too_small_and_cuda_without_a_gpu(scene_copy, no_work):
    from gsff_plugin.errors import InvalidConfigError

    with pytest.raises(InvalidConfigError, match="max_size = 8 px is too small.*at least 32"):
        _build(no_work, scene_copy, scene_copy.parent / "map", register={"max_size": 8})
    if not torch.cuda.is_available():
        with pytest.raises(InvalidConfigError, match="--device cuda"):
            no_work.build_map(scene_copy / "sparse", scene_copy / "images", scene_copy / "gaussians.ply",
                              scene_copy.parent / "map", run=RunSettings(device="cuda"))


def test_a_map_far_smaller_than_asked_says_why_and_one_of_a_handful_of_points_is_refused(scene_copy, tmp_path,
                                                                                           caplog):
    import math

    from gsff_plugin.adapters import load_gaussians, write_ply

    from gsff_plugin import logger
    from gsff_plugin.errors import InvalidGaussiansError
    from gsff_plugin.pipelines.before_registration import MIN_MAP_POINTS
    from gsff_plugin.pipelines.build import build_map

    gaussians = load_gaussians(scene_copy / "gaussians.ply")[::20]
    gaussians.log_scales = gaussians.log_scales + math.log(30.0)  # blobs far larger than the room's details
    (scene_copy / "gaussians.ply").unlink()
    write_ply(scene_copy / "gaussians.ply", gaussians)

    def build(out, anchors, tau):
        return build_map(scene_copy / "sparse", scene_copy / "images", scene_copy / "gaussians.ply", out, run=CPU,
                         config=BuildConfig.preset("plug", select={"anchors": anchors}, aggregate={"tau": tau},
                                                   register={"extractor": "aliked-t16", "max_size": 64}))

    # a handful of points (before: written, exit 0): refused, with why, and nothing written
    with pytest.raises(InvalidGaussiansError, match=r"map is not written: the map has only (\d+) points for 2048 "
                                                    r"anchors: .* Gaussians reach .*confidence gate passes") as error:
        build(tmp_path / "map", 2048, 0.1)
    assert int(re.search(r"only (\d+) points", str(error.value)).group(1)) < MIN_MAP_POINTS
    assert not (tmp_path / "map").exists()
    # more points, still far fewer than asked: written, with the note in build.json and a warning
    logger.addHandler(caplog.handler)
    try:
        gsff_map = build(tmp_path / "map2", 20000, 0.05)
    finally:
        logger.removeHandler(caplog.handler)
    record = json.loads((tmp_path / "map2" / "build.json").read_text())
    counts, note = record["stats"]["counts"], record["stats"]["small_map"]
    assert MIN_MAP_POINTS <= counts["selected"] == len(gsff_map) < 0.05 * min(20000, counts["input"])
    assert f"only {len(gsff_map)} points for 20000 anchors" in note
    assert f"{counts['after_prefilter']} of the {counts['input']} Gaussians reach" in note
    assert any(r.levelname == "WARNING" and r.getMessage() == note for r in caplog.records)
    assert record["config"]["allow_misaligned"] is False and record["stats"]["alignment"]["likely_misaligned"] is False


def test_nerfstudio_export_builds_with_the_transforms_option(scene_copy, tmp_path, monkeypatch):
    import re

    from gsff_plugin.adapters import load_gaussians, similarity_transform, write_ply

    import gsff_plugin.pipelines.build as build
    from gsff_plugin.cli import build_parser, main

    rotation = np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])
    translation, scale = np.array([0.1, -0.2, 0.3]), 0.5
    ns = similarity_transform(load_gaussians(scene_copy / "gaussians.ply"), scale, rotation, scale * translation)
    write_ply(tmp_path / "ns" / "splat.ply", ns)
    ply = (tmp_path / "ns" / "splat.ply").read_bytes().replace(b"ply\n", b"ply\ncomment Generated by Nerstudio\n", 1)
    (tmp_path / "ns" / "splat.ply").write_bytes(ply)
    transforms = tmp_path / "transforms.json"
    transforms.write_text(json.dumps({"transform": np.c_[rotation, translation].tolist(), "scale": scale}))
    args = ["build", "--colmap", str(scene_copy / "sparse"), "--images", str(scene_copy / "images"),
            "--gaussians", str(tmp_path / "ns" / "splat.ply"), "--out", str(tmp_path / "map"), "--device", "cpu"]

    with pytest.raises(InputFileError) as error:
        build.build_map(*[args[i] for i in (2, 4, 6, 8)], run=CPU)
    options = set(re.findall(r"--[a-z][a-z-]+", str(error.value)))
    known = {o for a in build_parser()._subparsers._group_actions[0].choices["build"]._actions
             for o in a.option_strings}
    assert options and options <= known  # the message only names options gsff build has

    captured = {}

    class Stop(Exception):
        pass

    def stop(gaussians, *settings, **kwargs):
        captured["means"] = gaussians.means
        raise Stop

    monkeypatch.setattr(build, "select_map_gaussians", stop)
    with pytest.raises(Stop):
        main([*args, "--transforms", str(transforms)])
    original = load_gaussians(scene_copy / "gaussians.ply").means
    assert torch.allclose(captured["means"], original, atol=1e-4)


def test_demo_checks_the_device_and_its_folder_first_and_leaves_nothing_on_failure(demo_run, demo_scene, tmp_path):
    from gsff_plugin.errors import GSFFError
    from gsff_plugin.pipelines.demo import run_demo

    if not torch.cuda.is_available():
        with pytest.raises(GSFFError, match="--device cuda"):
            run_demo(tmp_path / "demo", run=RunSettings(device="cuda"), scene=demo_scene)
        assert not (tmp_path / "demo").exists()
    with pytest.raises(OutputExistsError, match="--overwrite") as error:  # an earlier, complete demo
        run_demo(demo_run[0], run=CPU, scene=demo_scene)
    assert "overwrite=True" not in str(error.value)
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("n")
    with pytest.raises(OutputExistsError, match="not a demo folder"):
        run_demo(tmp_path / "mine", run=RunSettings(device="cpu", overwrite=True), scene=demo_scene)
    assert [p.name for p in (tmp_path / "mine").iterdir()] == ["notes.txt"]


def test_demo_failure_in_a_new_folder_removes_it(demo_scene, tmp_path, monkeypatch):
    import gsff_plugin.pipelines.build as build
    from gsff_plugin.pipelines.demo import run_demo

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(build, "select_map_gaussians", interrupted)
    with pytest.raises(KeyboardInterrupt):
        run_demo(tmp_path / "demo", run=CPU, scene=demo_scene)
    assert list(tmp_path.iterdir()) == []


def test_the_room_for_the_map_is_checked_before_registration_and_the_estimate_holds(scene_copy, tmp_path,
                                                                                    monkeypatch):
    # before: the whole build ran, then h5py's OSError [Errno 28] writing features.h5
    from types import SimpleNamespace

    import gsff_plugin.adapters.outputs as outputs

    import gsff_plugin.pipelines.before_registration as before_registration
    import gsff_plugin.pipelines.build as build
    from gsff_plugin.errors import OutputPathError

    config = BuildConfig.preset("plug", select={"anchors": 2048}, register={"extractor": "aliked-t16", "max_size": 96})
    estimates = []
    estimate = before_registration.map_folder_bytes
    monkeypatch.setattr(before_registration, "map_folder_bytes",
                        lambda *args: estimates.append(estimate(*args)) or estimates[-1])
    gsff_map = build.build_map(scene_copy / "sparse", scene_copy / "images", scene_copy / "gaussians.ply",
                               tmp_path / "map", config=config, run=CPU)
    written = sum(path.stat().st_size for path in (tmp_path / "map").rglob("*") if path.is_file())
    assert len(gsff_map) > 1000 and 0.99 * written < estimates[0] < 1.01 * written, (estimates, written)

    def no_work(*args, **kwargs):
        raise AssertionError("registration started without room for the map")

    monkeypatch.setattr(build, "map_from_selection", no_work)
    free = estimates[0]  # the map would fit, but not with the margin
    monkeypatch.setattr(outputs.shutil, "disk_usage", lambda path: SimpleNamespace(free=free))
    with pytest.raises(OutputPathError, match=rf"map2: the map folder will take about {estimates[0] / 2**20:.0f} MB, "
                                              rf"and the disk of .* has {free / 2**20:.0f} MB free; make room"):
        build.build_map(scene_copy / "sparse", scene_copy / "images", scene_copy / "gaussians.ply",
                        tmp_path / "map2", config=config, run=CPU)
    assert not (tmp_path / "map2").exists()


def test_track_views_keeps_each_points_strongest_views_in_the_hloc_export_only(scene_copy, tmp_path, monkeypatch):
    from gsff_plugin.adapters.map_io import read_map

    import gsff_plugin.pipelines.before_registration as before_registration
    import gsff_plugin.pipelines.build as build

    config = BuildConfig.preset("plug", select={"anchors": 2048}, register={"extractor": "aliked-t16", "max_size": 96})
    estimates = []
    estimate = before_registration.map_folder_bytes
    monkeypatch.setattr(before_registration, "map_folder_bytes",
                        lambda *args: estimates.append(estimate(*args)) or estimates[-1])
    for name, views in (("full", 0), ("two", 2)):
        build.build_map(scene_copy / "sparse", scene_copy / "images", scene_copy / "gaussians.ply", tmp_path / name,
                        config=config.with_(**{"export.track_views": views}), run=CPU)
    full, two = read_map(tmp_path / "full"), read_map(tmp_path / "two")
    assert full.observations.counts.max() > 2 and two.observations.counts.max() == 2
    expected = full.observations.strongest(2)
    for key in ("offsets", "view_ids", "pixels_xy", "weights"):
        assert np.array_equal(getattr(two.observations, key), getattr(expected, key)), key
    for key in ("point_ids", "xyz", "descriptors", "scores"):  # what gsff localize loads does not change
        assert np.array_equal(getattr(two, key), getattr(full, key)), key
    written = sum(path.stat().st_size for path in (tmp_path / "two").rglob("*") if path.is_file())
    assert 0.99 * written < estimates[1] < 1.01 * written < 0.9 * estimates[0]
    assert json.loads((tmp_path / "two" / "build.json").read_text())["config"]["export"]["track_views"] == 2
