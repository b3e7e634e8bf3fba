"""gsff-plugin: SplitGS-Loc / PlugGS-Loc localization maps from trained 3D Gaussian Splatting.

The method lives in this package and works on plain torch tensors; file formats and outside toolkits
(pycolmap, plyfile, h5py) live in ``gsff_plugin.adapters``; scoring lives in ``gsff_plugin.eval``.
"""

import logging
import os

# OpenMP threads that spin while waiting make torch on a busy CPU several times slower (measured: one 1M-Gaussian
# view 20 s with spinning threads, 2.6 s passive). Takes effect only if torch is not imported yet; a user's own
# setting wins.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

__version__ = "0.1.0"

logger = logging.getLogger("gsff_plugin")
if not logger.handlers:
    _handler = logging.StreamHandler()
    _handler.setFormatter(logging.Formatter("[%(asctime)s gsff %(levelname)s] %(message)s", "%Y/%m/%d %H:%M:%S"))
    logger.addHandler(_handler)
    logger.setLevel(logging.INFO)
    logger.propagate = False
