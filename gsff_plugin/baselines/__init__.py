"""Baselines the benchmark scores beside SplitGS-Loc / PlugGS-Loc, each a selection of map Gaussians for the same
registration and localizer: the paper's Table 3b ablations (Projection+Average, NN upsampling); their maps are built by
``gsff_plugin.pipelines.build.build_map(selector=name)``, the classic SfM map by ``gsff_plugin.pipelines.sfm_map``.

- ``projection_average``: Gaussian centres projected into the training views, uniform mean of the features.
- ``nn_upsampling``: nearest-neighbour midpoints instead of the mixture-of-Gaussians split.
"""

from .nn_upsampling import nn_upsample, select_nn_upsampled
from .projection_average import projection_hits, select_projection_average

SELECTORS = {"proj-avg": select_projection_average, "nn-upsampling": select_nn_upsampled}
"""Gaussian baselines by name: ``selector(gaussians, views, config) -> sampling.Selection``."""

__all__ = [
    "SELECTORS",
    "nn_upsample",
    "projection_hits",
    "select_nn_upsampled",
    "select_projection_average",
]
