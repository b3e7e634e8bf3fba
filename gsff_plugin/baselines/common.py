"""What the Gaussian baselines share with the map builder: their ``Selection`` becomes a ``GSFFMap`` the same way.

``map_from_selection`` registers one descriptor per selected Gaussian (``registration.register_descriptors``:
softmax over the weight set, so equal weights give a uniform mean) and fills the map as ``build.build_map``
does; ``build_baseline`` runs a selector on the same inputs as ``build_map`` (COLMAP folder, images folder,
3DGS file) and optionally writes the map folder.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from pathlib import Path

import torch

from .. import __version__, logger
from ..config import BuildConfig
from ..devices import resolve_device
from ..features import Extractor, get_extractor
from ..gaussians import Gaussians
from ..gsff_map import GSFFMap, Observations
from ..registration import LoadImageFn, register_descriptors
from ..sampling import Selection
from ..views import View

Selector = Callable[[Gaussians, Sequence[View], BuildConfig], Selection]
"""(Gaussians on the build device, training views, config) -> the selected map Gaussians with weight sets."""


def map_from_selection(
    selection: Selection,
    views: Sequence[View],
    extractor: Extractor,
    load_image: LoadImageFn,
    config: dict,
    max_size: int,
) -> GSFFMap:
    """Register the descriptors of ``selection`` and return its map (tracks = the weight sets' pixels).

    ``config`` is the JSON-able configuration stored with the map; ``stats['timings']`` gets the selection's
    stage seconds plus ``registration``.
    """
    clock = time.perf_counter()
    descriptors = register_descriptors(selection.weight_sets, extractor.describe, load_image, views)
    registration_seconds = time.perf_counter() - clock
    sets = selection.weight_sets.to("cpu")
    return GSFFMap(
        xyz=selection.gaussians.means.double(),
        descriptors=descriptors,
        extractor=extractor.name,
        max_size=max_size,
        scores=sets.psi,
        parent_ids=selection.parent_ids,
        rgb=(selection.gaussians.rgb * 255).round().to(torch.uint8),
        views=list(views),
        observations=Observations.from_flat_pixels(
            sets.offsets, sets.view_ids, sets.pixels, sets.weights, [v.width for v in views]
        ),
        config={**config, "package_version": __version__},
        stats={
            "counts": selection.counts,
            "num_views": len(views),
            "mean_weight_set_size": float(sets.counts.double().mean()) if len(sets) else 0.0,
            "timings": {**selection.timings, "registration": registration_seconds},
        },
    )


def build_baseline(
    name: str,
    selector: Selector,
    colmap_dir: str | Path,
    images_dir: str | Path,
    gaussians_path: str | Path,
    config: BuildConfig,
    out_dir: str | Path | None = None,
    device: str = "auto",
    overwrite: bool = False,
) -> GSFFMap:
    """Run ``selector`` on the inputs of ``build_map`` and make its map (written to ``out_dir`` if given).

    ``stats['total_seconds']`` is the mapping time from loading the inputs to the finished map (not writing).
    """
    from ..adapters import load_gaussians, load_image, load_views

    start = time.perf_counter()
    device = resolve_device(device)
    views = load_views(colmap_dir, images_dir, max_size=config.max_size)
    gaussians = load_gaussians(gaussians_path).to(device)
    extractor = get_extractor(config.extractor, device)
    selection = selector(gaussians, views, config)
    gsff_map = map_from_selection(
        selection, views, extractor, lambda view: load_image(view).to(device),
        {**config.to_dict(), "method": name, "device": device}, config.max_size,
    )
    gsff_map.stats["total_seconds"] = time.perf_counter() - start
    gsff_map.stats["inputs"] = {
        "colmap_dir": str(colmap_dir), "images_dir": str(images_dir), "gaussians": str(gaussians_path)
    }
    logger.info("%s map: %d points, %.2f MB, %.1f s", name, len(gsff_map), gsff_map.size_mb(),
                gsff_map.stats["total_seconds"])
    if out_dir is not None:
        from ..adapters.map_io import write_map

        write_map(gsff_map, out_dir, overwrite=overwrite)
    return gsff_map
