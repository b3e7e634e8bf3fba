"""What the Gaussian baselines share with the map builder: their ``Selection`` becomes a ``GSFFMap`` the same way.

``build_baseline`` runs a selector on the same inputs as ``build_map`` (COLMAP folder, images folder, 3DGS file),
makes its map with ``build.map_from_selection`` (as the builder does: softmax over the weight set, so equal
weights give a uniform mean) and optionally writes the map folder.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from pathlib import Path

from .. import logger
from ..adapters import load_gaussians, load_image, load_views
from ..adapters.map_io import write_map
from ..config import BuildConfig
from ..devices import resolve_device
from ..features import get_extractor
from ..gaussians import Gaussians
from ..gsff_map import GSFFMap
from ..sampling import Selection
from ..views import View
from .build import map_from_selection

Selector = Callable[[Gaussians, Sequence[View], BuildConfig], Selection]
"""(Gaussians on the build device, training views, config) -> the selected map Gaussians with weight sets."""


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
    start = time.perf_counter()
    device = resolve_device(device)
    views = load_views(colmap_dir, images_dir, max_size=config.max_size)
    gaussians = load_gaussians(gaussians_path).to(device)
    extractor = get_extractor(config.extractor, device)
    selection = selector(gaussians, views, config)
    gsff_map = map_from_selection(
        selection, views, extractor, lambda view: load_image(view).to(device),
        {**config.to_dict(), "method": name, "device": device}, config.max_size, sample_at=config.sample_at,
    )
    gsff_map.stats["total_seconds"] = time.perf_counter() - start
    gsff_map.stats["inputs"] = {
        "colmap_dir": str(colmap_dir), "images_dir": str(images_dir), "gaussians": str(gaussians_path)
    }
    logger.info("%s map: %d points, %.2f MB, %.1f s", name, len(gsff_map), gsff_map.size_mb(),
                gsff_map.stats["total_seconds"])
    if out_dir is not None:
        write_map(gsff_map, out_dir, overwrite=overwrite)
    return gsff_map
