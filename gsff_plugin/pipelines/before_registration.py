"""The build's checks after the selection and before registration, the heavy part (docs/ARCHITECTURE.md, "Faults").

``check_before_registration``, in order: a map far smaller than asked (``small_map_note``) with fewer than
``MIN_MAP_POINTS`` points is refused (InvalidGaussiansError); a codec other than float16 needs at least
``codec.CENTROIDS`` points (InvalidConfigError); the map folder must fit on ``--out``'s disk
(``adapters.outputs.check_room``). The point refinement's window plan (its passes over the views) is checked
where its caches are made (``build.window_cache.make_caches``).
"""

from __future__ import annotations

from pathlib import Path

import torch

from ..adapters.map_io import map_folder_bytes
from ..adapters.outputs import check_room
from ..build.select import Selection
from ..codec import CENTROIDS, FLOAT16
from ..config import BuildConfig, LocalizerConfig
from ..errors import InvalidConfigError, InvalidGaussiansError

MIN_MAP_POINTS = LocalizerConfig().min_inliers
"""A map far smaller than asked (``small_map_note``) and with fewer points than this is refused, not written."""
SMALL_MAP_SHARE = 0.05
"""A map with fewer points than this share of min(anchors, input Gaussians) gets a warning saying why (the demo
scene's counts are in docs/RESULTS.md)."""


def check_before_registration(selection: Selection, config: BuildConfig, out_dir: str | Path, dim: int,
                              num_views: int, selector: str | None = None) -> str | None:
    """Check ``selection`` (module docstring) for a map of ``dim``-dimensional descriptors over ``num_views``
    views written to ``out_dir``; returns the small-map note to warn with (None when the map is not small or a
    baseline ``selector`` chose the Gaussians)."""
    note = small_map_note(selection.counts, config) if selector is None else None
    if note and len(selection.gaussians) < MIN_MAP_POINTS:
        raise InvalidGaussiansError(
            f"{out_dir} is not written: {note}. Fewer than {MIN_MAP_POINTS} points give no pose the localizer's "
            "confidence gate passes (LocalizerConfig.min_inliers)"
        )
    codec = config.export.descriptors
    if codec != FLOAT16 and len(selection.gaussians) < CENTROIDS:
        raise InvalidConfigError(f"{out_dir} is not written: --descriptors {codec} trains {CENTROIDS} centroids, the "
                                 f"map has {len(selection.gaussians)} points; use --descriptors {FLOAT16}")
    track_views = config.export.track_views
    entries = torch.diff(selection.weight_sets.offsets.cpu())
    exported = int((entries.clamp(max=track_views) if track_views else entries).sum())
    check_room(out_dir, map_folder_bytes(len(selection.gaussians), exported, dim, num_views), "map folder")
    return note


def small_map_note(counts: dict[str, int], config: BuildConfig) -> str | None:
    """Why a map is far smaller than asked (``SMALL_MAP_SHARE``), from the selection's counts; else None."""
    expected = min(config.select.anchors, counts["input"])
    if counts["selected"] >= SMALL_MAP_SHARE * expected:
        return None
    children = f", {counts['valid']} of their {counts['children']} split children" if counts["children"] else ""
    return (
        f"the map has only {counts['selected']} points for {config.select.anchors} anchors: "
        f"{counts['after_prefilter']} of the {counts['input']} Gaussians reach a composition weight >= tau = "
        f"{config.aggregate.tau} in some view{children}, {counts['valid']} with a non-empty weight set; Gaussians "
        "far larger than the scene or a few occluding the views leave little to sample (check the 3DGS's scales, "
        "or lower tau)"
    )
