"""One RunSettings per command, one name per thing on the command line, one output check, and the exact text of
the build's settings log and the demo's table."""

from __future__ import annotations

import dataclasses
import logging
import os

import pytest
from gsff_plugin.adapters.outputs import check_outputs_apart

from gsff_plugin import logger
from gsff_plugin.cli import build_parser
from gsff_plugin.config import PRESETS, BuildConfig, RunSettings
from gsff_plugin.errors import InputFileError, InvalidConfigError, OutputPathError

BUILDING_COMMANDS = ("build", "demo", "cambridge", "7scenes")


def subparser(command: str):
    parser = build_parser(command)
    return next(a for a in parser._subparsers._actions if a.dest == "command").choices[command]


def flags(command: str) -> dict:
    return {option: action for action in subparser(command)._actions for option in action.option_strings}


@pytest.mark.parametrize("fields, message", [
    ({"workers": 0}, "workers = 0 must be an integer >= 1"),
    ({"workers": 2.5}, "workers = 2.5 must be an integer"),
    ({"workers": True}, "workers = True must be an integer"),
    ({"workers": 2, "ray_address": "auto"}, "give one of them"),
    ({"ray_address": ""}, "ray_address = '' must be an address"),
    ({"device": ""}, "device = '' must be auto, cpu or cuda"),
    ({"overwrite": "yes"}, "overwrite = 'yes' must be True or False"),
])
def test_run_settings_are_checked_when_made(fields, message):
    with pytest.raises(InvalidConfigError, match=message):
        RunSettings(**fields)


def test_one_preset_flag_and_one_overwrite_help_in_every_command():
    shared = next(f.metadata["help"] for f in dataclasses.fields(RunSettings) if f.name == "overwrite")
    assert shared == "replace an earlier output of this command (one it recognises as its own), never an input"
    for command in BUILDING_COMMANDS:
        options = flags(command)
        assert options["--preset"].choices == list(PRESETS) and options["--preset"].default == "split", command
        assert "--method" not in options and "--localizer" not in options, command
        assert options["--overwrite"].help.startswith(shared + ": "), command
    for command in ("cambridge", "7scenes"):
        assert flags(command)["--overwrite"].help == (
            f"{shared}: the scenes' maps, which are rebuilt (without it an existing map is reused)")
        assert "--localizer-preset" in flags(command)
    assert flags("build")["--overwrite"].help == f"{shared}: a map folder (one holding build.json)"
    assert flags("synth")["--overwrite"].help.startswith(shared + ": ")
    assert "--overwrite" not in flags("localize") and "--preset" in flags("localize")


def test_the_command_line_makes_one_run_settings_object():
    from gsff_plugin.cli.common import run_settings

    args = build_parser("7scenes").parse_args(
        ["7scenes", "--dataset", "d", "--pgt", "p", "--gaussians", "g", "--outputs", "o", "--ray-address", "auto",
         "--overwrite", "--device", "cpu"])
    assert run_settings(args) == RunSettings(device="cpu", ray_address="auto", overwrite=True)
    args = build_parser("demo").parse_args(["demo"])
    assert run_settings(args) == RunSettings()


def test_one_check_keeps_every_output_apart_from_every_input(tmp_path):
    images, model = tmp_path / "images", tmp_path / "model"
    images.mkdir()
    model.mkdir()
    (images / "a.png").write_bytes(b"png")
    (model / "images.bin").write_bytes(b"bin")
    os.link(images / "a.png", tmp_path / "hard.png")
    inputs = [("images folder (--images)", images), ("COLMAP folder (--colmap)", model), ("unused", None)]
    refused = [
        ([("--out", images)], True, f"--out {images} is the images folder (--images) {images}"),
        ([("--out", tmp_path)], True, f"--out {tmp_path} holds the images folder (--images) {images}"),
        ([("--out", images / "map")], True, f"--out {images / 'map'} lies inside the images folder (--images)"),
        ([("--json", model / "images.bin")], False, "would replace a file of the COLMAP folder (--colmap)"),
        ([("--json", tmp_path / "x.json"), ("--csv", tmp_path / "sub" / ".." / "x.json")], False,
         f"--csv {tmp_path / 'sub' / '..' / 'x.json'} is also --json {tmp_path / 'x.json'}"),
    ]
    for outputs, folders, message in refused:
        with pytest.raises(OutputPathError, match=message.replace("(", ".").replace(")", ".")):
            check_outputs_apart(outputs, inputs, folders=folders)
    with pytest.raises(OutputPathError, match="is the query image"):  # a hard link is the same file
        check_outputs_apart([("--out", tmp_path / "hard.png")], [("query image", images / "a.png")])
    check_outputs_apart([("--out", images / "results.txt")], inputs)  # a new file beside the images: allowed
    check_outputs_apart([("--out", tmp_path / "map")], inputs, folders=True)


class Stop(Exception):
    pass


def test_the_build_logs_its_settings_as_one_block_after_the_input_checks(tmp_path, monkeypatch, caplog):
    from gsff_plugin.adapters.synthetic_io import write_scene

    import gsff_plugin.pipelines.build as build
    from gsff_plugin.synthetic import make_scene

    scene = write_scene(make_scene("tiny", 0, num_train=3, num_query=1), tmp_path / "scene")
    config = BuildConfig.preset("plug", select={"anchors": 64})

    def stop(*args, **kwargs):
        raise Stop

    monkeypatch.setattr(build, "get_extractor", stop)
    logger.addHandler(caplog.handler)
    try:
        with caplog.at_level(logging.INFO, logger="gsff_plugin"):
            with pytest.raises(Stop):
                build.build_map(scene / "sparse", scene / "images", scene / "gaussians.ply", tmp_path / "map",
                                config=config, run=RunSettings(device="cpu"))
            messages = [record.getMessage() for record in caplog.records]
            assert f"building a PlugGS-Loc map with these settings:\n{config}" in messages
            lines = str(config).splitlines()  # one knob a line, names right-aligned, method first
            assert lines[0].strip() == "method: plug" and len({line.index(": ") for line in lines}) == 1
            caplog.clear()
            missing = sorted((scene / "images" / "train").glob("*.png"))[0]
            missing.unlink()
            with pytest.raises(InputFileError, match=missing.name):
                build.build_map(scene / "sparse", scene / "images", scene / "gaussians.ply", tmp_path / "map2",
                                config=config, run=RunSettings(device="cpu"))
            assert not any("building a" in record.getMessage() for record in caplog.records)
    finally:
        logger.removeHandler(caplog.handler)


def test_the_demo_table_has_a_header_row():
    from gsff_plugin.pipelines.demo import format_table

    summary = {"num_localized": 3, "num_queries": 4, "median_t_cm": 0.625, "median_r_deg": 0.1654,
               "recall": {"5cm5deg": 0.75}, "map_points": 1200, "map_mb": 0.3361,
               "seconds": {"scene": 1.04, "build": 2.5}, "stage_seconds": {"inputs": 0.25}}
    assert format_table(summary) == "\n".join([
        "| demo | outcome |",
        "|---|---|",
        "| queries localized | 3 / 4 |",
        "| median error | 0.62 cm / 0.165 deg |",
        "| recall at 5 cm / 5 deg | 75.0 % |",
        "| map | 1200 points, 0.34 MB |",
        "| time | scene 1.0 s, build 2.5 s |",
        "| build stages | inputs 0.2 s |",
    ])
