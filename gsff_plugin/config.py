"""Map-building settings: a frozen dataclass with named presets, saved with every map (``build.json``).

Presets (``BuildConfig.preset(name, **overrides)``):
- ``split``: SplitGS-Loc as in the paper: tau 0.1, beta 1.4, 2 x 16384 anchors on parent centres, k 32.
- ``plug``: PlugGS-Loc: tau 0.1, 16384 anchors, k 32 (beta unused).
- ``split-fast`` / ``plug-fast``: the same method with a lighter feature extractor and a 480 px working size
  (feature registration is the slowest stage of a build: the paper's Table A1).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields, replace
from typing import Any

from .errors import InvalidConfigError
from .features import DEFAULT_EXTRACTOR
from .point_refinement import RefineSettings
from .registration import SAMPLE_AT
from .splitting import check_beta

METHODS = ("split", "plug")
PLUG_ANCHORS = 16384
"""STDLoc's number of anchors, used by PlugGS-Loc; SplitGS-Loc uses twice as many (paper, impl. details)."""


@dataclass(frozen=True)
class BuildConfig:
    """Settings of one map build.

    - ``method``: "split" (SplitGS-Loc) or "plug" (PlugGS-Loc).
    - ``tau``: composition-weight threshold in (0, 1].
    - ``beta``: side offset of the split children in units of the major-axis scale, in (0, sqrt 3).
    - ``anchors``: number of random anchors of the sampling (drawn among parents for "split").
    - ``k``: Gaussians per anchor group; ``seed``: seed of the anchor draw.
    - ``max_size``: longest image edge of the working resolution in pixels.
    - ``extractor``: feature extractor name (``gsff_plugin.features``).
    - ``backend``: rasterizer backend name (``gsff_plugin.raster``; "auto" picks by device).
    - ``sample_at``: where registration samples each view's feature: "centre" (the projection of the
      Gaussian's centre, the map point, which the localizer's dense refinement compares against), "argmax"
      (the paper's argmax pixel) or "auto" (the default: "centre" for extractors with dense descriptors,
      whose maps get refined, else "argmax"); see ``registration`` and docs/RESULTS.md for the comparison.
    - ``refine_points``: move each map point to where its descriptor is found in its views (``point_refinement``;
      needs an extractor with dense descriptors).
    - ``refine_views``: views searched per point, those of its largest composition weights.
    - ``refine_radius``: search window half-size in pixels around the centre's projection.
    - ``refine_min_score``: smallest cosine of a found observation.
    - ``refine_min_views``: observations a point needs to be triangulated (fewer: it keeps its centre).
    - ``refine_max_residual``: largest reprojection error in pixels of a kept observation.
    - ``refine_move_scale``: largest move, in units of the Gaussian's largest standard deviation.
    - ``refine_memory_mb``: memory budget of the cached descriptor windows (more needs more passes over the views).
    """

    method: str = "split"
    tau: float = 0.1
    beta: float = 1.4
    anchors: int = 2 * PLUG_ANCHORS
    k: int = 32
    seed: int = 0
    max_size: int = 640
    extractor: str = DEFAULT_EXTRACTOR
    backend: str = "auto"
    sample_at: str = "auto"
    refine_points: bool = False
    refine_views: int = 8
    refine_radius: int = 3
    refine_min_score: float = 0.75
    refine_min_views: int = 3
    refine_max_residual: float = 1.0
    refine_move_scale: float = 3.0
    refine_memory_mb: int = 2048

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise InvalidConfigError(f"method = {self.method!r} is unknown; use one of {', '.join(METHODS)}")
        if not 0.0 < self.tau <= 1.0:
            raise InvalidConfigError(f"tau = {self.tau} is outside (0, 1]; the paper uses 0.1")
        check_beta(self.beta)
        if not isinstance(self.refine_points, bool):
            raise InvalidConfigError(f"refine_points = {self.refine_points!r} must be true or false")
        if isinstance(self.refine_min_views, int) and self.refine_min_views < 2:
            raise InvalidConfigError(f"refine_min_views = {self.refine_min_views} must be at least 2 (triangulation)")
        for name in ("refine_min_score", "refine_max_residual", "refine_move_scale"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | float) or not value > 0:
                raise InvalidConfigError(f"{name} = {value!r} must be a positive number")
        for name in ("anchors", "k", "max_size", "refine_views", "refine_radius", "refine_min_views",
                     "refine_memory_mb"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise InvalidConfigError(f"{name} = {value!r} must be a positive integer")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int):
            raise InvalidConfigError(f"seed = {self.seed!r} must be an integer")
        if self.sample_at not in ("auto", *SAMPLE_AT):
            raise InvalidConfigError(
                f"sample_at = {self.sample_at!r} is unknown; use one of auto, {', '.join(SAMPLE_AT)}"
            )
        for name in ("extractor", "backend"):
            value = getattr(self, name)
            if not isinstance(value, str) or not value:
                raise InvalidConfigError(f"{name} = {value!r} must be a non-empty name")

    @staticmethod
    def preset(name: str, **overrides: Any) -> BuildConfig:
        """The named preset (``split``, ``plug``, ``split-fast``, ``plug-fast``) with some fields replaced."""
        if name not in PRESETS:
            raise InvalidConfigError(f"preset {name!r} is unknown; use one of {', '.join(PRESETS)}")
        return replace(PRESETS[name], **overrides)

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-ready dict of every field."""
        return asdict(self)

    @staticmethod
    def from_dict(values: dict[str, Any]) -> BuildConfig:
        """Inverse of ``to_dict``; unknown keys are an error, missing keys take the defaults."""
        known = {f.name for f in fields(BuildConfig)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise InvalidConfigError(f"unknown build setting(s) {unknown}; known settings: {sorted(known)}")
        return BuildConfig(**values)

    def refine_settings(self) -> RefineSettings:
        """The point refinement's settings (the ``refine_*`` fields)."""
        return RefineSettings(
            views=self.refine_views, radius=self.refine_radius, min_score=self.refine_min_score,
            min_views=self.refine_min_views, max_residual=self.refine_max_residual,
            move_scale=self.refine_move_scale, memory_mb=self.refine_memory_mb,
        )

    def __str__(self) -> str:
        return "\n".join(f"{f.name:>19}: {getattr(self, f.name)}" for f in fields(self))


PRESETS: dict[str, BuildConfig] = {
    "split": BuildConfig(method="split", anchors=2 * PLUG_ANCHORS),
    "plug": BuildConfig(method="plug", anchors=PLUG_ANCHORS),
    "split-fast": BuildConfig(method="split", anchors=2 * PLUG_ANCHORS, extractor="aliked-t16", max_size=480),
    "plug-fast": BuildConfig(method="plug", anchors=PLUG_ANCHORS, extractor="aliked-t16", max_size=480),
}
