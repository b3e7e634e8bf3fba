"""The settings flags of gsff are generated from the config dataclasses, with the registries' choices."""

import dataclasses
import subprocess
import sys

import pytest
from gsff_plugin.eval.readers import GT_FORMATS

from gsff_plugin.cli import build_parser
from gsff_plugin.cli.options import config_arguments
from gsff_plugin.config import LOCALIZER_PRESETS, PRESETS, BuildConfig, LocalizerConfig, RunSettings
from gsff_plugin.features import available_extractors


def subparser(command: str):
    parser = build_parser(command)
    return next(a for a in parser._subparsers._actions if a.dest == "command").choices[command]


def options(parser) -> dict:
    return {a.dest: a for a in parser._actions}


@pytest.mark.parametrize(("command", "cls", "skip"), [("build", BuildConfig, {"method"}),
                                                      ("localize", LocalizerConfig, set())])
def test_every_setting_has_a_flag_with_its_default_in_the_help(command, cls, skip):
    flags = options(subparser(command))
    for field in dataclasses.fields(cls):
        if field.name in skip:
            continue
        action = flags[field.name]
        default = field.metadata.get("default_text", field.default)
        assert action.default is None and f"(default {default})" in action.help, field.name


def test_choices_come_from_the_registries():
    build, localize = options(subparser("build")), options(subparser("localize"))
    assert build["extractor"].option_strings == ["--features"]
    assert build["extractor"].choices == available_extractors()
    assert build["preset"].choices == list(PRESETS)
    assert localize["preset"].choices == list(LOCALIZER_PRESETS) and "sparse" in LOCALIZER_PRESETS
    for command in ("cambridge", "7scenes"):
        assert options(subparser(command))["preset"].choices == list(PRESETS)
        assert options(subparser(command))["localizer_preset"].choices == list(LOCALIZER_PRESETS)
    assert options(subparser("eval"))["gt_format"].choices == ("auto", *GT_FORMATS)


def test_a_command_line_gives_the_preset_with_the_flags_given():
    args = build_parser("localize").parse_args(
        ["localize", "--map", "m", "--queries", "q", "--images", "i", "--out", "o", "--preset", "fast",
         "--num-keypoints", "512", "--mutual", "--refine-min-score", "0.5"])
    config = LocalizerConfig.preset(args.preset, **config_arguments(args, LocalizerConfig))
    assert config == dataclasses.replace(LocalizerConfig(match_threshold=0.5, min_trials=100, max_trials=1000,
                                                         refine_iterations=0),
                                         num_keypoints=512, mutual=True, refine_min_score=0.5)
    with pytest.raises(SystemExit):  # an integer setting takes no fraction
        build_parser("build").parse_args(["build", "--colmap", "c", "--images", "i", "--gaussians", "g",
                                          "--out", "o", "--anchors", "2.5"])


def test_gsff_build_hands_the_preset_with_the_flags_given_and_the_run_settings_to_build_map(monkeypatch):
    # --preset names a preset (plug-fast), not BuildConfig.method (plug); the run flags make one RunSettings
    seen = {}
    monkeypatch.setattr("gsff_plugin.pipelines.build.build_map", lambda *args, **kwargs: seen.update(kwargs))
    args = build_parser("build").parse_args(["build", "--colmap", "c", "--images", "i", "--gaussians", "g",
                                             "--out", "o", "--preset", "plug-fast", "--tau", "0.2",
                                             "--allow-misaligned", "--device", "cpu", "--overwrite",
                                             "--workers", "3"])
    assert args.func(args) == 0
    assert seen["config"] == BuildConfig.preset("plug-fast", tau=0.2, allow_misaligned=True)
    assert (seen["config"].method, seen["config"].extractor) == ("plug", "aliked-t16")
    assert seen["run"] == RunSettings(device="cpu", workers=3, overwrite=True)
    args = build_parser("build").parse_args(["build", "--colmap", "c", "--images", "i", "--gaussians", "g",
                                             "--out", "o", "--no-allow-misaligned"])
    assert args.allow_misaligned is False


def test_the_top_level_parser_loads_no_torch():
    probe = "import sys; from gsff_plugin.cli import build_parser; build_parser(); print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
