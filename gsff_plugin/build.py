"""The map builder: COLMAP model + images + trained 3DGS -> a GSFF map folder (SplitGS-Loc / PlugGS-Loc).

Stages (timed into ``build.json``, the paper's Table A1): input checks, pre-filter, split, aggregation,
sampling (``sampling.select_map_gaussians``), registration (``registration.register_descriptors``), point
refinement (``point_refinement``, when ``BuildConfig.refine_points``), export
(``adapters.map_io.write_map``, atomic: an interrupted build leaves no map folder behind).
"""

from __future__ import annotations

import dataclasses
import hashlib
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from . import __version__, logger
from .config import BuildConfig
from .devices import resolve_device
from .errors import InputFileError, InvalidConfigError, OutputExistsError
from .features import Extractor, get_extractor
from .gsff_map import GSFFMap, Observations
from .point_refinement import RefineSettings, make_caches, refine_points
from .registration import LoadImageFn, register_descriptors
from .sampling import Selection, select_map_gaussians
from .views import View


def map_from_selection(
    selection: Selection,
    views: Sequence[View],
    extractor: Extractor,
    load_image: LoadImageFn,
    config: dict,
    max_size: int,
    sample_at: str = "auto",
    refine: RefineSettings | None = None,
) -> GSFFMap:
    """Register the descriptors of ``selection`` and return its map (tracks = the weight sets' argmax pixels).

    ``config`` is the JSON-able configuration stored with the map, with ``sample_at`` as used; ``sample_at``:
    where registration samples the features (``registration``; "auto": "centre" if the extractor has dense
    descriptors, else "argmax"); ``stats['timings']`` gets the selection's stage seconds plus ``registration``.
    ``refine``: run the point refinement (``point_refinement``) with these settings after registration, from the
    dense maps registration computes; its seconds go to ``timings['point_refinement']`` (the window gathering
    during registration included, and taken out of ``registration``), its statistics to
    ``stats['point_refinement']``, and the refined points and tracks into the map.
    """
    if sample_at == "auto":
        sample_at = "centre" if getattr(extractor, "has_dense_descriptors", False) else "argmax"
    if refine is not None and not getattr(extractor, "has_dense_descriptors", False):
        raise InvalidConfigError(
            f"refine_points needs an extractor with dense descriptors; {extractor.name} has none: "
            "use --features disk or --no-refine-points"
        )
    sets = selection.weight_sets
    means = selection.gaussians.means
    caches = make_caches(sets, means, views, refine, extractor.dim) if refine is not None else []
    clock = time.perf_counter()
    descriptors = register_descriptors(
        sets, extractor.describe, load_image, views, sample_at=sample_at, means=means,
        dense_fn=extractor.dense_descriptors if caches else None, on_dense=caches[0].collect if caches else None,
        normalized=not caches,
    )
    registration_seconds = time.perf_counter() - clock
    timings = {**selection.timings, "registration": registration_seconds}
    stats = {}
    observations = Observations.from_flat_pixels(
        sets.offsets.cpu(), sets.view_ids.cpu(), sets.pixels.cpu(), sets.weights.cpu(), [v.width for v in views]
    )
    xyz = means.double()
    if caches:
        gathered = caches[0].seconds
        clock = time.perf_counter()
        refined = refine_points(
            sets, means, selection.gaussians.scales.amax(dim=1), descriptors,
            torch.from_numpy(observations.pixels_xy).to(means.device), views, caches,
            lambda v: extractor.dense_descriptors(load_image(views[v])), refine,
        )
        timings["registration"] = registration_seconds - gathered
        timings["point_refinement"] = gathered + time.perf_counter() - clock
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
        config={**config, "sample_at": sample_at, "package_version": __version__},
        stats={
            "counts": selection.counts,
            "num_views": len(views),
            "mean_weight_set_size": float(sets.counts.double().mean()) if len(sets) else 0.0,
            **stats,
            "timings": timings,
        },
    )


def build_map(
    colmap_dir: str | Path,
    images_dir: str | Path,
    gaussians_path: str | Path,
    out_dir: str | Path,
    method: str = "split",
    device: str = "auto",
    overwrite: bool = False,
    config: BuildConfig | None = None,
    **config_overrides,
) -> GSFFMap:
    """Build a map and write it to ``out_dir``; returns the in-memory map.

    ``config`` (or the preset named by ``method`` with ``config_overrides`` such as ``tau``, ``beta``,
    ``anchors``, ``seed``, ``extractor``, ``max_size``) sets the method; ``device`` is auto | cpu | cuda.
    Every input is checked before any heavy work: the images must exist and be readable, the output folder
    must not exist (unless ``overwrite``), the Gaussians must be valid and in the COLMAP frame.
    """
    from .adapters import check_alignment, load_gaussians, load_image, load_views, read_reconstruction
    from .adapters.map_io import write_map

    start = time.perf_counter()
    config = config or BuildConfig.preset(method, **{k: v for k, v in config_overrides.items() if v is not None})
    device = resolve_device(device)
    out_dir = Path(out_dir)
    if out_dir.exists() and not overwrite:
        raise OutputExistsError(f"{out_dir} already exists: choose another --out or pass --overwrite")
    logger.info("building a %s map with %s", "SplitGS-Loc" if config.method == "split" else "PlugGS-Loc", config)

    reconstruction = read_reconstruction(colmap_dir)
    views = load_views(colmap_dir, images_dir, max_size=config.max_size)
    check_readable(views)
    gaussians = load_gaussians(gaussians_path).to(device)
    points_xyz = np.array([p.xyz for p in reconstruction.points3D.values()]).reshape(-1, 3)
    alignment = check_alignment(gaussians, views, points_xyz=points_xyz if len(points_xyz) else None)
    extractor = get_extractor(config.extractor, device)
    input_seconds = time.perf_counter() - start

    selection = select_map_gaussians(gaussians, views, config)
    gsff_map = map_from_selection(
        selection, views, extractor, lambda view: load_image(view).to(device),
        {**config.to_dict(), "device": device}, config.max_size, sample_at=config.sample_at,
        refine=config.refine_settings() if config.refine_points else None,
    )
    timings = {"inputs": input_seconds, **gsff_map.stats["timings"]}
    mapping_seconds = time.perf_counter() - start
    gsff_map.stats.update(
        inputs={
            "colmap_dir": str(colmap_dir), "images_dir": str(images_dir), "gaussians": str(gaussians_path),
            "sha256": input_hashes(colmap_dir, gaussians_path),
        },
        alignment=dataclasses.asdict(alignment),
        timings=timings,
        total_seconds=mapping_seconds,
    )
    write_map(gsff_map, out_dir, overwrite=overwrite)
    logger.info(
        "wrote %s: %d points, %.2f MB; mapping %.1f s (%s)", out_dir, len(gsff_map), gsff_map.size_mb(),
        mapping_seconds, ", ".join(f"{k} {v:.1f} s" for k, v in timings.items()),
    )
    return gsff_map


def check_readable(views: list[View]) -> None:
    """Raise one InputFileError listing the view images that no decoder can open (before any heavy work)."""
    import cv2

    unreadable = [str(v.image_path) for v in views if not cv2.haveImageReader(str(v.image_path))]
    if unreadable:
        shown = ", ".join(unreadable[:10]) + (f" and {len(unreadable) - 10} more" if len(unreadable) > 10 else "")
        raise InputFileError(f"{len(unreadable)} training images cannot be decoded: {shown}")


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
