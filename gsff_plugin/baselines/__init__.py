"""Baselines the benchmark scores beside SplitGS-Loc / PlugGS-Loc, each producing a ``GSFFMap`` for the same
localizer: the paper's Table 3b ablations (Projection+Average, NN upsampling) and a classic SfM map.

- ``projection_average``: Gaussian centres projected into the training views, uniform mean of the features.
- ``nn_upsampling``: nearest-neighbour midpoints instead of the mixture-of-Gaussians split.
- ``sfm_map``: keypoints matched over pose-chosen pairs, triangulated at the known poses (``triangulation``).
- ``common``: a selection to a map, the same way ``build.build_map`` makes one.
"""

from .common import build_baseline, map_from_selection
from .nn_upsampling import nn_upsample, select_nn_upsampled
from .projection_average import projection_hits, select_projection_average
from .sfm_map import SfMConfig, build_sfm_map

SELECTORS = {"proj-avg": select_projection_average, "nn-upsampling": select_nn_upsampled}
"""Gaussian baselines by name: ``selector(gaussians, views, config) -> sampling.Selection``."""

__all__ = [
    "SELECTORS",
    "SfMConfig",
    "build_baseline",
    "build_sfm_map",
    "map_from_selection",
    "nn_upsample",
    "projection_hits",
    "select_nn_upsampled",
    "select_projection_average",
]
