"""The settings flags of gsff are generated from the config dataclasses, with the registries' choices."""

import dataclasses
import subprocess
import sys

import pytest
from gsff_plugin.eval.readers import GT_FORMATS

from gsff_plugin.cli import build_parser
from gsff_plugin.cli.datasets import parse_override
from gsff_plugin.cli.options import config_arguments
from gsff_plugin.config import LOCALIZER_PRESETS, PRESETS, BuildConfig, LocalizerConfig, RunSettings
from gsff_plugin.errors import InvalidConfigError
from gsff_plugin.features import available_extractors
from gsff_plugin.settings import knobs


def subparser(command: str):
    parser = build_parser(command)
    return next(a for a in parser._subparsers._actions if a.dest == "command").choices[command]


def options(parser) -> dict:
    return {a.dest: a for a in parser._actions}


@pytest.mark.parametrize(("command", "cls", "skip"), [("build", BuildConfig, {"method"}),
                                                      ("localize", LocalizerConfig, set())])
def test_every_setting_has_a_flag_with_its_default_in_the_help(command, cls, skip):
    flags = options(subparser(command))
    for name, field in knobs(cls):
        if name in skip:
            continue
        action = flags[name]
        default = field.metadata.get("default_text", field.default)
        assert action.default is None and f"(default {default})" in action.help, name


def test_choices_come_from_the_registries():
    build, localize = options(subparser("build")), options(subparser("localize"))
    assert build["register.extractor"].option_strings == ["--extractor"]
    assert build["register.extractor"].choices == available_extractors()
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
    assert seen["config"] == BuildConfig.preset("plug-fast", **{"aggregate.tau": 0.2, "allow_misaligned": True})
    config = seen["config"]
    assert (config.method, config.register.extractor, config.aggregate.tau, config.allow_misaligned) == (
        "plug", "aliked-t16", 0.2, True)
    assert seen["run"] == RunSettings(device="cpu", workers=3, overwrite=True)
    args = build_parser("build").parse_args(["build", "--colmap", "c", "--images", "i", "--gaussians", "g",
                                             "--out", "o", "--no-allow-misaligned"])
    assert args.allow_misaligned is False


def test_the_build_flags_are_one_per_knob_and_the_point_refinement_is_named_apart_from_the_localizers():
    build = {a.dest: a.option_strings for a in subparser("build")._actions if a.dest in dict(knobs(BuildConfig))}
    assert build == {  # no flag for method: --preset names a preset, which sets it
        "split.beta": ["--beta"], "aggregate.tau": ["--tau"], "aggregate.backend": ["--backend"],
        "select.anchors": ["--anchors"], "select.k": ["--k"], "select.seed": ["--seed"],
        "register.extractor": ["--extractor"], "register.sample_at": ["--sample-at"],
        "register.precision": ["--precision"], "register.feature_backend": ["--feature-backend"],
        "register.max_size": ["--max-size"],
        "refine_points.enabled": ["--refine-points", "--no-refine-points"],
        **{f"refine_points.{knob}": [f"--refine-points-{knob.replace('_', '-')}"]
           for knob in ("views", "radius", "min_score", "min_views", "max_residual", "move_scale", "memory_mb",
                        "spill_mb", "max_passes")},
        "export.descriptors": ["--descriptors"], "export.track_views": ["--track-views"],
        "allow_misaligned": ["--allow-misaligned", "--no-allow-misaligned"],
        "allow_large_gaussians": ["--allow-large-gaussians", "--no-allow-large-gaussians"],
        "allow_mismatched_images": ["--allow-mismatched-images", "--no-allow-mismatched-images"],
    }
    localize = options(subparser("localize"))
    assert localize["refine_radius"].option_strings == ["--refine-radius"]
    args = build_parser("build").parse_args(["build", "--colmap", "c", "--images", "i", "--gaussians", "g",
                                             "--out", "o", "--refine-points-radius", "5", "--extractor", "disk"])
    assert config_arguments(args, BuildConfig, skip=("method",)) == {"refine_points.radius": 5,
                                                                      "register.extractor": "disk"}


def test_the_top_level_parser_loads_no_torch():
    probe = "import sys; from gsff_plugin.cli import build_parser; build_parser(); print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_set_takes_the_nested_names_of_the_build_knobs():
    args = build_parser("cambridge").parse_args(
        ["cambridge", "--dataset", "d", "--gaussians", "g", "--outputs", "o", "--set", "select.anchors=60",
         "register.extractor=aliked-t16", "refine_points.enabled=false"])
    overrides = dict(args.overrides)
    assert overrides == {"select.anchors": 60, "register.extractor": "aliked-t16", "refine_points.enabled": False}
    config = BuildConfig.preset("split", **overrides)
    assert (config.select.anchors, config.register.extractor, config.refine_points.enabled) == (60, "aliked-t16", False)
    with pytest.raises(InvalidConfigError, match="no setting 'anchors'; known settings: method, split.beta"):
        BuildConfig.preset("split", **dict([parse_override("anchors=60")]))
