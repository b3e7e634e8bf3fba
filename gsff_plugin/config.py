"""Map-building settings: a frozen dataclass with named presets, saved with every map (``build.json``).

Presets (``BuildConfig.preset(name, **overrides)``):
- ``split``: SplitGS-Loc as in the paper: tau 0.1, beta 1.4, 2 x 16384 anchors on parent centres, k 32.
- ``plug``: PlugGS-Loc: tau 0.1, 16384 anchors, k 32 (beta unused).
- ``split-fast`` / ``plug-fast``: the same method with a lighter feature extractor and a 480 px working size
  (feature registration is the slowest stage of a build: the paper's Table A1).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, fields, replace
from typing import Any

from .errors import InvalidConfigError
from .features import DEFAULT_EXTRACTOR, PRECISIONS, available_extractors
from .features.base import MIN_IMAGE_SIZE
from .point_refinement import RefineSettings
from .raster.weights import BACKENDS
from .registration import SAMPLE_AT
from .splitting import check_beta

METHODS = ("split", "plug")
PLUG_ANCHORS = 16384
"""STDLoc's number of anchors, used by PlugGS-Loc; SplitGS-Loc uses twice as many (paper, impl. details)."""
MIN_MAX_SIZE = 2 * MIN_IMAGE_SIZE
"""Smallest working resolution (longest edge, px) a build accepts: the extractors describe images of at least
MIN_IMAGE_SIZE px a side (measured: 24 px works at 4:3, 16 px fails), which this keeps up to a 2:1 aspect;
``build.check_inputs`` checks each view's short side."""


def check_integers(config: Any, low: dict[str, int | None]) -> None:
    """Raise InvalidConfigError unless each named field of ``config`` is an int (not a bool, not 2.5) and, where
    ``low[name]`` is not None, at least that. The one integer check of every settings dataclass."""
    for name, minimum in low.items():
        value = getattr(config, name)
        if isinstance(value, bool) or not isinstance(value, int):
            raise InvalidConfigError(f"{type(config).__name__}.{name} = {value!r} must be an integer")
        if minimum is not None and value < minimum:
            raise InvalidConfigError(f"{type(config).__name__}.{name} = {value!r} must be an integer >= {minimum}")


def check_number(config: Any, name: str, low: float, high: float, what: str, above_low: bool = False) -> None:
    """Raise InvalidConfigError unless the field ``name`` of ``config`` is a finite number (not a bool) in
    [low, high], or in (low, high] with ``above_low``; ``what`` says the range in the message. The one number
    check of every settings dataclass, beside ``check_integers``."""
    value = getattr(config, name)
    if (isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value)
            or not low <= value <= high or (above_low and value == low)):
        raise InvalidConfigError(f"{name} = {value!r} must be {what}")


@dataclass(frozen=True)
class BuildConfig:
    """Settings of one map build. Each field's ``metadata["help"]`` says what it sets (and is the help of its
    ``gsff build`` flag, ``cli.options``). ``sample_at``: "centre" is the projection of the Gaussian's centre,
    the map point, which the localizer's dense refinement compares against; see ``registration`` and
    docs/RESULTS.md for the comparison with the paper's argmax pixel.
    """

    method: str = field(default="split", metadata={"help": "split (SplitGS-Loc) or plug (PlugGS-Loc)",
                                                   "choices": METHODS})
    tau: float = field(default=0.1, metadata={"help": "composition-weight threshold in (0, 1]"})
    beta: float = field(default=1.4, metadata={
        "help": "side offset of the split children in major-axis scales, in (0, sqrt 3)"})
    anchors: int = field(default=2 * PLUG_ANCHORS, metadata={
        "help": f"random anchors of the sampling, drawn among parents for split (plug presets: {PLUG_ANCHORS})"})
    k: int = field(default=32, metadata={"help": "Gaussians per anchor group"})
    seed: int = field(default=0, metadata={"help": "seed of the anchor draw"})
    max_size: int = field(default=640, metadata={"help": "longest image edge of the working resolution, px"})
    extractor: str = field(default=DEFAULT_EXTRACTOR, metadata={
        "help": "feature extractor (gsff_plugin.features)", "flag": "--features", "choices": available_extractors})
    backend: str = field(default="auto", metadata={
        "help": "rasterizer backend (auto picks by device)", "choices": BACKENDS})
    sample_at: str = field(default="auto", metadata={
        "help": "where each view's feature is sampled: the projected Gaussian centre, the paper's argmax pixel, "
                "or auto (centre with extractors whose maps get refined, such as DISK, else argmax)",
        "choices": ("auto", *SAMPLE_AT)})
    precision: str = field(default="auto", metadata={
        "help": "extractor arithmetic: float32, bfloat16, or auto (bfloat16 for DISK on a CPU with AMX: registration "
                "2.4x faster, the same accuracy on 55 snowmiku queries, docs/THROUGHPUT.md; else float32)",
        "choices": PRECISIONS})
    allow_misaligned: bool = field(default=False, metadata={
        "help": "build even when the Gaussians look like another frame than the COLMAP model (recorded in "
                "build.json; by default that stops the build)"})
    refine_points: bool | None = field(default=None, metadata={
        "help": "move each map point to where its descriptor is found in its training views (feature-metric "
                "triangulation, point_refinement; needs dense descriptors, DISK)", "bool": True,
        "default_text": "on with extractors that have dense descriptors, such as DISK"})
    refine_views: int = field(default=8, metadata={
        "help": "point refinement: views searched per point, those of its largest composition weights"})
    refine_radius: int = field(default=3, metadata={
        "help": "point refinement: search window half-size around the centre's projection, px"})
    refine_min_score: float = field(default=0.75, metadata={
        "help": "point refinement: smallest cosine of a found observation"})
    refine_min_views: int = field(default=3, metadata={
        "help": "point refinement: observations a point needs to be triangulated (fewer: it keeps its centre)"})
    refine_max_residual: float = field(default=1.0, metadata={
        "help": "point refinement: largest reprojection error of a kept observation, px"})
    refine_move_scale: float = field(default=3.0, metadata={
        "help": "point refinement: largest move, in units of the Gaussian's largest standard deviation"})
    refine_memory_mb: int = field(default=2048, metadata={
        "help": "point refinement: memory budget of the cached descriptor windows, MB (the windows beyond it go "
                "to temporary files, --refine-spill-mb)"})
    refine_spill_mb: int = field(default=16384, metadata={
        "help": "point refinement: most MB of descriptor windows written to temporary files (TMPDIR, deleted after "
                "the stage) instead of more passes of the extractor over the views; 0: never"})

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise InvalidConfigError(f"method = {self.method!r} is unknown; use one of {', '.join(METHODS)}")
        if not 0.0 < self.tau <= 1.0:
            raise InvalidConfigError(f"tau = {self.tau} is outside (0, 1]; the paper uses 0.1")
        check_beta(self.beta)
        check_integers(self, {"anchors": 1, "k": 1, "max_size": 1, "seed": None})
        if self.max_size < MIN_MAX_SIZE:
            raise InvalidConfigError(
                f"max_size = {self.max_size} px is too small to rasterize and describe the views; use at least "
                f"{MIN_MAX_SIZE} (the default is 640)"
            )
        if not isinstance(self.allow_misaligned, bool):
            raise InvalidConfigError(f"allow_misaligned = {self.allow_misaligned!r} must be True or False")
        check_integers(self, {"refine_views": 1, "refine_radius": 1, "refine_min_views": 2, "refine_memory_mb": 1,
                              "refine_spill_mb": 0})
        if self.refine_points is not None and not isinstance(self.refine_points, bool):
            raise InvalidConfigError(f"refine_points = {self.refine_points!r} must be True, False or None (auto)")
        for name in ("refine_min_score", "refine_max_residual", "refine_move_scale"):
            check_number(self, name, 0.0, math.inf, "a finite number > 0", above_low=True)
        if self.sample_at not in ("auto", *SAMPLE_AT):
            raise InvalidConfigError(
                f"sample_at = {self.sample_at!r} is unknown; use one of auto, {', '.join(SAMPLE_AT)}"
            )
        if self.precision not in PRECISIONS:
            raise InvalidConfigError(f"precision = {self.precision!r} is unknown; use one of {', '.join(PRECISIONS)}")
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

    def refines_points(self, has_dense_descriptors: bool) -> bool:
        """Whether the build runs the point refinement with an extractor that has (or has not) dense
        descriptors: ``refine_points``, or where it is None (auto) whether it has them."""
        return has_dense_descriptors if self.refine_points is None else self.refine_points

    def refine_settings(self) -> RefineSettings:
        """The point refinement's settings (the ``refine_*`` fields)."""
        return RefineSettings(
            views=self.refine_views, radius=self.refine_radius, min_score=self.refine_min_score,
            min_views=self.refine_min_views, max_residual=self.refine_max_residual,
            move_scale=self.refine_move_scale, memory_mb=self.refine_memory_mb,
            spill_mb=self.refine_spill_mb,
        )

    def __str__(self) -> str:
        width = max(len(f.name) for f in fields(self))
        return "\n".join(f"{f.name:>{width}}: {getattr(self, f.name)}" for f in fields(self))


PRESETS: dict[str, BuildConfig] = {
    "split": BuildConfig(method="split", anchors=2 * PLUG_ANCHORS),
    "plug": BuildConfig(method="plug", anchors=PLUG_ANCHORS),
    "split-fast": BuildConfig(method="split", anchors=2 * PLUG_ANCHORS, extractor="aliked-t16", max_size=480),
    "plug-fast": BuildConfig(method="plug", anchors=PLUG_ANCHORS, extractor="aliked-t16", max_size=480),
}
