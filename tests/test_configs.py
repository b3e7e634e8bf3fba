"""The settings dataclasses: one integer check for all, each build stage's settings checking its own knobs, the
override forms of ``BuildConfig.preset``, and ``build.json``'s config read back (the nested one and the flat one
of maps built before the stage settings)."""

import dataclasses

import pytest

from gsff_plugin.build.aggregate import AggregateSettings
from gsff_plugin.build.export import ExportSettings
from gsff_plugin.build.refine_points import RefinePointsSettings
from gsff_plugin.build.register import RegisterSettings
from gsff_plugin.build.select import SelectSettings
from gsff_plugin.build.split import SplitSettings
from gsff_plugin.config import BuildConfig, LocalizerConfig
from gsff_plugin.errors import InvalidConfigError
from gsff_plugin.pipelines.sfm_map import SfMConfig
from gsff_plugin.settings import knobs

FIELDS = [(SelectSettings, "anchors", 1), (SelectSettings, "seed", None), (RefinePointsSettings, "views", 1),
          (RefinePointsSettings, "min_views", 2), (LocalizerConfig, "num_keypoints", 1),
          (LocalizerConfig, "refine_iterations", 0), (SfMConfig, "num_keypoints", 1), (SfMConfig, "pairs_per_view", 1)]
STAGES = (SplitSettings, AggregateSettings, SelectSettings, RegisterSettings, RefinePointsSettings, ExportSettings)

OLD_BUILD_JSON_CONFIG = {
    "method": "plug", "tau": 0.1, "beta": 1.4, "anchors": 16384, "k": 32, "seed": 0, "max_size": 640,
    "extractor": "disk", "backend": "auto", "sample_at": "centre", "precision": "float32", "allow_misaligned": False,
    "refine_points": True, "refine_views": 8, "refine_radius": 3, "refine_min_score": 0.75, "refine_min_views": 3,
    "refine_max_residual": 1.0, "refine_move_scale": 3.0, "refine_memory_mb": 2048, "refine_spill_mb": 16384,
    "device": "cpu", "package_version": "0.1.0",
}
"""The config of the tiny scene's plug map as ``gsff build`` wrote it into build.json before the stage settings."""


@pytest.mark.parametrize(("cls", "name", "low"), FIELDS)
def test_integer_fields_refuse_fractions_booleans_and_small_values(cls, name, low):
    assert getattr(cls(**{name: 3}), name) == 3
    bad = [2.5, True, "3"] + ([low - 1] if low is not None else [])
    for value in bad:
        with pytest.raises(InvalidConfigError, match=f"{cls.__name__}.{name} = "):
            cls(**{name: value})


def test_every_stage_knob_has_one_help_line_and_the_build_names_them_stage_dot_knob():
    for cls in STAGES:
        for field in dataclasses.fields(cls):
            text = field.metadata.get("help", "")
            assert text and "\n" not in text, (cls.__name__, field.name)
    assert [name for name, _ in knobs(BuildConfig)] == [
        "method", "split.beta", "aggregate.tau", "aggregate.backend", "select.anchors", "select.k", "select.seed",
        "register.extractor", "register.sample_at", "register.precision", "register.feature_backend",
        "register.max_size",
        "refine_points.enabled", "refine_points.views", "refine_points.radius", "refine_points.min_score",
        "refine_points.min_views", "refine_points.max_residual", "refine_points.move_scale",
        "refine_points.memory_mb", "refine_points.spill_mb", "refine_points.max_passes", "export.descriptors",
        "export.track_views", "allow_misaligned", "allow_large_gaussians", "allow_mismatched_images"]


def test_the_override_forms_give_one_config_and_keep_the_presets_other_knobs():
    expected = BuildConfig(method="plug", select=SelectSettings(anchors=60, k=32, seed=0),
                           aggregate=AggregateSettings(tau=0.2), allow_misaligned=True)
    assert BuildConfig.preset("plug", select={"anchors": 60}, aggregate={"tau": 0.2}, allow_misaligned=True) == expected
    dotted = {"select.anchors": 60, "aggregate.tau": 0.2, "allow_misaligned": True}
    assert BuildConfig.preset("plug", **dotted) == expected
    assert BuildConfig.preset("plug", select=SelectSettings(anchors=60), aggregate=AggregateSettings(tau=0.2),
                              allow_misaligned=True) == expected
    # a dict keeps the preset's other knobs of that stage; a dotted name after a whole stage refines it
    fast = BuildConfig.preset("plug-fast", register={"max_size": 320})
    assert fast.register == RegisterSettings(extractor="aliked-t16", max_size=320)
    assert BuildConfig.preset("split", select=SelectSettings(k=4), **{"select.seed": 9}).select == SelectSettings(
        anchors=32768, k=4, seed=9)


@pytest.mark.parametrize(("overrides", "message"), [
    ({"anchors": 60}, "BuildConfig has no setting 'anchors'"),
    ({"select.anchor": 60}, "SelectSettings has no setting 'select.anchor'; known settings: select.anchors, "
                            "select.k, select.seed"),
    ({"method.name": "plug"}, "BuildConfig has no setting 'method.name'"),
    ({"select": {"seeds": 1}}, "no setting 'select.seeds'"),
    ({"select": 60}, "select = 60 must be a SelectSettings"),
    ({"refine_points.enabled": "yes"}, "must be True, False or None"),
    ({"aggregate.tau": 1.5}, r"tau = 1.5 must be in \(0, 1\]"),
    ({"register.max_size": 16}, "max_size = 16 px is too small"),
])
def test_unknown_names_and_bad_values_are_refused_with_the_fix(overrides, message):
    with pytest.raises(InvalidConfigError, match=message):
        BuildConfig.preset("split", **overrides)


def test_to_dict_is_the_nested_build_json_config_and_from_dict_reads_it_back():
    plug = BuildConfig.preset("plug")
    assert plug.to_dict() == {
        "method": "plug", "split": {"beta": 1.4}, "aggregate": {"tau": 0.1, "backend": "auto"},
        "select": {"anchors": 16384, "k": 32, "seed": 0},
        "register": {"extractor": "disk", "sample_at": "auto", "precision": "auto", "feature_backend": "torch",
                     "max_size": 640},
        "refine_points": {"enabled": None, "views": 8, "radius": 3, "min_score": 0.75, "min_views": 3,
                          "max_residual": 1.0, "move_scale": 3.0, "memory_mb": 2048, "spill_mb": 16384,
                          "max_passes": 4},
        "export": {"descriptors": "float16", "track_views": 0}, "allow_misaligned": False,
        "allow_large_gaussians": False, "allow_mismatched_images": False,
    }
    recorded = {**plug.to_dict(), "selector": None, "device": "cpu", "package_version": "0.1.0"}
    assert BuildConfig.from_dict(recorded) == plug
    assert BuildConfig.from_dict({"method": "plug", "select": {"anchors": 16384}}) == plug  # missing: defaults


def test_from_dict_reads_the_flat_config_of_maps_built_before_the_stage_settings():
    assert BuildConfig.from_dict(OLD_BUILD_JSON_CONFIG) == BuildConfig(
        method="plug", select=SelectSettings(anchors=16384),
        register=RegisterSettings(sample_at="centre", precision="float32"),
        refine_points=RefinePointsSettings(enabled=True),
    )
    with pytest.raises(InvalidConfigError, match="no setting 'refine_radiuss'"):
        BuildConfig.from_dict({**OLD_BUILD_JSON_CONFIG, "refine_radiuss": 3})
