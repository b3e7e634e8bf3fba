"""The batch: every query of an hloc query list localized against one map folder (``localize``), written line
by line as hloc results, per-query JSON-lines statistics and a summary; and its hloc-style entry point (``main``
with the named ``confs``). The method on one image is ``pipelines.localize_image``.

A query that fails (unreadable image, too few matches, PnP failure, below the confidence gate, any exception) is
recorded with its reason and left out of the results; the batch goes on. The queries run on an
``executors.Executor``'s ``actor_map``: in this process, or on Ray actors that each load the map once
(``--workers`` / ``--ray-address``, ``ray_backend``).
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pycolmap

from .. import logger
from ..adapters.atomic import atomic_write_text
from ..adapters.hloc_io import read_query_list, read_results, result_line
from ..adapters.line_log import LineLog
from ..adapters.map_io import read_map
from ..adapters.outputs import check_output_files
from ..config import LOCALIZER_PRESETS, LocalizerConfig, RunSettings
from ..devices import resolve_device
from ..errors import GSFFError, InputFileError, InvalidConfigError, MapFormatError
from ..executors import LocalExecutor
from ..features import get_extractor
from ..gsff_map import GSFFMap
from ..query.gate import LOW_CONFIDENCE
from ..query.result import LocalizationResult
from .localize_image import localize_image, query_image
from .ray_backend import make_executor

confs: dict[str, dict[str, Any]] = {name: dataclasses.asdict(preset) for name, preset in LOCALIZER_PRESETS.items()}
"""hloc-style named confs of ``main``: ``LocalizerConfig`` fields as plain dicts, one per preset (``default``,
``sparse``, ``fast``; ``config.LOCALIZER_PRESETS``)."""


def main(conf: dict[str, Any], map_dir: str | Path, queries: str | Path, images_dir: str | Path,
         results: str | Path, run: RunSettings | None = None) -> Path:
    """hloc-style entry point (as ``hloc.localize_sfm.main``): ``localize`` the queries of the hloc query list
    ``queries`` (images under ``images_dir``) against the map folder ``map_dir`` with the settings ``conf`` (a
    dict of ``LocalizerConfig`` fields, such as ``confs["default"]``; missing fields keep their defaults) and
    return the hloc results path ``results`` (its ``_stats.jsonl`` and ``_summary.json`` beside it); ``run``: as
    ``localize``'s."""
    fields = {field.name for field in dataclasses.fields(LocalizerConfig)}
    unknown = sorted(set(conf) - fields)
    if unknown:
        raise InvalidConfigError(f"conf: unknown LocalizerConfig field(s) {', '.join(unknown)}; use fields of "
                                 "LocalizerConfig, such as those of gsff_plugin.pipelines.localize.confs['default']")
    localize(map_dir, queries, images_dir, results, LocalizerConfig(**conf), run)
    return Path(results)


def localize(
    map_dir: str | Path,
    queries: str | Path,
    images_dir: str | Path,
    out: str | Path,
    config: LocalizerConfig | None = None,
    run: RunSettings | None = None,
    resume: bool = False,
) -> list[LocalizationResult]:
    """Localize every query of an hloc query list and write ``out`` (hloc results), ``out`` with the suffix
    ``_stats.jsonl`` (one JSON record per query) and ``_summary.json``. Returns the per-query results.
    ``resume``: the queries that ``out``'s statistics already hold (a batch that was stopped) are kept, not run
    again, and the others appended (``_finished``; other localizer settings than those recorded are an error).

    Results and statistics are appended as each query finishes (``adapters.line_log``); a query that fails for
    any reason (its exception included) is a stats line with its reason and a warning, and the batch goes on.
    Ctrl-C stops it with what is written (and the summary so far), then re-raises ``KeyboardInterrupt``. Before
    any work: outputs that are inputs, a wrong images folder and a map the extractor cannot match are errors.
    ``config``: the localizer settings (default ``LocalizerConfig()``); ``run``: the run settings (default
    ``RunSettings()``; its ``overwrite`` is not used: the results files are always replaced, never an input). The
    queries run on ``QueryLocalizer`` actors (``Executor.actor_map``): one in this process, on the map loaded for
    the checks, or with ``run.workers`` (a local Ray) or ``run.ray_address`` (a running cluster) one per Ray
    worker, each reading the map folder once (``ray_backend.make_executor``, docs/DISTRIBUTED.md); the lines are
    written in the query list's order as the results come back. ``run.device``: auto | cpu | cuda[:N], resolved
    here (and on each worker).
    """
    config = config or LocalizerConfig()
    run = run or RunSettings()
    device = resolve_device(run.device)
    out, images_dir = Path(out), Path(images_dir)
    try:
        query_list = read_query_list(queries)
        check_output_files([("--out", path) for path in (out, *stats_paths(out))],
                           [("query list (--queries)", queries), ("map folder (--map)", map_dir),
                            *(("query image (--images)", images_dir / name) for name, _ in query_list)])
        _require_some_images(images_dir, [name for name, _ in query_list])
        gsff_map = read_map(map_dir, with_tracks=False)
        _check_map(gsff_map, Path(map_dir), config, device)
        done = _finished(out, config) if resume else {}
        executor = make_executor(run)
    except KeyboardInterrupt:
        logger.error("interrupted before the first query; nothing was written")
        raise
    results: list[LocalizationResult] = list(done.values())
    if done:
        logger.info("resuming %s: %d of the %d queries are done, %d to run", out, len(done), len(query_list),
                    sum(name not in done for name, _ in query_list))
    try:
        # in this process the actor takes the map already loaded; a Ray actor reads the folder once
        source, executor = (gsff_map, LocalExecutor()) if executor is None else (str(map_dir), executor)
        outcomes = executor.actor_map(QueryLocalizer, (source, str(images_dir), config, device), "localize",
                                      [query for query in query_list if query[0] not in done])
        _write_batch(outcomes, out, results, keep=bool(done))
    except KeyboardInterrupt:
        _write_summary(out, results, config, interrupted=True)
        logger.error("interrupted after %d of %d queries; their results are in %s, their stats in %s",
                     len(results), len(query_list), out, stats_paths(out)[0])
        raise
    summary = _write_summary(out, results, config)
    logger.info(
        "localized %d / %d queries (%d below the confidence gate); mean %.0f matches, %.0f inliers (%.0f after "
        "refinement); %.0f ms extract, %.1f ms match, %.1f ms PnP, %.1f ms refinement",
        summary["num_localized"], summary["num_queries"], summary["num_low_confidence"], summary["mean_matches"],
        summary["mean_inliers"], summary["mean_refined_inliers"], summary["mean_extract_ms"],
        summary["mean_match_ms"], summary["mean_pnp_ms"], summary["mean_refine_ms"],
    )
    return results


def _finished(out: Path, config: LocalizerConfig) -> dict[str, LocalizationResult]:
    """The queries an earlier batch into ``out`` finished, by name: those with a statistics line (and, when they
    succeeded, their pose line). ``out`` and its statistics are rewritten to hold exactly those (a pose whose
    statistics line was never written is dropped: that query runs again). InvalidConfigError when the earlier
    summary records other localizer settings."""
    stats_path, summary_path = stats_paths(out)
    if not stats_path.exists():
        return {}
    recorded = json.loads(summary_path.read_text()).get("config") if summary_path.exists() else None
    if recorded is not None and recorded != dataclasses.asdict(config):
        changed = sorted(k for k, v in dataclasses.asdict(config).items() if recorded.get(k) != v)
        raise InvalidConfigError(f"--resume: {summary_path} was written with other localizer settings "
                                 f"({', '.join(changed)}); resume with the same settings, or choose another --out")
    poses = read_results(out) if out.exists() else {}
    names = {field.name for field in dataclasses.fields(LocalizationResult)} - {"cam_from_world"}
    done = {}
    for line in stats_path.read_text().splitlines():
        record = {key: value for key, value in json.loads(line).items() if key in names}
        pose = poses.get(record["name"])
        if not record["success"] or pose is not None:
            done[record["name"]] = LocalizationResult(**record, cam_from_world=pose if record["success"] else None)
    atomic_write_text(out, "".join(result_line(name, r.cam_from_world) + "\n" for name, r in done.items() if r.success))
    atomic_write_text(stats_path, "".join(json.dumps(r.stats()) + "\n" for r in done.values()))
    return done


def _write_batch(outcomes: Iterator[LocalizationResult], out: Path, results: list[LocalizationResult],
                 keep: bool = False) -> None:
    """The loop of ``localize``: each result of ``outcomes`` appended to ``results`` and its lines written at once
    (its pose to ``out`` when it succeeded, its statistics always); ``keep``: after the lines already there."""
    with LineLog(out, keep) as poses, LineLog(stats_paths(out)[0], keep) as stats:
        for result in outcomes:
            if result.success:
                poses.append(result_line(result.name, result.cam_from_world))
            else:
                details = f" ({'; '.join(result.doubts)})" if result.doubts else ""
                logger.warning("query %s not localized: %s%s", result.name, result.reason, details)
            stats.append(json.dumps(result.stats()))
            results.append(result)


def _require_some_images(images_dir: Path, names: list[str]) -> None:
    """InputFileError when none of the query images exists under ``images_dir`` (a wrong --images)."""
    if not any((images_dir / name).exists() for name in names):
        raise InputFileError(
            f"--images {images_dir}: none of the {len(names)} query images is there (first: "
            f"{images_dir / names[0]}); give the folder the query names are relative to"
        )


def _check_map(gsff_map: GSFFMap, map_dir: Path, config: LocalizerConfig, device: str) -> None:
    """Raise what would fail every query (no points, descriptors of another dimension than the extractor's);
    warn once of a map whose build recorded likely misaligned Gaussians."""
    if len(gsff_map) == 0:
        raise MapFormatError(f"{map_dir}: the map holds no points; rebuild it (gsff build)")
    extractor = get_extractor(gsff_map.extractor, device, config.precision, config.feature_backend)
    if extractor.dim != gsff_map.descriptor_dim:
        raise MapFormatError(
            f"{map_dir}: the map's descriptors are {gsff_map.descriptor_dim}-D but its extractor "
            f"{gsff_map.extractor} gives {extractor.dim}-D ones; rebuild the map (gsff build --extractor "
            f"{gsff_map.extractor})"
        )
    alignment = (gsff_map.stats or {}).get("alignment") or {}
    if alignment.get("likely_misaligned"):
        logger.warning(
            "%s was built from Gaussians that look misaligned with the COLMAP cameras (%.1f %% of the Gaussians "
            "in view; build.json stats.alignment): poses may be far off; rebuild it from aligned Gaussians",
            map_dir, 100 * float(alignment.get("visible_share", 0.0)),
        )
    if config.refine_iterations > 0 and not extractor.has_dense_descriptors:
        logger.info("the map's extractor %s gives no dense descriptors: poses are not refined", gsff_map.extractor)


def _write_summary(out: Path, results: list[LocalizationResult], config: LocalizerConfig,
                   interrupted: bool = False) -> dict:
    """Write ``summarize``'s summary (with ``"interrupted": true`` after Ctrl-C) beside ``out``; return it."""
    summary = summarize(results, config)
    if interrupted:
        summary["interrupted"] = True
    atomic_write_text(stats_paths(out)[1], json.dumps(summary, indent=2) + "\n")
    return summary


def stats_paths(results_path: Path) -> tuple[Path, Path]:
    """Paths of the per-query JSON-lines statistics and the summary written beside a results file."""
    return (results_path.with_name(results_path.stem + "_stats.jsonl"),
            results_path.with_name(results_path.stem + "_summary.json"))


def summarize(results: list[LocalizationResult], config: LocalizerConfig) -> dict:
    """Counts and means over the queries (means over all queries, failed ones included, as the paper's Table 4)."""
    def mean(field: str) -> float:
        return float(np.mean([getattr(r, field) for r in results])) if results else 0.0

    return {
        "num_queries": len(results),
        "num_localized": sum(r.success for r in results),
        "num_low_confidence": sum(r.reason == LOW_CONFIDENCE for r in results),
        "failed": {r.name: r.reason for r in results if not r.success},
        "mean_keypoints": mean("num_keypoints"),
        "mean_matches": mean("num_matches"),
        "mean_many_to_one": mean("num_many_to_one"),
        "mean_inliers": mean("num_inliers"),
        "mean_extract_ms": mean("extract_ms"),
        "mean_match_ms": mean("match_ms"),
        "mean_pnp_ms": mean("pnp_ms"),
        "mean_refined": mean("num_refined"),
        "mean_refined_inliers": mean("num_refined_inliers"),
        "mean_refine_ms": mean("refine_ms"),
        "config": dataclasses.asdict(config),
    }


class QueryLocalizer:
    """A loaded map and the query images' folder, localizing queries one at a time: the actor of ``localize``'s
    ``executor.actor_map`` (one per Ray actor with ``--workers``, each loading the map once; one in this process
    without). A query that fails is returned with its reason, never raised (KeyboardInterrupt aside)."""

    def __init__(self, gsff_map: GSFFMap | str | Path, images_dir: str | Path, config: LocalizerConfig | None = None,
                 device: str = "auto") -> None:
        """``gsff_map``: a loaded map, or its folder (read here)."""
        self.config = config or LocalizerConfig()
        self.device = resolve_device(device)
        self.map = gsff_map if isinstance(gsff_map, GSFFMap) else read_map(gsff_map, with_tracks=False)
        self.images_dir = Path(images_dir)

    def localize(self, name: str, camera: pycolmap.Camera) -> LocalizationResult:
        """The query ``images_dir / name`` taken by ``camera`` (a pycolmap.Camera of the stored image)."""
        try:
            image = query_image(self.images_dir / name)
            return localize_image(self.map, image, camera, self.config, name=name, device=self.device)
        except GSFFError as error:
            reason = str(error)
        except Exception as error:  # noqa: BLE001  (one query's bug must not lose the batch)
            logger.debug("query %s", name, exc_info=True)
            reason = f"unexpected {type(error).__name__}: {error}"
        return LocalizationResult(name=name, success=False, cam_from_world=None, reason=reason)
