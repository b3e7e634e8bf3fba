"""build_map's baseline selectors (same checks, same hashes, same map folder as SplitGS-Loc / PlugGS-Loc maps)."""

from __future__ import annotations

import copy
import json

import numpy as np
import pytest
from gsff_plugin.adapters import load_gaussians, load_views
from gsff_plugin.adapters.map_io import read_map
from gsff_plugin.adapters.synthetic_io import write_scene

from gsff_plugin.baselines import SELECTORS
from gsff_plugin.build.select import select_map_gaussians
from gsff_plugin.config import BuildConfig, RunSettings
from gsff_plugin.errors import InvalidConfigError
from gsff_plugin.features import get_extractor
from gsff_plugin.pipelines.build import build_map
from gsff_plugin.synthetic import make_scene

CONFIG = BuildConfig.preset("plug", select={"anchors": 300, "k": 8}, register={"max_size": 96},
                            refine_points={"enabled": False})  # maps = their selections
CPU = RunSettings(device="cpu")


def resolved(config: BuildConfig) -> BuildConfig:
    """``config`` with what its "auto" register settings resolve to on this CPU (as build.json records them)."""
    register = config.register
    extractor = get_extractor(register.extractor, "cpu", register.precision, register.feature_backend)
    return config.with_(register={"precision": extractor.precision, "feature_backend": extractor.backend,
                                  "sample_at": "centre"})


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory):
    return write_scene(make_scene("tiny", seed=3), tmp_path_factory.mktemp("tiny") / "scene")


def inputs(scene_dir):
    return scene_dir / "sparse", scene_dir / "images", scene_dir / "gaussians.ply"


@pytest.mark.parametrize("selector", sorted(SELECTORS))
def test_a_baseline_map_is_its_selection_with_the_builders_record(scene_dir, tmp_path, selector):
    colmap, images, gaussians = inputs(scene_dir)
    gsff_map = build_map(colmap, images, gaussians, tmp_path / "map", config=CONFIG, run=CPU, selector=selector)
    expected = SELECTORS[selector](load_gaussians(gaussians), load_views(colmap, images, max_size=96), CONFIG)
    np.testing.assert_array_equal(gsff_map.xyz, expected.gaussians.means.double().numpy())
    record = json.loads((tmp_path / "map" / "build.json").read_text())
    assert record["config"]["selector"] == selector and record["config"]["method"] == "plug"
    assert BuildConfig.from_dict(record["config"]) == resolved(CONFIG)
    assert set(record["stats"]["inputs"]["sha256"]) == {"gaussians.ply", *(p.name for p in colmap.iterdir())}
    np.testing.assert_array_equal(read_map(tmp_path / "map").xyz, gsff_map.xyz)


def test_an_unknown_selector_is_refused_before_any_work(scene_dir, tmp_path):
    with pytest.raises(InvalidConfigError, match="selector = 'nearest' is unknown"):
        build_map(*inputs(scene_dir), tmp_path / "map", config=CONFIG, run=CPU, selector="nearest")
    assert not (tmp_path / "map").exists()


def test_main_builds_a_named_conf_and_returns_the_map_folder(scene_dir, tmp_path):
    from gsff_plugin.pipelines.build import confs, main

    assert sorted(confs) == ["plug", "plug-fast", "split", "split-fast"]
    assert confs["plug"]["select"] == {"anchors": 16384, "k": 32, "seed": 0}
    assert confs["split"]["split"] == {"beta": 1.4}
    conf = copy.deepcopy(confs["plug"])
    conf["select"]["anchors"], conf["register"]["max_size"] = 300, 96
    conf["refine_points"]["enabled"], conf["select"]["k"] = False, 8
    assert conf["register"]["extractor"] == "disk"
    out = main(conf, *inputs(scene_dir), tmp_path / "map", run=CPU)
    assert out == tmp_path / "map"
    record = json.loads((out / "build.json").read_text())
    assert BuildConfig.from_dict(record["config"]) == resolved(CONFIG)
    colmap, images, gaussians = inputs(scene_dir)
    expected = select_map_gaussians(load_gaussians(gaussians), load_views(colmap, images, max_size=96), "plug",
                                    CONFIG.split, CONFIG.aggregate, CONFIG.select)
    np.testing.assert_array_equal(read_map(out).xyz, expected.gaussians.means.double().numpy())
