"""Query-by-query comparison of maps and localizer settings on the real snowmiku photos a map did not see.

Every ``--run LABEL=MAP[:field=value,...]`` localizes the same queries of ``shared/data/real/snowmiku_colmap``
with the map MAP and ``LocalizerConfig`` fields replaced (e.g. ``precision=bfloat16``,
``refine_iterations=0``); the first run is the reference. Queries (``--queries``): ``held`` the 13 photos held
out of the 3DGS fit (every 8th by name), ``unmapped`` the training photos that none of the maps has as a view,
``all`` both (55 for a map of every 2nd training photo). 13 queries are few: a median moves by a query's worth,
so compare the paired numbers (wins, the median of the per-query log ratio) over as many queries as there are.

    python -m benchmarks.paired_queries --queries all \\
        --run f32=MAP_F32:precision=float32 --run bf16=MAP_BF16:precision=bfloat16 [--out paired.json]
    python -m benchmarks.paired_queries --smoke --run a=MAP --run b=MAP:refine_iterations=0  # the first 2 held-out

Errors are camera-centre distances in cm (0.01 model units) and rotation angles in degrees against the COLMAP
model's poses; a failed query counts as an infinite error (it loses every pair). Times are per query, in ms.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
from pathlib import Path

import numpy as np
import pycolmap
from gsff_plugin.adapters import read_image
from gsff_plugin.adapters.colmap import read_reconstruction
from gsff_plugin.adapters.map_io import read_map
from gsff_plugin.eval.metrics import compute_errors
from gsff_plugin.eval.paired import compare_paired

from benchmarks.common import add_data_argument
from gsff_plugin.cli.threads import apply_thread_policy
from gsff_plugin.config import LocalizerConfig
from gsff_plugin.pipelines.localize_image import localize_image

STAGES = ("extract_ms", "match_ms", "pnp_ms", "refine_ms")


@dataclasses.dataclass
class Run:
    """One map with one localizer setting: ``label``, the map folder and the ``LocalizerConfig``."""

    label: str
    map_dir: Path
    config: LocalizerConfig


def parse_run(text: str) -> Run:
    """``LABEL=MAP[:field=value,...]`` -> Run; values are cast to the field's type (``true``/``false`` for bools)."""
    label, _, rest = text.partition("=")
    map_dir, _, settings = rest.partition(":")
    defaults = LocalizerConfig()
    overrides = {}
    for item in filter(None, settings.split(",")):
        name, _, value = item.partition("=")
        if not hasattr(defaults, name):
            raise SystemExit(f"--run {text!r}: LocalizerConfig has no field {name!r}")
        kind = type(getattr(defaults, name))
        overrides[name] = value == "true" if kind is bool else kind(value)
    if not label or not map_dir:
        raise SystemExit(f"--run {text!r}: expected LABEL=MAP[:field=value,...]")
    return Run(label, Path(map_dir), LocalizerConfig(**overrides))


def query_names(names: list[str], runs: list[Run], which: str) -> list[str]:
    """The held-out photos (every 8th of the sorted ``names``), the training photos no run's map has as a view,
    or both."""
    held = names[::8]
    mapped = set()
    for run in runs:
        mapped |= {view["name"] for view in json.loads((run.map_dir / "build.json").read_text())["views"]}
    unmapped = [name for name in names if name not in held and name not in mapped]
    return {"held": held, "unmapped": unmapped, "all": held + unmapped}[which]


def localize_all(runs: list[Run], queries: list[str], model: pycolmap.Reconstruction, images: Path) -> dict:
    """Localize the ``queries`` (photos in ``images``) with every run, the runs alternating per query:
    ``{label: {query: {"t": cm, "r": deg, "success": bool, stage ms...}}}``."""
    by_name = {image.name: image for image in model.images.values()}
    maps = {run.label: read_map(run.map_dir, with_tracks=False) for run in runs}
    gt = {name: by_name[name].cam_from_world().matrix() for name in queries}
    gt = {name: np.vstack([pose, [0, 0, 0, 1]]) for name, pose in gt.items()}
    records = {run.label: {} for run in runs}
    for name in queries:
        image = read_image(images / name)
        camera = model.cameras[by_name[name].camera_id]
        for run in runs:
            result = localize_image(maps[run.label], image, camera, run.config, name=name)
            estimate = {name: result.cam_from_world} if result.success else {}
            errors = compute_errors({name: gt[name]}, estimate)
            records[run.label][name] = {"t": 100 * float(errors.t_err[0]), "r": float(errors.r_err[0]),
                                        "success": result.success, **{s: getattr(result, s) for s in STAGES}}
        print(name, " ".join(f"{label}: {r[name]['t']:.2f} cm / {r[name]['r']:.3f} deg"
                             for label, r in records.items()), flush=True)
    return records


def report(records: dict, queries: list[str]) -> list[str]:
    """Per run: median errors, 1cm/1deg, median ms per stage; per run against the first: wins and log ratios."""
    lines = ["| run | median cm / deg | 1cm/1deg | localized | extract / match / PnP / refine ms (median) |",
             "|---|---|---|---|---|"]
    table = {label: {key: np.array([r[q][key] for q in queries], dtype=float) for key in ("t", "r", *STAGES)}
             for label, r in records.items()}
    for label, values in table.items():
        recall = 100 * np.mean((values["t"] < 1) & (values["r"] < 1))
        localized = int(np.isfinite(values["t"]).sum())
        stages = " / ".join(f"{np.median(values[s]):.0f}" for s in STAGES)
        lines.append(f"| {label} | {np.median(values['t']):.3f} / {np.median(values['r']):.4f} | {recall:.1f} % | "
                     f"{localized}/{len(queries)} | {stages} |")
    reference, *others = table
    for label in others:
        a, b = table[reference]["t"], table[label]["t"]
        paired = compare_paired(a, b)
        lines.append(f"{label} against {reference} ({len(queries)} queries): lower translation error on "
                     f"{paired.wins}, higher on {paired.losses}; rotation lower on "
                     f"{compare_paired(table[reference]['r'], table[label]['r']).wins}; median ratio "
                     f"{np.median(b) / np.median(a):.3f}; median per-query log ratio {paired.median_log_ratio:+.3f}")
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--run", action="append", required=True, type=parse_run,
                        help="LABEL=MAP[:field=value,...] (repeat; the first is the reference)")
    parser.add_argument("--queries", choices=("held", "unmapped", "all"), default="all")
    add_data_argument(parser)
    parser.add_argument("--smoke", action="store_true", help="the smallest setting: the first 2 held-out photos")
    parser.add_argument("--out", type=Path, help="write the per-query records here (JSON)")
    parser.add_argument("--threads", type=int, help="torch threads (default: the CLI's policy)")
    args = parser.parse_args()
    apply_thread_policy(args.threads)
    scene = args.data / "real" / "snowmiku_colmap"
    model = read_reconstruction(scene / "sparse")
    queries = query_names(sorted(image.name for image in model.images.values()), args.run, args.queries)
    if args.smoke:
        queries = query_names(sorted(image.name for image in model.images.values()), args.run, "held")[:2]
    records = localize_all(args.run, queries, model, scene / "images")
    if args.out:
        args.out.write_text(json.dumps(records, indent=1) + "\n")
    print(f"load average {os.getloadavg()[0]:.1f}")
    print("\n".join(report(records, queries)))


if __name__ == "__main__":
    main()
