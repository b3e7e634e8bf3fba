"""The built-in demo: a synthetic scene -> SplitGS-Loc map -> localized queries -> errors, on the CPU.

Every file it writes is what a real user has or gets: the scene folder (COLMAP model, images, 3DGS PLY, query
list, ground truth), the map folder and the hloc results with their statistics. The output folder holds
``DEMO_MARKER`` (``{"complete": false}`` until the run ends): only such a folder is replaced with
``overwrite``, and an unfinished one (a killed run) is replaced without it. A run that fails in a folder it
created removes that folder, so a rerun never refuses.
"""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

from .. import logger
from ..adapters import read_results
from ..adapters.atomic import atomic_write_text
from ..adapters.outputs import check_output
from ..adapters.synthetic_io import write_scene
from ..config import BuildConfig, RunSettings
from ..devices import resolve_device
from ..eval.metrics import compute_errors, summarize
from ..eval.report import method_label
from ..synthetic import make_scene
from .build import build_map
from .localize import localize

DEMO_PRESET = "demo"
"""The tiny room at the working resolution of real maps (640x480, 100k Gaussians): about 1-2 minutes on 2 cores."""
DEMO_MARKER = "gsff_demo.json"
"""The file that makes a folder a demo's output folder."""


def _unfinished(out_dir: Path) -> bool:
    """True when ``out_dir`` holds the marker of a demo run that did not end."""
    try:
        return json.loads((out_dir / DEMO_MARKER).read_text(encoding="utf-8")).get("complete") is False
    except (OSError, ValueError, AttributeError):
        return False


def run_demo(out_dir: str | Path, config: BuildConfig | None = None, run: RunSettings | None = None,
             scene_preset: str = DEMO_PRESET, seed: int = 0, scene=None) -> dict:
    """Run the whole pipeline on a synthetic scene in ``out_dir``; returns the eval summary plus map facts.

    ``out_dir/scene`` holds the scene, ``out_dir/map`` the map, ``out_dir/results.txt`` the poses. ``config``:
    the build settings (default the ``split`` preset); ``run``: the run settings (``device``, ``overwrite``;
    Ray is not used). ``scene``: an already made ``SyntheticScene`` to use instead of
    ``make_scene(scene_preset, seed)``. The device and ``out_dir`` are checked first (an existing ``out_dir``
    must be empty, or an earlier demo's with ``run.overwrite``; see the module docstring).
    """
    out_dir = Path(out_dir)
    config, run = config or BuildConfig(), run or RunSettings()
    device = resolve_device(run.device)
    replace = run.overwrite or _unfinished(out_dir) or (out_dir.is_dir() and not any(out_dir.iterdir()))
    check_output(out_dir, replace, marker=DEMO_MARKER, kind="demo folder")
    created = not out_dir.exists()
    out_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out_dir / DEMO_MARKER, json.dumps({"complete": False}) + "\n")
    try:
        summary = _run(out_dir, scene_preset, seed, config, RunSettings(device=device, overwrite=replace), scene)
    except BaseException:
        if created:
            shutil.rmtree(out_dir, ignore_errors=True)
        raise
    atomic_write_text(out_dir / DEMO_MARKER, json.dumps({"complete": True}) + "\n")
    return summary


def _run(out_dir: Path, preset: str, seed: int, config: BuildConfig, run: RunSettings, scene) -> dict:
    """The demo's four steps in ``out_dir`` (checked by ``run_demo``)."""
    scene_dir, map_dir, results_path = out_dir / "scene", out_dir / "map", out_dir / "results.txt"
    seconds = {}

    clock = time.perf_counter()
    if scene is None:
        logger.info("step 1/4: making the synthetic '%s' scene (seed %d): textured surfaces covered by "
                    "Gaussians, training and query cameras, rendered images -> %s", preset, seed, scene_dir)
        scene = make_scene(preset, seed=seed)
    write_scene(scene, scene_dir, overwrite=run.overwrite)
    seconds["scene"] = time.perf_counter() - clock

    clock = time.perf_counter()
    logger.info("step 2/4: building the %s map: weights of every Gaussian in every training view, "
                "sampling, one descriptor per Gaussian -> %s", method_label(config), map_dir)
    gsff_map = build_map(scene_dir / "sparse", scene_dir / "images", scene_dir / "gaussians.ply", map_dir,
                         config=config, run=run)
    seconds["build"] = time.perf_counter() - clock

    clock = time.perf_counter()
    logger.info("step 3/4: localizing the %d query images: keypoints, nearest map descriptor, pycolmap PnP, "
                "dense refinement -> %s", len(scene.query_views), results_path)
    localize(map_dir, scene_dir / "queries_with_intrinsics.txt", scene_dir / "images", results_path, run=run)
    seconds["localize"] = time.perf_counter() - clock

    logger.info("step 4/4: scoring the poses against the exact ground truth %s", scene_dir / "queries_gt.txt")
    summary = summarize(compute_errors(read_results(scene_dir / "queries_gt.txt"), read_results(results_path)))
    summary.update(map_points=len(gsff_map), map_mb=gsff_map.size_mb(), seconds=seconds,
                   stage_seconds=gsff_map.stats["timings"])
    table = format_table(summary)
    atomic_write_text(out_dir / "demo.md", table + "\n")
    print(table)
    return summary


def format_table(summary: dict) -> str:
    """A short markdown table of the demo's outcome."""
    rows = [
        ("queries localized", f"{summary['num_localized']} / {summary['num_queries']}"),
        ("median error", f"{summary['median_t_cm']:.2f} cm / {summary['median_r_deg']:.3f} deg"),
        ("recall at 5 cm / 5 deg", f"{100 * summary['recall']['5cm5deg']:.1f} %"),
        ("map", f"{summary['map_points']} points, {summary['map_mb']:.2f} MB"),
        ("time", ", ".join(f"{k} {v:.1f} s" for k, v in summary["seconds"].items())),
        ("build stages", ", ".join(f"{k} {v:.1f} s" for k, v in summary["stage_seconds"].items())),
    ]
    return "\n".join(["| demo | outcome |", "|---|---|"] + [f"| {name} | {value} |" for name, value in rows])
