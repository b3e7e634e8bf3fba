"""Faults a build meets before and after its heavy work (issue 28): a TMPDIR without room for the point
refinement's windows, and training images that are not the photos of the COLMAP model."""

from __future__ import annotations

import re
import subprocess
import tempfile

import pytest

from gsff_plugin import logger
from gsff_plugin.config import BuildConfig, RunSettings
from gsff_plugin.errors import InvalidConfigError

CPU = RunSettings(device="cpu")


@pytest.fixture(scope="module")
def four_views(tmp_path_factory):
    """The tiny scene with 4 training views (its point refinement's windows take about 290 MB)."""
    from gsff_plugin.adapters.synthetic_io import write_scene

    from gsff_plugin.synthetic import make_scene

    folder = tmp_path_factory.mktemp("four") / "scene"
    write_scene(make_scene("tiny", 0, num_train=4, num_query=1), folder)
    return folder


@pytest.fixture
def small_tmpdir(tmp_path, monkeypatch):
    """TMPDIR on a real 1 MB tmpfs (needs root: skipped where mount is refused)."""
    folder = tmp_path / "tmpfs"
    folder.mkdir()
    mounted = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(folder)], capture_output=True)
    if mounted.returncode != 0:
        pytest.skip(f"cannot mount a small tmpfs here: {mounted.stderr.decode().strip()}")
    monkeypatch.setattr(tempfile, "tempdir", str(folder))
    try:
        yield folder
    finally:
        subprocess.run(["umount", str(folder)], check=True)


def _build(scene, out, **settings):
    return _build_from(scene, scene / "images", out, **settings)


def _build_from(scene, images, out, **settings):
    from gsff_plugin.pipelines.build import build_map

    return build_map(scene / "sparse", images, scene / "gaussians.ply", out, run=CPU,
                     config=BuildConfig().with_(**settings))


def test_a_tmpdir_without_room_refuses_many_passes_before_registration_and_says_how_many(
        four_views, small_tmpdir, tmp_path, monkeypatch, caplog):
    # before: a full TMPDIR silently turned the spill into one pass of the extractor per further chunk
    import gsff_plugin.pipelines.build as build

    registrations = []
    register = build.register_descriptors
    monkeypatch.setattr(build, "register_descriptors", lambda *a, **k: registrations.append(1) or register(*a, **k))
    # 100 MB chunks of about 290 MB of windows: 3 chunks, the two after the first have no room in 1 MB
    with pytest.raises(InvalidConfigError) as refused:
        _build(four_views, tmp_path / "map", **{"refine_points.memory_mb": 100, "refine_points.max_passes": 2})
    message = str(refused.value)
    assert re.search(rf"take \d+ MB: 3 chunks of refine_points.memory_mb = 100, 2 of them not fitting in "
                     rf"{re.escape(str(small_tmpdir))}/gsff-windows-\w+ \(0 MB free, 1024 MB of them kept free\), "
                     r"so the extractor would pass over the views 3 times, more than refine_points.max_passes = 2: "
                     r"give TMPDIR a disk with \d+ MB free or raise --refine-points-memory-mb \(all of them fit in "
                     r"\d+ MB\), or pass --refine-points-max-passes 3", message), message
    assert registrations == [] and not (tmp_path / "map").exists()
    assert [p.name for p in small_tmpdir.iterdir()] == []
    # within the default limit (4): built, with a warning naming the passes, which the build then makes
    logger.addHandler(caplog.handler)
    try:
        built = _build(four_views, tmp_path / "map", **{"refine_points.memory_mb": 100})
    finally:
        logger.removeHandler(caplog.handler)
    warnings = [r.getMessage() for r in caplog.records if r.levelname == "WARNING"]
    assert any("so the extractor passes over the views 3 times" in w for w in warnings), warnings
    assert registrations == [1] and built.stats["point_refinement"]["passes_over_views"] == 3
    assert built.stats["point_refinement"]["spilled_mb"] == 0.0
    assert [p.name for p in small_tmpdir.iterdir()] == []


@pytest.fixture(scope="module")
def two_rooms(tmp_path_factory):
    """The tiny scene (seed 1) and another room's photos (seed 2) under its names: ``(scene, wrong images)``."""
    import shutil

    from gsff_plugin.adapters.synthetic_io import write_scene

    from gsff_plugin.synthetic import make_scene

    root = tmp_path_factory.mktemp("rooms")
    write_scene(make_scene("tiny", 1), root / "scene")
    write_scene(make_scene("tiny", 2), root / "other")
    wrong = root / "wrong"
    shutil.copytree(root / "other" / "images", wrong)  # the other room's photos under the same names
    assert sorted(p.name for p in wrong.rglob("*.png")) == sorted(p.name for p in (root / "scene").rglob("*.png"))
    return root / "scene", wrong


@pytest.mark.slow
def test_training_images_of_another_scene_under_the_models_names_are_refused_unless_allowed(two_rooms, tmp_path,
                                                                                            caplog):
    # before: a full map from the wrong photos, exit 0, no warning
    from gsff_plugin.errors import ImageMismatchError

    scene, wrong = two_rooms
    right = _build_from(scene, scene / "images", tmp_path / "right")
    stats = right.stats["point_refinement"]
    assert stats["points_moved"] > 0.5 * stats["triangulable_points"] > 1000 and "image_mismatch" not in right.stats
    with pytest.raises(ImageMismatchError, match=r"map is not written: the images of .*wrong do not look like the "
                                                 r"photos of the COLMAP model .* could move only (\d+) of the (\d+) "
                                                 r"map points .*--allow-mismatched-images") as refused:
        _build_from(scene, wrong, tmp_path / "map")
    assert not (tmp_path / "map").exists()
    moved, triangulable = map(int, re.search(r"only (\d+) of the (\d+)", str(refused.value)).groups())
    assert triangulable == stats["triangulable_points"] and moved < 0.03 * triangulable  # the geometry is the same
    logger.addHandler(caplog.handler)
    try:
        allowed = _build_from(scene, wrong, tmp_path / "map", allow_mismatched_images=True)
    finally:
        logger.removeHandler(caplog.handler)
    assert (tmp_path / "map" / "build.json").is_file() and allowed.stats["point_refinement"]["points_moved"] == moved
    assert allowed.stats["image_mismatch"]["signal"] == "point_refinement" and "view_agreement" not in allowed.stats
    assert allowed.stats["image_mismatch"]["numbers"] in str(refused.value)
    assert any("do not look like the photos" in r.getMessage() for r in caplog.records if r.levelname == "WARNING")


@pytest.mark.slow
def test_without_the_point_refinement_another_rooms_photos_are_refused_by_registrations_features(two_rooms, tmp_path):
    # before: builds without the point refinement were not checked: a full map from the wrong photos, exit 0
    from gsff_plugin.build.view_agreement import MISMATCH_AGREEMENT, SAMPLE_POINTS
    from gsff_plugin.errors import ImageMismatchError

    scene, wrong = two_rooms
    plain = {"refine_points.enabled": False}
    right = _build_from(scene, scene / "images", tmp_path / "right", **plain)
    signal = right.stats["view_agreement"]
    assert "point_refinement" not in right.stats and "image_mismatch" not in right.stats
    assert signal["judged"] and signal["points"] == SAMPLE_POINTS and signal["agreement"] > 2 * MISMATCH_AGREEMENT
    assert signal["agreement"] == pytest.approx(signal["same_point"] - signal["other_point"], abs=1e-12)
    with pytest.raises(ImageMismatchError, match=r"map is not written: the images of .*wrong do not look like the "
                                                 r"photos of the COLMAP model .*: registration's features of a map "
                                                 r"point .* mean cosine (-?[\d.]+) for the same point, (-?[\d.]+) "
                                                 rf"for another point, over {SAMPLE_POINTS} points .*agreement "
                                                 r"(-?[\d.]+), under .*--allow-mismatched-images") as refused:
        _build_from(scene, wrong, tmp_path / "map", **plain)
    assert not (tmp_path / "map").exists()
    same, other, value = map(float, re.search(r"cosine (-?[\d.]+) .*, (-?[\d.]+) for another .*agreement (-?[\d.]+)",
                                              str(refused.value)).groups())
    assert abs(value) < MISMATCH_AGREEMENT / 3 and value == pytest.approx(same - other, abs=2e-3)
    allowed = _build_from(scene, wrong, tmp_path / "map", allow_mismatched_images=True, **plain)
    assert allowed.stats["image_mismatch"]["signal"] == "view_agreement"
    assert allowed.stats["image_mismatch"]["numbers"] in str(refused.value)
    assert allowed.stats["view_agreement"]["agreement"] == pytest.approx(value, abs=5e-4)
