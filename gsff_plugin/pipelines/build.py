"""The map builder: COLMAP model + images + trained 3DGS -> a GSFF map folder (SplitGS-Loc / PlugGS-Loc).

Stages (timed into ``build.json``, the paper's Table A1): input checks, pre-filter, split, aggregation,
sampling (``build.select.select_map_gaussians``), registration (``build.register.register_descriptors``), point
refinement (``build.refine_points``; by default with extractors that have dense descriptors,
``RefinePointsSettings.runs``), the descriptor codec's training (``export.descriptors`` other than float16:
``adapters.quantizer.compress_map``, seeded with ``select.seed``), export (``adapters.map_io.write_map``, atomic: an
interrupted build leaves no map folder behind).

``build_map`` takes a ``BuildConfig`` (``BuildConfig.preset(name, **overrides)`` for a preset) and the run's
``RunSettings``; ``main(conf, ...)`` takes one of the named nested dicts of ``confs`` (hloc's style) and returns the
map folder.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import math
import time
from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np
import torch

from .. import __version__, logger
from ..adapters import AlignmentReport, check_alignment, load_gaussians, load_image, load_views, read_reconstruction
from ..adapters.alignment import MAX_OVERSIZED_SHARE, MAX_SCENE_SCALE, misalignment_cause, oversized_share
from ..adapters.atomic import scratch_folder
from ..adapters.images import check_images
from ..adapters.map_io import BUILD_FILE, write_map
from ..adapters.outputs import check_output
from ..adapters.quantizer import compress_map
from ..baselines import SELECTORS
from ..build import view_agreement
from ..build.refine_points import RefinePointsSettings, images_mismatch, refine_points
from ..build.register import LoadImageFn, register_descriptors
from ..build.select import Selection, select_map_gaussians
from ..build.view_agreement import agreement, sample_pairs
from ..build.window_cache import make_caches, registration_hook
from ..codec import FLOAT16
from ..config import PRESETS, BuildConfig, RunSettings
from ..devices import resolve_device
from ..errors import FrameMismatchError, ImageMismatchError, InvalidConfigError, InvalidGaussiansError
from ..executors import Executor
from ..features import Extractor, get_extractor
from ..features.base import MIN_IMAGE_SIZE
from ..gaussians import Gaussians
from ..gsff_map import GSFFMap, Observations
from ..views import View
from .before_registration import check_before_registration
from .mapreduce import Aggregator, WindowFiller, register_descriptors_on
from .ray_backend import make_executor

confs: dict[str, dict] = {name: preset.to_dict() for name, preset in PRESETS.items()}
"""The presets as plain nested dicts (``{"method": "split", "split": {"beta": 1.4}, "select": {...}, ...}``), by
name: what ``main`` takes, as hloc's ``confs``; copy one and change a knob for another build."""
WINDOWS_PREFIX = "gsff-windows-"
"""Name prefix of the point refinement's temporary folders in ``TMPDIR``."""


def map_from_selection(
    selection: Selection,
    views: Sequence[View],
    extractor: Extractor,
    load_image: LoadImageFn,
    config: dict,
    max_size: int,
    sample_at: str = "auto",
    executor: Executor | None = None,
    worker_device: str = "auto",
    refine: RefinePointsSettings | None = None,
    seed: int = 0,
) -> GSFFMap:
    """Register the descriptors of ``selection`` and return its map (tracks = the weight sets' argmax pixels).

    ``config`` is the JSON-able configuration stored with the map (``BuildConfig.to_dict``'s shape), with
    ``register.sample_at`` as used; ``sample_at``: where registration samples the features
    (``build.register``; "auto": "centre" if the extractor has dense descriptors, else "argmax");
    ``stats['timings']`` gets the selection's stage seconds plus ``registration``.
    ``executor``: run the registration on it (``mapreduce``: its workers make the extractor by name on
    ``worker_device`` and read the images from the views' paths), else in this process.
    Without ``refine``, registration keeps the features of a sample of points (drawn with ``seed``) in two views
    each, and ``stats['view_agreement']`` gets their agreement (``build.view_agreement``).
    ``refine``: run the point refinement (``build.refine_points``) with these settings after registration, from the
    dense maps registration computes (with ``executor``: in its tasks, and the further passes too); its seconds
    go to ``timings['point_refinement']`` (the choice of the valid pairs and the window gathering during
    registration included, the gathering taken out of ``registration``; with ``executor`` that gathering stays in
    ``registration``), its statistics to ``stats['point_refinement']``, and the refined points and tracks into the
    map.
    """
    if sample_at == "auto":
        sample_at = "centre" if getattr(extractor, "has_dense_descriptors", False) else "argmax"
    if refine is not None and not getattr(extractor, "has_dense_descriptors", False):
        raise InvalidConfigError(
            f"the point refinement needs an extractor with dense descriptors; {extractor.name} has none: "
            "use --extractor disk or --no-refine-points"
        )
    sets = selection.weight_sets
    means = selection.gaussians.means
    with window_scratch(refine is not None and executor is None) as spill_dir:
        clock = time.perf_counter()
        caches = [] if refine is None else make_caches(
            sets, means, views, extractor.dim, views_per_point=refine.views, radius=refine.radius,
            memory_mb=refine.memory_mb, spill_mb=refine.spill_mb, spill_dir=spill_dir, max_passes=refine.max_passes)
        making = time.perf_counter() - clock
        clock = time.perf_counter()
        pairs = sample_pairs(sets, seed) if refine is None else None
        if executor is None:
            descriptors = register_descriptors(
                sets, extractor.describe, load_image, views, sample_at=sample_at, means=means,
                dense_fn=extractor.dense_descriptors if caches else None,
                on_dense=registration_hook(caches) if caches else None, normalized=not caches, pairs=pairs,
            )

            def fill(cache, desc: str) -> None:  # a further window cache's pass over its views, in this process
                cache.fill(lambda v: extractor.dense_descriptors(load_image(views[v])), desc)

        else:
            descriptors = register_descriptors_on(
                executor, sets, views, extractor.name, sample_at, means, device=worker_device,
                precision=extractor.precision, backend=extractor.backend, cache=caches[0] if caches else None,
                pairs=pairs,
            )
            fill = WindowFiller(executor, extractor.name, worker_device, extractor.precision, extractor.backend)
        registration_seconds = time.perf_counter() - clock
        timings = {**selection.timings, "registration": registration_seconds}
        stats = {} if pairs is None else {"view_agreement": agreement(pairs)}
        observations = Observations.from_flat_pixels(
            sets.offsets.cpu(), sets.view_ids.cpu(), sets.pixels.cpu(), sets.weights.cpu(), [v.width for v in views]
        )
        xyz = means.double()
        if caches:
            gathered = sum(cache.seconds for cache in caches)  # registration's pass: the others come later
            clock = time.perf_counter()
            refined = refine_points(
                sets, means, selection.gaussians.scales.amax(dim=1), descriptors,
                torch.from_numpy(observations.pixels_xy).to(means.device), views, caches, fill, refine,
            )
            timings["registration"] = registration_seconds - gathered
            timings["point_refinement"] = making + gathered + time.perf_counter() - clock
            xyz, descriptors = refined.xyz, torch.nn.functional.normalize(refined.descriptor_sums, dim=1)
            observations = Observations(observations.offsets, observations.view_ids, refined.pixels.cpu(),
                                        observations.weights)
            stats["point_refinement"] = refined.stats
            logger.info("point refinement: %s", refined.stats)
    sets = sets.to("cpu")
    return GSFFMap(
        xyz=xyz,
        descriptors=descriptors,
        extractor=extractor.name,
        max_size=max_size,
        scores=sets.psi,
        parent_ids=selection.parent_ids,
        rgb=(selection.gaussians.rgb * 255).round().to(torch.uint8),
        views=list(views),
        observations=observations,
        config={**config, "register": {**config.get("register", {}), "sample_at": sample_at},
                "package_version": __version__},
        stats={
            "counts": selection.counts,
            "num_views": len(views),
            "mean_weight_set_size": float(sets.counts.double().mean()) if len(sets) else 0.0,
            **stats,
            "timings": timings,
        },
    )


@contextlib.contextmanager
def window_scratch(wanted: bool) -> Iterator[Path | None]:
    """A temporary folder (``adapters.atomic.scratch_folder``: in ``TMPDIR``, marked with this process so that a
    later build removes it if this one is killed) for the point refinement's spilled window chunks, removed on
    exit; None when not ``wanted`` or when none can be made (then further chunks cost passes, with a warning)."""
    if not wanted:
        yield None
        return
    stack = contextlib.ExitStack()
    try:
        folder = stack.enter_context(scratch_folder(WINDOWS_PREFIX))
    except OSError as error:
        logger.warning("point refinement: no temporary folder for the descriptor windows (%s); window chunks "
                       "beyond refine_points.memory_mb will cost more passes over the views (set TMPDIR)", error)
        yield None
        return
    with stack:
        yield folder


def build_map(
    colmap_dir: str | Path,
    images_dir: str | Path,
    gaussians_path: str | Path,
    out_dir: str | Path,
    config: BuildConfig | None = None,
    run: RunSettings | None = None,
    selector: str | None = None,
    transforms: str | Path | None = None,
    executor: Executor | None = None,
) -> GSFFMap:
    """Build a map and write it to ``out_dir``; returns the in-memory map.

    Build settings, what the map is (recorded in its ``build.json``): ``config`` (default the ``split`` preset;
    another with ``BuildConfig.preset(name, **overrides)``), ``selector`` and ``transforms``. ``config.method``
    (split | plug) is SplitGS-Loc or PlugGS-Loc. ``selector``: None (that method's sampling) or a baseline of
    ``baselines.SELECTORS`` (proj-avg, nn-upsampling), which chooses the map Gaussians instead; the map's config
    records it as ``selector``. ``transforms``: nerfstudio's dataparser_transforms.json for a splatfacto PLY.
    Run settings, how it runs (``run``, default ``RunSettings()``): ``device`` (auto | cpu | cuda); ``overwrite``
    replaces only a previous map folder (one holding ``build.json``), never an input or anything else;
    ``workers`` (a local Ray with that many workers) or ``ray_address`` (a running Ray cluster) run the per-view
    stages as Ray tasks (``ray_backend.make_executor``; docs/DISTRIBUTED.md), as does a ready ``executor``; the
    map is the single-process one (descriptors within float32 rounding).
    Every input and the output are checked before any heavy work (``check_inputs``); the map's size, the map
    folder's room (``before_registration``) and the point refinement's window plan after the selection, before
    registration; the training images against the model before the map is written, by the point refinement's
    statistics where it ran (``build.refine_points.images_mismatch``), else by registration's
    (``build.view_agreement.images_mismatch``): ImageMismatchError, nothing written, unless
    ``config.allow_mismatched_images`` (then ``stats['image_mismatch']``: the ``signal`` that judged and its
    ``numbers``).
    """
    start = time.perf_counter()
    config = config or BuildConfig()
    run = run or RunSettings()
    if selector is not None and selector not in SELECTORS:
        raise InvalidConfigError(f"selector = {selector!r} is unknown; use one of {', '.join(SELECTORS)} or None")
    worker_device, device = run.device, resolve_device(run.device)
    views, gaussians, alignment = check_inputs(
        colmap_dir, images_dir, gaussians_path, out_dir, config, device, run.overwrite, transforms
    )
    label = selector or ("SplitGS-Loc" if config.method == "split" else "PlugGS-Loc")
    logger.info("building a %s map with these settings:\n%s", label, config)
    extractor = get_extractor(config.register.extractor, device, config.register.precision,
                              config.register.feature_backend)
    executor = executor or make_executor(run)
    input_seconds = time.perf_counter() - start

    if selector is not None:
        selection = SELECTORS[selector](gaussians, views, config)
    else:
        selection = select_map_gaussians(
            gaussians, views, config.method, config.split, config.aggregate, config.select,
            aggregate=Aggregator(executor, worker_device) if executor is not None else None,
        )
    refine = config.refine_points if config.refine_points.runs(extractor.has_dense_descriptors) else None
    ran = config.with_(**{"refine_points.enabled": refine is not None, "register.precision": extractor.precision,
                          "register.feature_backend": extractor.backend})
    recorded = {**ran.to_dict(), "selector": selector, "device": device}
    note = check_before_registration(selection, config, out_dir, extractor.dim, len(views), selector)
    gsff_map = map_from_selection(
        selection, views, extractor, lambda view: load_image(view).to(device), recorded,
        config.register.max_size, sample_at=config.register.sample_at, executor=executor,
        worker_device=worker_device, refine=refine, seed=config.select.seed,
    )
    timings = {"inputs": input_seconds, **gsff_map.stats["timings"]}
    mapping_seconds = time.perf_counter() - start
    gsff_map.stats.update(
        inputs={
            "colmap_dir": str(colmap_dir), "images_dir": str(images_dir), "gaussians": str(gaussians_path),
            "transforms": None if transforms is None else str(transforms),
            "sha256": input_hashes(colmap_dir, gaussians_path),
        },
        alignment=dataclasses.asdict(alignment),
        timings=timings,
        total_seconds=mapping_seconds,
    )
    if note:
        logger.warning("%s", note)
        gsff_map.stats["small_map"] = note
    signal = "point_refinement" if "point_refinement" in gsff_map.stats else "view_agreement"
    judge = images_mismatch if signal == "point_refinement" else view_agreement.images_mismatch
    mismatch = judge(gsff_map.stats.get(signal))
    if mismatch and not config.allow_mismatched_images:
        raise ImageMismatchError(
            f"{out_dir} is not written: the images of {images_dir} do not look like the photos of the COLMAP model "
            f"{colmap_dir}: {mismatch}. Give --images the folder of the photos the model was made from (the same "
            "names for the same photos), or pass --allow-mismatched-images to write the map anyway"
        )
    if mismatch:
        logger.warning("the training images do not look like the photos of the COLMAP model: %s", mismatch)
        gsff_map.stats["image_mismatch"] = {"signal": signal, "numbers": mismatch}
    if config.export.track_views:
        strongest = gsff_map.observations.strongest(config.export.track_views)
        gsff_map = dataclasses.replace(gsff_map, observations=strongest)
    export_map = gsff_map
    if config.export.descriptors != FLOAT16:
        gsff_map = compress_map(gsff_map, config.export.descriptors, seed=config.select.seed)
    write_map(gsff_map, out_dir, overwrite=run.overwrite, export_map=export_map)
    logger.info(
        "wrote %s: %d points, %.2f MB; mapping %.1f s (%s)", out_dir, len(gsff_map), gsff_map.size_mb(),
        mapping_seconds, ", ".join(f"{k} {v:.1f} s" for k, v in timings.items()),
    )
    return gsff_map


def main(conf: dict, colmap_dir: str | Path, images_dir: str | Path, gaussians: str | Path, out_dir: str | Path,
         **options) -> Path:
    """Build the map of ``conf`` (one of ``confs``, or a nested dict of the same shape: missing knobs take the
    defaults, ``BuildConfig.from_dict``) from the COLMAP model, its images and the 3DGS file ``gaussians``, and
    write it to ``out_dir``; returns the map folder. ``options`` go to ``build_map`` (``run``, ``selector``,
    ``transforms``, ``executor``)."""
    build_map(colmap_dir, images_dir, gaussians, out_dir, config=BuildConfig.from_dict(conf), **options)
    return Path(out_dir)


def check_inputs(
    colmap_dir: str | Path,
    images_dir: str | Path,
    gaussians_path: str | Path,
    out_dir: str | Path,
    config: BuildConfig,
    device: str,
    overwrite: bool = False,
    transforms: str | Path | None = None,
) -> tuple[list[View], Gaussians, AlignmentReport]:
    """Everything ``build_map`` checks before the heavy work: ``(views, Gaussians on device, alignment)``.

    In order: the output (``adapters.outputs.check_output``: writable, legal names, not an input, only a map
    folder replaced), the COLMAP files' sizes and model, every training image decoded at its camera's size,
    the Gaussians, their size against the scene's (InvalidGaussiansError unless ``config.allow_large_gaussians``)
    and their frame (FrameMismatchError unless ``config.allow_misaligned``).
    """
    inputs = [
        ("3DGS file (--gaussians)", gaussians_path), ("COLMAP folder (--colmap)", colmap_dir),
        ("images folder (--images)", images_dir), ("nerfstudio transforms (--transforms)", transforms),
    ]
    check_output(out_dir, overwrite, marker=BUILD_FILE, inputs=inputs, kind="map folder")
    reconstruction = read_reconstruction(colmap_dir)
    views = load_views(colmap_dir, images_dir, max_size=config.register.max_size)
    small = min(views, key=lambda v: min(v.width, v.height), default=None)
    if small is not None and min(small.width, small.height) < MIN_IMAGE_SIZE:
        max_size = config.register.max_size
        needed = math.ceil(max_size * MIN_IMAGE_SIZE / min(small.width, small.height))
        raise InvalidConfigError(
            f"max_size = {max_size}: view {small.name} is {small.width}x{small.height} px at that size, "
            f"below the {MIN_IMAGE_SIZE} px a side the extractors describe; use --max-size {needed} or more"
        )
    check_images(views)
    gaussians = load_gaussians(gaussians_path, transforms=transforms).to(device)
    points_xyz = np.array([p.xyz for p in reconstruction.points3D.values()]).reshape(-1, 3)
    share, extent = oversized_share(gaussians, points_xyz, views)
    if share > MAX_OVERSIZED_SHARE and not config.allow_large_gaussians:
        raise InvalidGaussiansError(
            f"{gaussians_path}: {share:.1%} of the {len(gaussians)} Gaussians are over {MAX_SCENE_SCALE:g} times "
            f"larger than the whole scene ({extent:.3g} units across): scales stored as standard deviations "
            "instead of their logs, or a broken export? Pass --allow-large-gaussians to build anyway"
        )
    alignment = check_alignment(gaussians, views, points_xyz=points_xyz if len(points_xyz) else None,
                                warn=config.allow_misaligned)
    if alignment.likely_misaligned and not config.allow_misaligned:
        cause = misalignment_cause(len(gaussians), views)
        if cause is not None:
            raise FrameMismatchError(f"{gaussians_path} and the COLMAP model {colmap_dir} do not fit: {cause}")
        raise FrameMismatchError(
            f"{gaussians_path} and the COLMAP model {colmap_dir} look like different coordinate frames: "
            f"{alignment.summary()}. Train the 3DGS on this COLMAP model (for a nerfstudio export pass its "
            "--transforms dataparser_transforms.json), or pass --allow-misaligned to build anyway"
        )
    return views, gaussians, alignment


def input_hashes(colmap_dir: str | Path, gaussians_path: str | Path) -> dict[str, str]:
    """SHA-256 of the Gaussians file and of each file of the COLMAP model (name -> hex digest)."""
    files = [Path(gaussians_path)] + sorted(p for p in Path(colmap_dir).iterdir() if p.is_file())
    digests = {}
    for path in files:
        digest = hashlib.sha256()
        with open(path, "rb") as handle:
            for block in iter(lambda: handle.read(1 << 20), b""):
                digest.update(block)
        digests[path.name] = digest.hexdigest()
    return digests
