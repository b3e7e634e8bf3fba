"""Confidence gate benchmark: the numbers a pose's confidence is judged by, on true queries and foreign images.

Maps (SplitGS-Loc, the project's defaults: DISK, centre sampling; built once into ``--work`` and reused):
snowmiku_colmap (all 84 training photos mapped; the 13 held-out photos, every 8th by name, as queries) and the
demo scene (``gsff demo``'s room, 4 queries). Besides, two wrong maps: the demo map with its descriptors
shuffled among its points (features that belong elsewhere, as from a build given the wrong images), and 13
points of the demo map (the tiny map of huge Gaussians).

True queries: each scene's queries against its own map. Foreign images: lund_door (3 of its photos), sacre_coeur
(4), random noise (2) and a flat grey image against every map, 4 of snowmiku's queries against the demo map
and 2 demo queries against snowmiku's; the demo queries against the two wrong maps. Every query is
localized with the default localizer and the gate off; the per-query numbers are printed as distributions,
and the gate of ``LocalizerConfig`` (``--gate FIELD=VALUE`` to try others) is scored: true-positive rate = true
queries it accepts, among those whose pose is right (within 25 cm / 2 deg, in the scene's units);
false-positive rate = foreign images it accepts, among those that got a pose.

    nice -n 10 python -m benchmarks.confidence_gate                  # everything (maps built on the first run)
    nice -n 10 python -m benchmarks.confidence_gate --maps snowmiku  # one map's pairs (runs can go in parallel)
    nice -n 10 python -m benchmarks.confidence_gate --rescore --gate min_inliers=80   # another gate, same runs
    nice -n 10 python -m benchmarks.confidence_gate --descriptors pq32 pq16   # the same pairs on pq32 and pq16 maps
    python -m benchmarks.confidence_gate --smoke --work DIR          # the smallest setting (no shared data)

``--descriptors CODEC ...`` (``codec.CODECS``; default float16, the maps as built): for each codec in turn, the
scenes' maps compressed with ``pipelines.compress.compress_folder`` into ``--work`` (``maps/NAME-CODEC``) and the
two wrong maps derived from the compressed demo map, on the same query keypoints (each image is detected once);
a codec's records go to ``records-CODEC*.jsonl`` (float16's to ``records*.jsonl``), scored apart, also with
``--rescore``.

``--smoke``: the tiny synthetic room (6 training views, 2 queries at 160x120, 9000 Gaussians) in place of the
demo scene, its two wrong maps, and only the generated foreign images (noise, grey): the code paths, not the
gate's numbers.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import tempfile
import time
from pathlib import Path

import numpy as np
import pycolmap
import torch
from gsff_plugin.adapters import read_image
from gsff_plugin.adapters.colmap import read_reconstruction
from gsff_plugin.adapters.line_log import LineLog
from gsff_plugin.adapters.map_io import BUILD_FILE, read_map
from gsff_plugin.eval.metrics import compute_errors

from benchmarks.common import SceneSpec, SharedDetections, add_data_argument, prepare, synthetic
from gsff_plugin import logger
from gsff_plugin.codec import CODECS, FLOAT16
from gsff_plugin.config import LocalizerConfig, RunSettings
from gsff_plugin.features import DEFAULT_EXTRACTOR, get_extractor
from gsff_plugin.gsff_map import GSFFMap
from gsff_plugin.pipelines.build import build_map
from gsff_plugin.pipelines.compress import compress_folder
from gsff_plugin.pipelines.localize_image import localize_image
from gsff_plugin.query.gate import doubts
from gsff_plugin.query.result import LocalizationResult

DEFAULT_WORK = Path(tempfile.gettempdir()) / "gsff-confidence-gate"
SCENES = {
    "snowmiku": SceneSpec("snowmiku_colmap", "snowmiku_colmap", map_every=1),
    "demo": synthetic("demo", 0),
}
"""``demo``: the scene of ``gsff demo`` (4 queries)."""
SMOKE_SCENES = {"demo": synthetic("tiny", 0, num_train=6, num_query=2, size=(160, 120), num_gaussians=9000)}
CROSS = 4
"""At most this many queries of each scene (every third, from the first) are tried against the other's map."""
WRONG_MAPS = ("wrong-images", "tiny-map")
TINY_POINTS = 13
RIGHT = (0.25, 2.0)
"""A true query's pose counts as right within 25 cm and 2 deg (0.25 units of a real scene's model)."""


def prepare_maps(work: Path, device: str, only: set[str], data: Path, specs: dict[str, SceneSpec],
                 codec: str = FLOAT16) -> tuple[dict, dict]:
    """``(scenes, maps)``: the scene folders of ``specs`` by name and the maps as ``gsff localize`` reads them (the
    scenes', ``wrong-images``, ``tiny-map``; those in ``only``, plus demo's for the wrong maps). A scene's map is
    built into ``work/maps/NAME`` and, for a ``codec`` other than float16, compressed into
    ``work/maps/NAME-CODEC``, each once."""
    scenes = {name: prepare(spec, work, DEFAULT_EXTRACTOR, data)[0] for name, spec in specs.items()}
    maps = {}
    for name, scene in scenes.items():
        if name not in only and not (name == "demo" and only & set(WRONG_MAPS)):
            continue
        folder = work / "maps" / name
        if not (folder / BUILD_FILE).is_file():
            logger.info("building the %s map", name)
            build_map(scene.colmap_dir, scene.images_dir, scene.gaussians, folder,
                      run=RunSettings(device=device, overwrite=True))
        if codec != FLOAT16:
            source, folder = folder, work / "maps" / f"{name}-{codec}"
            if not (folder / BUILD_FILE).is_file():
                logger.info("compressing the %s map to %s", name, codec)
                compress_folder(source, folder, codec, overwrite=True)
        maps[name] = read_map(folder, with_tracks=False)
    if "demo" not in maps:
        return scenes, maps
    demo, rng = maps["demo"], np.random.default_rng(0)
    maps["wrong-images"] = GSFFMap(xyz=demo.xyz, descriptors=demo.descriptors[rng.permutation(len(demo))],
                                   extractor=demo.extractor, max_size=demo.max_size)
    rows = rng.choice(len(demo), TINY_POINTS, replace=False)
    maps["tiny-map"] = GSFFMap(xyz=demo.xyz[rows], descriptors=demo.descriptors[rows], extractor=demo.extractor,
                               max_size=demo.max_size)
    return scenes, maps


def pinhole(width: int, height: int, focal: float) -> pycolmap.Camera:
    return pycolmap.Camera(model="PINHOLE", width=width, height=height,
                           params=[focal, focal, width / 2, height / 2])


def foreign_images(data: Path | None) -> dict[str, list[tuple[str, torch.Tensor, pycolmap.Camera]]]:
    """Images of no mapped scene by source: ``(name, (3,H,W) image, camera)``; ``data``: the shared data folder
    (None: only the generated ones, noise and grey)."""
    sources = {}
    if data is not None:
        lund = data / "real" / "lund_door"
        camera = read_reconstruction(lund / "colmap_ground_truth").cameras[1]
        photos = sorted((lund / "images").glob("*.JPG"))[::4]
        sources["lund_door"] = [(p.name, read_image(p), camera) for p in photos]
        sacre = []
        for path in sorted((data / "real" / "sacre_coeur" / "mapping").glob("*.jpg"))[::3]:
            image = read_image(path)
            sacre.append((path.name, image, pinhole(image.shape[2], image.shape[1], 1.2 * max(image.shape[1:]))))
        sources["sacre_coeur"] = sacre
    generator = torch.Generator().manual_seed(0)
    sources["noise"] = [(f"noise{i}", torch.rand(3, 480, 640, generator=generator), pinhole(640, 480, 520.0))
                        for i in range(2)]
    sources["grey"] = [("grey0.5", torch.full((3, 480, 640), 0.5), pinhole(640, 480, 520.0))]
    return sources


def true_queries(scene) -> list[tuple[str, torch.Tensor, pycolmap.Camera]]:
    return [(name, read_image(scene.images_dir / name), camera) for name, camera in scene.query_list()]


def measure(scenes: dict, maps: dict, config: LocalizerConfig, device: str, records_path: Path,
            data: Path | None, shared: SharedDetections) -> list[dict]:
    """One record per (map, image): the source, whether it is a true query, the localizer's numbers (gate off)
    and, for true queries, the pose errors (m or model units, deg; inf / 180 without a pose). Each record is
    appended to ``records_path`` (JSON lines) as it is made. ``shared``: the query keypoints, shared with the
    other codecs' runs."""
    queries = {name: true_queries(scene) for name, scene in scenes.items()}
    foreign = foreign_images(data)
    pairs = []
    for map_name in (name for name in scenes if name in maps):
        pairs += [(map_name, map_name, True, item) for item in queries[map_name]]
        pairs += [(map_name, source, False, item) for source, items in foreign.items() for item in items]
        pairs += [(map_name, f"{other} queries", False, item) for other in scenes if other != map_name
                  for item in queries[other][::3][:CROSS]]
    pairs += [(wrong, "demo queries", False, item) for wrong in WRONG_MAPS for item in queries["demo"]]
    pairs = [pair for pair in pairs if pair[0] in maps]
    gt = {name: scene.gt_poses() for name, scene in scenes.items()}
    records = []
    with shared, LineLog(records_path) as log:
        for index, (map_name, source, true, (name, image, camera)) in enumerate(pairs):
            result = localize_image(maps[map_name], image, camera, config, name=name, device=device)
            record = {"map": map_name, "source": source, "true": true, **result.stats()}
            if true:
                estimate = {name: result.cam_from_world} if result.success else {}
                errors = compute_errors({name: gt[map_name][name]}, estimate)
                record.update(t_err=float(errors.t_err[0]), r_err=float(errors.r_err[0]))
            records.append(record)
            log.append(json.dumps(record))
            if index % 20 == 0:
                logger.info("%d / %d localized", index + 1, len(pairs))
    return records


METRICS = ("num_matches", "num_inliers", "inlier_ratio", "num_refined_inliers", "refine_rotation_deg",
           "refine_shift")


def group_of(record: dict) -> str:
    """A foreign record's group: its source, or the wrong map it was tried against."""
    return f"{record['map']} map" if record["map"] in WRONG_MAPS else record["source"]


def right(record: dict) -> bool:
    return record["true"] and record["t_err"] <= RIGHT[0] and record["r_err"] <= RIGHT[1]


def distributions(records: list[dict]) -> str:
    """Percentiles (0, 5, 25, 50, 75, 95, 100) of each number: true queries with a right pose, foreign images
    with a pose, by group."""
    groups = {"true, right pose": [r for r in records if right(r)],
              "true, wrong pose": [r for r in records if r["true"] and r["success"] and not right(r)],
              "foreign, with a pose": [r for r in records if not r["true"] and r["success"]]}
    for name in sorted({group_of(r) for r in records if not r["true"]}):
        groups[f"  {name}"] = [r for r in records if not r["true"] and group_of(r) == name and r["success"]]
    lines = ["| group | n | " + " | ".join(METRICS) + " |", "|---|---|" + "---|" * len(METRICS)]
    for group, members in groups.items():
        cells = []
        for metric in METRICS:
            values = np.array([m[metric] for m in members], dtype=np.float64)
            if len(values) == 0:
                cells.append("")
                continue
            q = np.percentile(values, [0, 5, 50, 95, 100])
            digits = 3 if metric in ("inlier_ratio", "refine_shift") else (2 if "deg" in metric else 0)
            cells.append(" / ".join(f"{v:.{digits}f}" for v in q))
        lines.append(f"| {group} | {len(members)} | " + " | ".join(cells) + " |")
    lines.append("")
    lines.append("(each cell: min / 5th / median / 95th percentile / max)")
    return "\n".join(lines)


def score(records: list[dict], gate: LocalizerConfig) -> str:
    """The gate's true-positive and false-positive rates, overall and per source / map."""
    fields = {f.name for f in dataclasses.fields(LocalizationResult)}

    def accepted(record: dict) -> bool:
        result = LocalizationResult(cam_from_world=None, **{k: v for k, v in record.items() if k in fields})
        return record["success"] and not doubts(result, gate, refined=gate.refine_iterations > 0)

    positives = [r for r in records if right(r)]
    wrong = [r for r in records if r["true"] and r["success"] and not right(r)]
    negatives = [r for r in records if not r["true"] and r["success"]]
    all_foreign = [r for r in records if not r["true"]]
    tp = sum(map(accepted, positives))
    fp = sum(map(accepted, negatives))
    lines = [
        f"gate: min_inliers {gate.min_inliers}, min_inlier_ratio {gate.min_inlier_ratio}, min_refined_inliers "
        f"{gate.min_refined_inliers}, max_refine_rotation_deg {gate.max_refine_rotation_deg}, max_refine_shift "
        f"{gate.max_refine_shift}",
        f"- true-positive rate: {tp} / {len(positives)} = {100 * tp / max(len(positives), 1):.1f} % of the true "
        f"queries with a right pose (of {sum(r['true'] for r in records)} true queries)",
        f"- false-positive rate: {fp} / {len(negatives)} = {100 * fp / max(len(negatives), 1):.1f} % of the foreign "
        f"images PnP gave a pose ({len(all_foreign)} foreign pairs in all; without the gate "
        f"{100 * len(negatives) / max(len(all_foreign), 1):.1f} % of them got a pose)",
        f"- true queries with a wrong pose accepted: {sum(map(accepted, wrong))} / {len(wrong)}",
    ]
    for map_name in dict.fromkeys(r["map"] for r in records):
        members = [r for r in positives if r["map"] == map_name]
        if members:
            lines.append(f"  - {map_name}: {sum(map(accepted, members))} / {len(members)} right poses accepted")
    for name in sorted({group_of(r) for r in negatives}):
        members = [r for r in negatives if group_of(r) == name]
        lines.append(f"  - {name}: {sum(map(accepted, members))} / {len(members)} foreign poses accepted")
    return "\n".join(lines)


def records_name(codec: str, suffix: str) -> str:
    """The records file of a run on the maps in ``codec`` (``records{-CODEC}{suffix}.jsonl``, no tag for float16);
    ``suffix``: ``-MAP-...`` of a run of some maps' pairs, or empty."""
    return f"records{'' if codec == FLOAT16 else '-' + codec}{suffix}.jsonl"


def records_codec(path: Path) -> str:
    """The codec of the maps a records file (``records_name``) was measured on."""
    tag = path.stem.removeprefix("records").split("-")[1:2]
    return tag[0] if tag and tag[0] in CODECS else FLOAT16


def read_records(work: Path, codec: str = FLOAT16) -> list[dict]:
    """The records of every run on the maps in ``codec`` in ``work``, one per (map, source, name)."""
    unique = {}
    for path in sorted(p for p in work.glob("records*.jsonl") if records_codec(p) == codec):
        for line in path.read_text(encoding="utf-8").splitlines():
            record = json.loads(line)
            unique.setdefault((record["map"], record["source"], record["name"]), record)
    return list(unique.values())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--work", type=Path, default=DEFAULT_WORK, help="scene cache and map folders")
    parser.add_argument("--device", default="cpu")
    add_data_argument(parser)
    parser.add_argument("--smoke", action="store_true",
                        help="the smallest setting: the tiny room for the demo scene, no shared data")
    parser.add_argument("--prepare-only", action="store_true", help="build the maps and stop")
    parser.add_argument("--maps", nargs="+", choices=[*SCENES, *WRONG_MAPS], default=[*SCENES, *WRONG_MAPS],
                        help="only the pairs of these maps (runs in parallel write their own records files)")
    parser.add_argument("--rescore", action="store_true",
                        help="score the records of the last run again (also those of an unfinished run)")
    parser.add_argument("--gate", nargs="*", default=[], metavar="FIELD=VALUE",
                        help="gate thresholds to score instead of LocalizerConfig's defaults")
    parser.add_argument("--descriptors", nargs="+", default=[FLOAT16], choices=CODECS, metavar="CODEC",
                        help="the maps' descriptor codecs, each run in turn on the same query keypoints: float16 "
                             "(the maps as built) or the maps compressed to pqN")
    args = parser.parse_args()
    gate = dataclasses.replace(LocalizerConfig(), **{k: type(getattr(LocalizerConfig(), k))(v) for k, v in
                                                     (item.split("=") for item in args.gate)})
    specs = SMOKE_SCENES if args.smoke else SCENES
    maps_asked = [name for name in args.maps if name in specs or name in WRONG_MAPS]
    suffix = "" if set(maps_asked) == {*specs, *WRONG_MAPS} else "-" + "-".join(maps_asked)
    shared = None if args.rescore else SharedDetections(get_extractor(DEFAULT_EXTRACTOR, args.device, gate.precision))
    for codec in [] if args.rescore else args.descriptors:
        start = time.perf_counter()
        scenes, maps = prepare_maps(args.work, args.device, set(maps_asked), args.data, specs, codec)
        logger.info("%s maps ready in %.0f s: %s", codec, time.perf_counter() - start,
                    ", ".join(f"{name} {len(m)} points" for name, m in maps.items()))
        if args.prepare_only:
            continue
        start = time.perf_counter()
        records = measure(scenes, maps, dataclasses.replace(gate, confidence_gate=False), args.device,
                          args.work / records_name(codec, suffix), None if args.smoke else args.data, shared)
        logger.info("%d localizations in %.0f s", len(records), time.perf_counter() - start)
    if args.prepare_only:
        return
    for index, codec in enumerate(args.descriptors):
        records = read_records(args.work, codec)
        print(("\n" if index else "") + f"maps in {codec}")
        print(distributions(records))
        print()
        print(score(records, gate))


if __name__ == "__main__":
    main()
