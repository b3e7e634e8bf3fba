"""gsff-plugin: SplitGS-Loc / PlugGS-Loc localization maps from trained 3D Gaussian Splatting.

The method (the core) lives in this package and works on plain torch tensors; file formats and outside toolkits
(pycolmap, plyfile, h5py, images) live in ``gsff_plugin.adapters``; ``gsff_plugin.pipelines`` wires the two
(``build_map``, ``localize``, ``localize_image``, the dataset pipelines); scoring lives in ``gsff_plugin.eval``.
``dir(gsff_plugin)`` lists the API.

The core modules import this package for ``logger``, so it imports nothing when it loads: the public API below is
imported on first use (module ``__getattr__``, PEP 562).
"""

import logging

__version__ = "0.1.0"

logger = logging.getLogger("gsff_plugin")
if not logger.handlers:
    _handler = logging.StreamHandler()
    _handler.setFormatter(logging.Formatter("[%(asctime)s gsff %(levelname)s] %(message)s", "%Y/%m/%d %H:%M:%S"))
    logger.addHandler(_handler)
    logger.setLevel(logging.INFO)
    logger.propagate = False

__all__ = [
    "BuildConfig",
    "GSFFMap",
    "LocalizationResult",
    "LocalizerConfig",
    "RunSettings",
    "build_map",
    "localize",
    "localize_image",
    "read_map",
    "run_demo",
]


def __getattr__(name: str):
    """The public API names of ``__all__``, imported on first use."""
    if name not in __all__:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    from .adapters.map_io import read_map
    from .config import BuildConfig, LocalizerConfig, RunSettings
    from .gsff_map import GSFFMap
    from .pipelines.build import build_map
    from .pipelines.demo import run_demo
    from .pipelines.localize import localize
    from .pipelines.localize_image import localize_image
    from .query.result import LocalizationResult

    api = {"read_map": read_map, "BuildConfig": BuildConfig, "GSFFMap": GSFFMap, "build_map": build_map,
           "run_demo": run_demo, "LocalizationResult": LocalizationResult, "LocalizerConfig": LocalizerConfig,
           "localize": localize, "localize_image": localize_image, "RunSettings": RunSettings}
    return api[name]


def __dir__() -> list[str]:
    """The public API of ``__all__`` (not imported yet) and what the module holds (``logger``, ``__version__``,
    its loaded submodules)."""
    return sorted(set(__all__) | set(globals()))
