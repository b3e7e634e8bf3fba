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
from .features.base import MIN_IMAGE_SIZE
from .registration import SAMPLE_AT
from .splitting import check_beta

METHODS = ("split", "plug")
PLUG_ANCHORS = 16384
"""STDLoc's number of anchors, used by PlugGS-Loc; SplitGS-Loc uses twice as many (paper, impl. details)."""
MIN_MAX_SIZE = 2 * MIN_IMAGE_SIZE
"""Smallest working resolution (longest edge, px) a build accepts: the extractors describe images of at least
MIN_IMAGE_SIZE px a side (measured: 24 px works at 4:3, 16 px fails), which this keeps up to a 2:1 aspect;
``build.check_inputs`` checks each view's short side."""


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
    - ``allow_misaligned``: build even when ``adapters.check_alignment`` finds the Gaussians in another frame.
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
    allow_misaligned: bool = False

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise InvalidConfigError(f"method = {self.method!r} is unknown; use one of {', '.join(METHODS)}")
        if not 0.0 < self.tau <= 1.0:
            raise InvalidConfigError(f"tau = {self.tau} is outside (0, 1]; the paper uses 0.1")
        check_beta(self.beta)
        for name in ("anchors", "k", "max_size"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise InvalidConfigError(f"{name} = {value!r} must be a positive integer")
        if self.max_size < MIN_MAX_SIZE:
            raise InvalidConfigError(
                f"max_size = {self.max_size} px is too small to rasterize and describe the views; use at least "
                f"{MIN_MAX_SIZE} (the default is 640)"
            )
        if not isinstance(self.allow_misaligned, bool):
            raise InvalidConfigError(f"allow_misaligned = {self.allow_misaligned!r} must be True or False")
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

    def __str__(self) -> str:
        width = max(len(f.name) for f in fields(self))
        return "\n".join(f"{f.name:>{width}}: {getattr(self, f.name)}" for f in fields(self))


PRESETS: dict[str, BuildConfig] = {
    "split": BuildConfig(method="split", anchors=2 * PLUG_ANCHORS),
    "plug": BuildConfig(method="plug", anchors=PLUG_ANCHORS),
    "split-fast": BuildConfig(method="split", anchors=2 * PLUG_ANCHORS, extractor="aliked-t16", max_size=480),
    "plug-fast": BuildConfig(method="plug", anchors=PLUG_ANCHORS, extractor="aliked-t16", max_size=480),
}
