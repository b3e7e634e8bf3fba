"""``localize`` as a batch: what it writes while queries fail, raise or get interrupted, and what it refuses
before any work. The per-query localizer is replaced by one that returns a known pose per query name (the
oracle the written results are compared with); the map is a real map folder with DISK-sized descriptors."""

from __future__ import annotations

import dataclasses
import json
import logging
import os

import numpy as np
import pytest
import torch
from gsff_plugin.adapters import read_results, write_query_list
from gsff_plugin.adapters.hloc_io import result_line
from gsff_plugin.adapters.map_io import write_map
from gsff_plugin.adapters.synthetic_io import write_png
from test_map_io import make_map

import gsff_plugin.pipelines.localize as localize_module
from gsff_plugin import logger
from gsff_plugin.cli import main
from gsff_plugin.config import LocalizerConfig, RunSettings
from gsff_plugin.errors import InputFileError, InvalidConfigError, MapFormatError, OutputPathError
from gsff_plugin.pipelines.localize import localize, stats_paths
from gsff_plugin.query.result import LocalizationResult

CPU = RunSettings(device="cpu")

WIDTH, HEIGHT = 64, 48


def camera():
    import pycolmap

    return pycolmap.Camera(model="PINHOLE", width=WIDTH, height=HEIGHT, params=[50.0, 50.0, 32.0, 24.0])


def known_pose(name: str) -> np.ndarray:
    """A distinct world-to-camera pose per name: a rotation about z by len(name) * 10 deg, t from the bytes."""
    angle = np.radians(10.0 * len(name))
    pose = np.eye(4)
    pose[:2, :2] = [[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]]
    pose[:3, 3] = [sum(name.encode()) / 100.0, -len(name) / 7.0, 0.25]
    return pose


def map_with(dim: int, **fields):
    base = make_map()
    descriptors = np.random.default_rng(1).normal(size=(len(base), dim))
    return dataclasses.replace(base, descriptors=descriptors / np.linalg.norm(descriptors, axis=1, keepdims=True),
                               extractor="disk", **fields)


@pytest.fixture(scope="module")
def map_dir(tmp_path_factory):
    return write_map(map_with(128), tmp_path_factory.mktemp("maps") / "map")


@pytest.fixture
def calls(monkeypatch):
    """Replace the per-query localizer: each call is recorded; behaviour per name in ``calls.action``."""
    record, configs = [], []
    record_action = {}

    def fake(gsff_map, image, cam, config=None, name="", device="auto"):
        record.append(name)
        configs.append(config)
        action = record_action.get(name)
        if action is not None:
            action()
        assert image.shape == (3, HEIGHT, WIDTH)
        return LocalizationResult(name=name, success=True, cam_from_world=known_pose(name), num_inliers=99)

    monkeypatch.setattr(localize_module, "localize_image", fake)
    fake.names, fake.action, fake.configs = record, record_action, configs
    return fake


def scene(tmp_path, names, missing=()):
    images = tmp_path / "images"
    for name in names:
        if name not in missing:
            write_png(images / name, torch.full((3, HEIGHT, WIDTH), 0.5))
    write_query_list(tmp_path / "queries.txt", [(name, camera()) for name in names])
    return tmp_path / "queries.txt", images


def stats_of(out):
    return [json.loads(line) for line in stats_paths(out)[0].read_text().splitlines()]


def assert_poses(out, names):
    poses = read_results(out)
    assert list(poses) == list(names)
    for name in names:
        np.testing.assert_allclose(poses[name], known_pose(name), atol=1e-12)


def captured(caplog):
    logger.addHandler(caplog.handler)
    return caplog.at_level(logging.WARNING, logger="gsff_plugin")


def test_results_are_on_disk_as_each_query_finishes(tmp_path, map_dir, calls):
    names = ["a.png", "bb.png", "ccc.png"]
    queries, images = scene(tmp_path, names)
    out = tmp_path / "out" / "results.txt"
    seen = []
    for index, name in enumerate(names):
        calls.action[name] = lambda index=index: seen.append(
            (len(out.read_text().splitlines()), len(stats_paths(out)[0].read_text().splitlines()), index))
    localize(map_dir, queries, images, out, run=CPU)
    assert seen == [(0, 0, 0), (1, 1, 1), (2, 2, 2)]
    assert_poses(out, names)


def test_one_query_raising_is_its_failure_and_the_batch_goes_on(tmp_path, map_dir, calls, caplog):
    names = ["a.png", "bb.png", "ccc.png"]
    queries, images = scene(tmp_path, names)
    calls.action["bb.png"] = lambda: (_ for _ in ()).throw(RuntimeError("mat1 and mat2 shapes cannot be multiplied"))
    out = tmp_path / "results.txt"
    with captured(caplog):
        results = localize(map_dir, queries, images, out, run=CPU)
    logger.removeHandler(caplog.handler)
    assert [r.success for r in results] == [True, False, True]
    assert_poses(out, ["a.png", "ccc.png"])
    failed = stats_of(out)[1]
    assert failed["name"] == "bb.png" and not failed["success"]
    assert failed["reason"] == "unexpected RuntimeError: mat1 and mat2 shapes cannot be multiplied"
    assert any("bb.png not localized: unexpected RuntimeError" in r.getMessage() for r in caplog.records)
    summary = json.loads(stats_paths(out)[1].read_text())
    assert (summary["num_queries"], summary["num_localized"]) == (3, 2)


def test_ctrl_c_keeps_what_is_written_and_the_cli_exits_130(tmp_path, map_dir, calls, caplog):
    names = ["a.png", "bb.png", "ccc.png", "dddd.png"]
    queries, images = scene(tmp_path, names)

    def interrupt():
        raise KeyboardInterrupt

    calls.action["ccc.png"] = interrupt
    out = tmp_path / "results.txt"
    with captured(caplog):
        with pytest.raises(KeyboardInterrupt):
            localize(map_dir, queries, images, out, run=CPU)
        code = main(["localize", "--map", str(map_dir), "--queries", str(queries), "--images", str(images),
                     "--out", str(tmp_path / "cli.txt"), "--device", "cpu"])
    logger.removeHandler(caplog.handler)
    assert code == 130
    for path in (out, tmp_path / "cli.txt"):
        assert_poses(path, ["a.png", "bb.png"])
        assert [r["name"] for r in stats_of(path)] == ["a.png", "bb.png"]
        summary = json.loads(stats_paths(path)[1].read_text())
        assert summary["interrupted"] is True and summary["num_localized"] == 2
    messages = [r.getMessage() for r in caplog.records if r.levelno >= logging.ERROR]
    assert len(messages) == 2 and all("interrupted after 2 of 4 queries" in m for m in messages)
    assert "dddd.png" not in calls.names


def write_truncated_jpeg(path):
    import cv2

    image = (np.random.default_rng(0).random((HEIGHT, WIDTH, 3)) * 255).astype(np.uint8)
    data = cv2.imencode(".jpg", image)[1].tobytes()
    path.write_bytes(data[: len(data) // 2])
    assert cv2.imread(str(path)) is not None  # OpenCV decodes it anyway (grey below the cut)


def test_every_dropped_query_has_a_warning_and_a_stats_line(tmp_path, map_dir, calls, caplog):
    names = ["a.png", "missing.png", "empty.png", "cut.jpg", "folder.png", "loop.png", "pipe.png", "e.png"]
    queries, images = scene(tmp_path, names, missing=names[1:7])
    (images / "empty.png").write_bytes(b"")
    write_truncated_jpeg(images / "cut.jpg")
    (images / "folder.png").mkdir()
    (images / "loop.png").symlink_to(images / "loop.png")  # a symlink loop: once a traceback before any query
    os.mkfifo(images / "pipe.png")  # read, it would block the batch
    out = tmp_path / "results.txt"
    with captured(caplog):
        localize(map_dir, queries, images, out, run=CPU)
    logger.removeHandler(caplog.handler)
    assert_poses(out, ["a.png", "e.png"])
    reasons = {r["name"]: r["reason"] for r in stats_of(out) if not r["success"]}
    assert list(reasons) == names[1:7]
    for name, words in [("missing.png", "no such file"), ("empty.png", "empty file"), ("cut.jpg", "truncated JPEG"),
                        ("folder.png", "a folder, not an image"), ("loop.png", "a symbolic link loop"),
                        ("pipe.png", "a named pipe, not an image")]:
        assert words in reasons[name] and str(images / name) in reasons[name]
        assert sum(f"query {name} not localized" in r.getMessage() for r in caplog.records) == 1
    summary = json.loads(stats_paths(out)[1].read_text())
    assert summary["num_queries"] == 8 and summary["num_localized"] == len(read_results(out)) == 2


def test_wrong_images_folder_is_one_error_before_any_work(tmp_path, map_dir, calls):
    queries, _ = scene(tmp_path, ["a.png", "bb.png"])
    (tmp_path / "elsewhere").mkdir()
    out = tmp_path / "results.txt"
    with pytest.raises(InputFileError, match=r"--images .*elsewhere: none of the 2 query images is there"):
        localize(map_dir, queries, tmp_path / "elsewhere", out, run=CPU)
    assert calls.names == [] and not out.exists()


def test_map_descriptors_of_another_dimension_are_an_error_before_the_loop(tmp_path, calls):
    map_dir = write_map(map_with(64), tmp_path / "map64")
    queries, images = scene(tmp_path, ["a.png"])
    out = tmp_path / "results.txt"
    with pytest.raises(MapFormatError, match=r"descriptors are 64-D but its extractor disk gives 128-D"):
        localize(map_dir, queries, images, out, run=CPU)
    assert calls.names == [] and not out.exists()


@pytest.mark.parametrize("target", ["queries", "queries link", "stats is queries", "build.json", "descriptors.h5",
                                    "map folder", "image"])
def test_an_output_that_is_an_input_is_refused(tmp_path, map_dir, calls, target):
    queries, images = scene(tmp_path, ["a.png"])
    local_map = tmp_path / "map"
    import shutil

    shutil.copytree(map_dir, local_map)
    os.symlink(queries, tmp_path / "link.txt")
    (tmp_path / "results_stats.jsonl").write_bytes(queries.read_bytes())
    out = {"queries": queries, "queries link": tmp_path / "link.txt", "build.json": local_map / "build.json",
           "stats is queries": tmp_path / "results.txt", "descriptors.h5": local_map / "descriptors.h5",
           "map folder": local_map, "image": images / "a.png"}[target]
    queries_used = tmp_path / "results_stats.jsonl" if target == "stats is queries" else queries
    before = {p: p.read_bytes() for p in [queries, *local_map.rglob("*"), images / "a.png"] if p.is_file()}
    args = ["localize", "--map", str(local_map), "--queries", str(queries_used), "--images", str(images),
            "--out", str(out), "--device", "cpu"]
    with pytest.raises(OutputPathError, match=r"--out"):
        localize(local_map, queries_used, images, out, run=CPU)
    assert main(args) == 2
    assert {p: p.read_bytes() for p in before} == before and calls.names == []


def test_a_map_built_misaligned_is_warned_of_once(tmp_path, calls, caplog):
    alignment = {"visible_share": 0.031, "likely_misaligned": True}
    map_dir = write_map(map_with(128, stats={"alignment": alignment}), tmp_path / "map")
    queries, images = scene(tmp_path, ["a.png", "bb.png", "ccc.png"])
    with captured(caplog):
        localize(map_dir, queries, images, tmp_path / "results.txt", run=CPU)
    logger.removeHandler(caplog.handler)
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 1 and "3.1 %" in warnings[0] and str(map_dir) in warnings[0]


@pytest.mark.parametrize("option, value", [("--match-threshold", "5"), ("--match-threshold", "nan"),
                                           ("--ransac-max-error", "inf"), ("--ransac-max-error", "nan")])
def test_settings_out_of_range_are_one_line_before_work(tmp_path, map_dir, calls, caplog, option, value):
    queries, images = scene(tmp_path, ["a.png"])
    out = tmp_path / "results.txt"
    with captured(caplog):
        code = main(["localize", "--map", str(map_dir), "--queries", str(queries), "--images", str(images),
                     "--out", str(out), "--device", "cpu", option, value])
    logger.removeHandler(caplog.handler)
    name = option[2:].replace("-", "_")
    assert code == 2 and calls.names == [] and not out.exists()
    assert any(r.getMessage().startswith(f"{name} = {float(value)!r} must be") for r in caplog.records)


def test_the_gate_can_be_turned_off_from_the_cli(tmp_path, map_dir, monkeypatch):
    seen = []
    monkeypatch.setattr(localize_module, "localize", lambda *args, config, **kwargs: seen.append(config) or [])
    queries, images = scene(tmp_path, ["a.png"])
    base = ["localize", "--map", str(map_dir), "--queries", str(queries), "--images", str(images), "--out",
            str(tmp_path / "r.txt")]
    main(base)
    main([*base, "--no-confidence-gate"])
    assert [config.confidence_gate for config in seen] == [True, False]


def test_hloc_style_main_runs_a_named_conf_and_returns_the_results_path(tmp_path, map_dir, calls):
    from gsff_plugin.config import LocalizerConfig
    from gsff_plugin.errors import InvalidConfigError

    confs = localize_module.confs
    assert set(confs) == {"default", "sparse", "fast"} and all(type(conf) is dict for conf in confs.values())
    assert confs["sparse"]["refine_iterations"] == 0 and confs["fast"]["match_threshold"] == 0.5
    names = ["a.png", "bb.png"]
    queries, images = scene(tmp_path, names)
    for label, conf, expected in [("fast", confs["fast"], LocalizerConfig.preset("fast")),
                                  ("partial", {"num_keypoints": 512}, LocalizerConfig(num_keypoints=512))]:
        out = tmp_path / label / "results.txt"
        out.parent.mkdir()
        calls.configs.clear()
        assert localize_module.main(conf, map_dir, queries, images, out) == out
        assert calls.configs == [expected] * len(names)
        assert_poses(out, names)
    with pytest.raises(InvalidConfigError, match=r"^conf: unknown LocalizerConfig field\(s\) num_keypoint, tau; "):
        localize_module.main({"num_keypoint": 1, "tau": 0.5}, map_dir, queries, images, tmp_path / "r.txt")


def test_a_stopped_batch_resumes_where_it_stopped(tmp_path, map_dir, calls, caplog):
    # before: a rerun started over; --resume keeps the finished queries and runs only the others
    names = ["a.png", "bb.png", "ccc.png", "dddd.png", "eeeee.png"]
    queries, images = scene(tmp_path, names, missing=["bb.png"])  # bb.png fails (missing): a finished query too

    def interrupt():
        raise KeyboardInterrupt

    calls.action["dddd.png"] = interrupt
    out = tmp_path / "results.txt"
    with captured(caplog), pytest.raises(KeyboardInterrupt):
        localize(map_dir, queries, images, out, run=CPU)
    logger.removeHandler(caplog.handler)
    assert calls.names == ["a.png", "ccc.png", "dddd.png"]
    # a pose whose statistics line was never written (a process killed between the two): that query runs again
    with out.open("a") as results:
        results.write(result_line("dddd.png", known_pose("dddd.png")) + "\n")
    del calls.action["dddd.png"]
    calls.names.clear()
    with pytest.raises(InvalidConfigError, match=r"--resume: .*results_summary.json was written with other "
                                                 r"localizer settings \(num_keypoints\)"):
        localize(map_dir, queries, images, out, config=LocalizerConfig(num_keypoints=512), run=CPU, resume=True)
    assert calls.names == []
    code = main(["localize", "--map", str(map_dir), "--queries", str(queries), "--images", str(images),
                 "--out", str(out), "--device", "cpu", "--resume"])
    assert code == 0 and calls.names == ["dddd.png", "eeeee.png"]
    assert_poses(out, ["a.png", "ccc.png", "dddd.png", "eeeee.png"])
    assert [r["name"] for r in stats_of(out)] == names  # one line each, in the list's order
    summary = json.loads(stats_paths(out)[1].read_text())
    assert (summary["num_queries"], summary["num_localized"], "interrupted" in summary) == (5, 4, False)
    assert list(summary["failed"]) == ["bb.png"]
