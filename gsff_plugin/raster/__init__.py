"""Rasterizer with Inria 3DGS semantics: projection, per-view max composition weights, colour rendering.

``project`` (EWA projection; ``gaussian_shapes``, its view-independent part, kept for many views),
``view_max_weights`` (per Gaussian the max weight >= tau over a view's pixels and its pixel, torch or Triton
backend) and ``render`` (RGB and alpha). COLMAP pixel convention throughout: the centre of pixel (x, y) is
(x + 0.5, y + 0.5); poses are world-to-camera.
"""

from .projection import Projected, Shapes, gaussian_shapes, project
from .render import render
from .weights import ViewHits, view_max_weights

__all__ = ["Projected", "Shapes", "ViewHits", "gaussian_shapes", "project", "render", "view_max_weights"]
