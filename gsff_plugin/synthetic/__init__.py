"""Synthetic 3DGS scenes with exact ground truth: textured surfaces covered by flat Gaussians plus the
artefacts of photometric training, training and query cameras, rendered images, and points for a COLMAP
model. ``make_scene`` builds one from a preset; ``gsff_plugin.adapters.synthetic_io.write_scene`` writes it
as the files a real user has (``gsff synth``)."""

from .presets import PRESETS, ArtefactConfig, Preset, get_preset
from .scene import SyntheticScene, make_scene, surface_gaussians

__all__ = ["PRESETS", "ArtefactConfig", "Preset", "SyntheticScene", "get_preset", "make_scene", "surface_gaussians"]
