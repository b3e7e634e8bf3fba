"""Poses through the inverted-file index: a map folder's queries localized with the exact matcher and with the index
at several nprobe, paired query by query, with the share of brute force's nearest neighbours the index finds.

``--map FOLDER`` is a map that stores an index (``gsff compress MAP --out MAP2 --descriptors float16 --ivf-lists
N``; one without is indexed at load, ``adapters.inverted_index.map_index``), ``--scene`` the scene folder of its
queries (``queries_with_intrinsics.txt``, ``queries_gt.txt``, ``images/``; ``--names`` keeps the names listed in a
file, one a line). Printed first: the map's points and lists, the seconds and the process's resident memory after
reading it (no tracks), after preparing its descriptors for the exact matcher (``query.match.prepare_map``) and
after building the index from the stored lists. Each query is localized with the default localizer and ``matcher``
exact, then ivf at each ``--nprobe`` (one keypoint extraction shared by all). Per matcher: median error, recall at 5
cm / 5 deg and 25 cm / 2 deg, the localizer's median matching ms (``match_ms``: the query's keypoints against the
map), the share of the exact matcher's matches (each keypoint's nearest map descriptor, above ``match_threshold``)
it finds too, and the paired wins / losses on the camera-centre error against exact with the two-sided sign test
(ties dropped; a failed query has an infinite error).

``--distractors H5 [H5 ...]`` (hloc feature files, e.g. other map folders' ``features.h5``: every image group's
``descriptors (D, N)``) adds their descriptors to ``--map`` as points far outside its scene (a seeded box 1000
scene extents away, one track entry each in the map's first view, at its corner pixel; ``--distractor-points``
keeps a seeded sample of that many), writes that map folder into ``--work`` and stores its index of ``--ivf-lists``
lists (``gsff compress``'s ``compress_folder``, float16), and measures that folder.

    python -m benchmarks.index_poses --map MAP_IVF --scene SCENE --nprobe 4 8 16
    python -m benchmarks.index_poses --map MAP --distractors OTHER/features.h5 --ivf-lists 4096 --work W --scene S
    python -m benchmarks.index_poses --smoke --work /tmp/index-poses   # the tiny scene's plug map, 64 lists, and
        # 2000 distractors from its own features.h5

Errors in cm (0.01 scene units) and degrees.
"""

from __future__ import annotations

import argparse
import os
import time
from dataclasses import replace
from pathlib import Path

import h5py
import numpy as np
from gsff_plugin.adapters import read_image
from gsff_plugin.adapters.inverted_index import default_lists, map_index
from gsff_plugin.adapters.map_io import FEATURES_FILE, read_map, write_map
from gsff_plugin.adapters.real_scenes import read_scene

from benchmarks.common import SharedDetections, markdown_table, rss
from benchmarks.compact_maps import localize_query, paired, smoke_map
from gsff_plugin.cli.threads import apply_thread_policy
from gsff_plugin.config import LocalizerConfig
from gsff_plugin.features import get_extractor
from gsff_plugin.gsff_map import GSFFMap, Observations
from gsff_plugin.pipelines import localize_image as localize_module
from gsff_plugin.pipelines.compress import compress_folder

SMOKE_LISTS = 64
"""Lists of the smoke map's index; its nprobe 1 and 64 (all lists: the exact matcher's matches)."""
SMOKE_DISTRACTORS = 2000
"""Distractors of the smoke map, drawn from its own features.h5."""


class RecordedMatches:
    """While active (``with``), every match set ``localize_image`` gets (``match_map``) is kept in ``found``, in
    call order."""

    def __enter__(self) -> RecordedMatches:
        self.found, self.original = [], localize_module.match_map

        def record(*args, **kwargs):
            self.found.append(self.original(*args, **kwargs))
            return self.found[-1]

        localize_module.match_map = record
        return self

    def __exit__(self, *exc) -> None:
        localize_module.match_map = self.original


def found_share(exact, matches) -> float:
    """The share of the ``exact`` matcher's matches (query keypoint -> map point) that ``matches`` holds too
    (1.0 when exact has none)."""
    if len(exact.query_idx) == 0:
        return 1.0
    mine = dict(zip(matches.query_idx.tolist(), matches.map_idx.tolist(), strict=True))
    return float(np.mean([mine.get(q) == m for q, m in zip(exact.query_idx.tolist(), exact.map_idx.tolist(),
                                                             strict=True)]))


def descriptor_datasets(f: h5py.File) -> list[str]:
    """The names of the ``descriptors`` datasets of an open hloc feature file, in h5py's visiting order (image
    names may hold slashes: nested groups)."""
    names = []
    f.visititems(lambda name, item: names.append(name) if name.rsplit("/", 1)[-1] == "descriptors" and isinstance(
        item, h5py.Dataset) else None)
    return names


def hloc_descriptors(paths: list[Path], limit: int | None, seed: int) -> np.ndarray:
    """``(N, D) float32`` unit rows: every image's ``descriptors (D, n)`` of the hloc feature files ``paths``, in
    file and ``descriptor_datasets`` order, or a seeded sample of ``limit`` of them (kept in that order)."""
    parts = []
    for path in paths:
        with h5py.File(path, "r") as f:
            parts += [np.asarray(f[name], dtype=np.float32).T for name in descriptor_datasets(f)]
    rows = np.concatenate(parts)
    if limit is not None and limit < len(rows):
        rows = rows[np.sort(np.random.default_rng(seed).choice(len(rows), limit, replace=False))]
    return rows / np.linalg.norm(rows, axis=1, keepdims=True)


def with_distractors(base: GSFFMap, descriptors: np.ndarray, seed: int) -> GSFFMap:
    """``base`` (with its tracks) and one point per row of ``descriptors``: ids after base's, positions drawn
    (seeded) in a box of the scene's extent whose corner lies 1000 extents from the scene's centre along every axis,
    one track entry each in view 0 at pixel (0.5, 0.5) with weight 0; scores 0, no parent, black."""
    num, obs = len(descriptors), base.observations
    low, high = base.xyz.min(axis=0), base.xyz.max(axis=0)
    extent = float((high - low).max())
    far = (low + high) / 2 + extent * (1000 + np.random.default_rng(seed).uniform(0, 1, (num, 3)))
    observations = Observations(
        offsets=np.concatenate([obs.offsets, obs.offsets[-1] + np.arange(1, num + 1)]),
        view_ids=np.concatenate([obs.view_ids, np.zeros(num, dtype=np.int64)]),
        pixels_xy=np.concatenate([obs.pixels_xy, np.full((num, 2), 0.5)]),
        weights=np.concatenate([obs.weights, np.zeros(num, dtype=np.float32)]))
    return GSFFMap(
        xyz=np.concatenate([base.xyz, far]), descriptors=np.concatenate([base.descriptors, descriptors]),
        extractor=base.extractor, max_size=base.max_size,
        point_ids=np.concatenate([base.point_ids, base.point_ids.max() + np.arange(1, num + 1)]),
        scores=np.concatenate([base.scores, np.zeros(num, dtype=np.float32)]),
        parent_ids=np.concatenate([base.parent_ids, np.full(num, -1)]),
        rgb=np.concatenate([base.rgb, np.zeros((num, 3), dtype=np.uint8)]), views=base.views,
        observations=observations, config=base.config, stats={**base.stats, "distractors": num})


def distractor_map(folder: Path, sources: list[Path], limit: int | None, lists: int | None, work: Path) -> Path:
    """The map folder ``folder`` with the distractors of ``sources`` (``hloc_descriptors``, ``with_distractors``)
    written into ``work``, then re-stored there with its index of ``lists`` lists (None: ``default_lists``);
    returns that last folder. Prints what it added and the index's training seconds."""
    base = read_map(folder)
    seed = int(base.config.get("select", {}).get("seed", 0))
    combined = with_distractors(base, hloc_descriptors(sources, limit, seed), seed)
    plain, indexed = work / f"{folder.name}-distractors", work / f"{folder.name}-distractors-ivf"
    write_map(combined, plain, overwrite=True)
    lists = lists or default_lists(len(combined))
    start = time.perf_counter()
    compress_folder(plain, indexed, "float16", overwrite=True, ivf_lists=lists)
    print(f"{folder.name}: {len(base):,} points and {len(combined) - len(base):,} distractors from "
          f"{', '.join(path.name for path in sources)}; gsff compress with {lists} lists "
          f"{time.perf_counter() - start:.1f} s")
    return indexed


def timed_mib(fn) -> tuple[float, float, object]:
    """Seconds of ``fn()``, this process's resident MiB after it, and its result."""
    start = time.perf_counter()
    result = fn()
    return time.perf_counter() - start, rss() / 2**20, result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--map", type=Path, help="map folder (storing an index: gsff compress --ivf-lists)")
    parser.add_argument("--scene", type=Path, help="scene folder with the queries and their ground truth")
    parser.add_argument("--nprobe", type=int, nargs="+", default=[4, 8, 16])
    parser.add_argument("--names", type=Path, help="file of the query names to use, one a line (default: all)")
    parser.add_argument("--distractors", type=Path, nargs="+", default=[],
                        help="hloc feature files whose descriptors are added to --map as far-away points")
    parser.add_argument("--distractor-points", type=int, help="a seeded sample of this many distractors")
    parser.add_argument("--ivf-lists", type=int, help="with --distractors: lists of the index (default 4 sqrt(M))")
    parser.add_argument("--work", type=Path, help="with --distractors or --smoke: folder for the maps written")
    parser.add_argument("--smoke", action="store_true",
                        help=f"the tiny scene's plug map, {SMOKE_DISTRACTORS} distractors, {SMOKE_LISTS} lists")
    parser.add_argument("--threads", type=int, help="torch threads (default: the CLI's policy)")
    args = parser.parse_args()
    apply_thread_policy(args.threads)
    if (args.smoke or args.distractors) and args.work is None:
        parser.error("--smoke and --distractors need --work")
    if args.smoke:
        args.work.mkdir(parents=True, exist_ok=True)
        args.scene, maps = smoke_map(args.work)
        args.map, args.nprobe, args.ivf_lists = maps["plug"], [1, SMOKE_LISTS], SMOKE_LISTS
        args.distractors, args.distractor_points = [args.map / FEATURES_FILE], SMOKE_DISTRACTORS
    elif args.map is None or args.scene is None:
        parser.error("give --map and --scene (or --smoke)")
    if args.distractors:
        args.work.mkdir(parents=True, exist_ok=True)
        args.map = distractor_map(args.map, args.distractors, args.distractor_points, args.ivf_lists, args.work)
    scene = read_scene(args.scene)
    cameras, gt = dict(scene.query_list()), scene.gt_poses()
    names = list(cameras)
    if args.names:
        wanted = set(args.names.read_text().split())
        names = [name for name in names if name in wanted]

    read_s, read_mib, gsff_map = timed_mib(lambda: read_map(args.map, with_tracks=False))
    copy_s, copy_mib, _ = timed_mib(lambda: gsff_map.descriptors_on("cpu"))
    index_s, index_mib, held = timed_mib(lambda: map_index(gsff_map))
    stored = "stored" if gsff_map.coarse is not None else "trained at load"
    print(f"{args.map.name}: {len(gsff_map):,} points, {held.index.nlist} lists ({stored}); read {read_s:.2f} s "
          f"({read_mib:,.0f} MiB resident), prepared for the exact matcher {copy_s:.2f} s ({copy_mib:,.0f} MiB), index "
          f"{index_s:.2f} s ({index_mib:,.0f} MiB)")

    base = LocalizerConfig()
    configs = {"exact": replace(base, matcher="exact")}
    configs.update({f"ivf {nprobe}": replace(base, matcher="ivf", nprobe=nprobe) for nprobe in args.nprobe})
    runs = {key: (gsff_map, config) for key, config in configs.items()}
    records = {key: {} for key in configs}
    recall = {key: [] for key in configs}
    shared = SharedDetections(get_extractor(gsff_map.extractor, "cpu", base.precision, base.feature_backend))
    for name in names:
        with shared, RecordedMatches() as recorded:
            found = localize_query(runs, read_image(scene.images_dir / name), cameras[name], gt[name], name)
        shared.cache.clear()
        exact = recorded.found[0]
        for (key, record), matches in zip(found.items(), recorded.found, strict=True):
            records[key][name] = record
            recall[key].append(found_share(exact, matches))

    header = ["matcher", "median cm / deg", "5cm5deg %", "25cm2deg %", "match ms", "NN recall %",
              "wins / losses vs exact"]
    rows = []
    reference = np.array([records["exact"][n]["t"] for n in names])
    for key in configs:
        t = np.array([records[key][n]["t"] for n in names])
        r = np.array([records[key][n]["r"] for n in names])
        rows.append([key, f"{np.median(t):.2f} / {np.median(r):.3f}", f"{100 * np.mean((t < 5) & (r < 5)):.1f}",
                     f"{100 * np.mean((t < 25) & (r < 2)):.1f}",
                     f"{np.median([records[key][n]['match_ms'] for n in names]):.1f}",
                     f"{100 * np.mean(recall[key]):.1f}", "-" if key == "exact" else paired(reference, t)])
    print(f"{scene.name}: {len(names)} queries; load average {os.getloadavg()[0]:.1f}")
    print(markdown_table(header, rows))


if __name__ == "__main__":
    main()
