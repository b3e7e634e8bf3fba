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

from .build.refine_points import RefineSettings
from .build.register import SAMPLE_AT
from .build.split import check_beta
from .errors import InvalidConfigError
from .features import DEFAULT_EXTRACTOR, PRECISIONS, available_extractors
from .features.base import MIN_IMAGE_SIZE
from .query.refine import MAX_POINTS
from .raster.weights import BACKENDS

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
        return _preset(PRESETS, name, overrides)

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


@dataclass(frozen=True)
class LocalizerConfig:
    """Query-side settings: STDLoc's for matching and the first pose (see REFERENCE.md), then the refinement,
    then the confidence gate.

    ``ransac_max_error`` and ``refine_max_error`` are in px at a 640 px longest edge (scaled with the working
    resolution). ``refine_iterations`` rounds of dense refinement (0: none), each searching a window of radius
    ``refine_radius`` px around the projections and keeping points whose best cosine is > ``refine_min_score``.
    A pose the gate (``query.gate``) does not pass is a failure with reason ``low_confidence`` (thresholds chosen
    with ``benchmarks/confidence_gate.py``, docs/RESULTS.md); the refinement's thresholds apply only when it ran.
    Each field's ``metadata["help"]`` is the help of its ``gsff localize`` flag (``cli.options``).
    """

    num_keypoints: int = field(default=2048, metadata={"help": "query keypoints"})
    match_threshold: float = field(default=0.0, metadata={"help": "minimum cosine of a match, in [-1, 1]"})
    mutual: bool = field(default=False, metadata={"help": "keep mutual nearest neighbours only"})
    ransac_max_error: float = field(default=12.0, metadata={"help": "RANSAC threshold in px at a 640 px longest edge"})
    min_trials: int = field(default=1000, metadata={"help": "least RANSAC trials"})
    max_trials: int = field(default=100000, metadata={"help": "most RANSAC trials"})
    confidence: float = field(default=0.99999, metadata={"help": "RANSAC confidence, in (0, 1)"})
    seed: int = field(default=0, metadata={"help": "RANSAC seed"})
    refine_iterations: int = field(default=2, metadata={
        "help": "rounds of dense refinement after the first pose (0: none; needs an extractor with dense "
                "descriptors, DISK)"})
    refine_radius: int = field(default=2, metadata={"help": "refinement window radius, px"})
    refine_min_score: float = field(default=0.75, metadata={"help": "least cosine of a refined point"})
    refine_max_error: float = field(default=2.0, metadata={
        "help": "refinement RANSAC threshold in px at a 640 px longest edge"})
    refine_max_points: int = field(default=MAX_POINTS, metadata={
        "help": "most map points in view a refinement round looks for, spread over the image"})
    precision: str = field(default="auto", metadata={
        "help": "extractor arithmetic: float32, bfloat16, or auto (bfloat16 for DISK on a CPU with AMX, else "
                "float32; speed and accuracy of each: docs/THROUGHPUT.md)",
        "choices": PRECISIONS})
    confidence_gate: bool = field(default=True, metadata={
        "help": "judge every pose by the thresholds below (--no-confidence-gate: every pose PnP finds is returned)"})
    min_inliers: int = field(default=70, metadata={"help": "gate: fewest RANSAC inliers of the first pose"})
    min_inlier_ratio: float = field(default=0.04, metadata={"help": "gate: fewest inliers of the first pose per match"})
    min_refined_inliers: int = field(default=0, metadata={
        "help": "gate: fewest inliers of the refined pose (a refinement that gave no pose counts 0)"})
    max_refine_rotation_deg: float = field(default=5.0, metadata={
        "help": "gate: largest rotation (deg) from the first pose to the refined one"})
    max_refine_shift: float = field(default=0.1, metadata={
        "help": "gate: largest camera-centre move from the first pose to the refined one, per median inlier depth"})

    def __post_init__(self) -> None:
        check_integers(self, {"num_keypoints": 1, "min_trials": 1, "max_trials": 1, "refine_iterations": 0,
                              "refine_radius": 1, "refine_max_points": 1, "seed": None, "min_inliers": 0,
                              "min_refined_inliers": 0})
        if self.max_trials < self.min_trials:
            raise InvalidConfigError(f"max_trials = {self.max_trials} is below min_trials = {self.min_trials}")
        for name in ("match_threshold", "refine_min_score"):
            check_number(self, name, -1.0, 1.0, "a cosine in [-1, 1]")
        for name in ("ransac_max_error", "refine_max_error", "max_refine_rotation_deg", "max_refine_shift"):
            check_number(self, name, 0.0, math.inf, "a finite number > 0", above_low=True)
        check_number(self, "min_inlier_ratio", 0.0, 1.0, "a share in [0, 1]")
        if not 0 < self.confidence < 1:
            raise InvalidConfigError(f"confidence = {self.confidence!r} must be in (0, 1)")

    @staticmethod
    def preset(name: str, **overrides: Any) -> LocalizerConfig:
        """The named preset (``default``, ``sparse``, ``fast``) with some fields replaced."""
        return _preset(LOCALIZER_PRESETS, name, overrides)


LOCALIZER_PRESETS: dict[str, LocalizerConfig] = {
    "default": LocalizerConfig(),
    "sparse": LocalizerConfig(refine_iterations=0),
    "fast": LocalizerConfig(match_threshold=0.5, min_trials=100, max_trials=1000, refine_iterations=0),
}
"""``default``: STDLoc's accurate setting, then 2 rounds of dense refinement; ``sparse``: the same without
refinement (STDLoc's sparse stage alone); ``fast``: threshold 0.5, 100..1000 RANSAC trials, no refinement."""


def _preset(presets: dict[str, Any], name: str, overrides: dict[str, Any]) -> Any:
    """``presets[name]`` with the fields of ``overrides`` replaced; InvalidConfigError for an unknown name."""
    if name not in presets:
        raise InvalidConfigError(f"preset {name!r} is unknown; use one of {', '.join(presets)}")
    return replace(presets[name], **overrides)


@dataclass(frozen=True)
class RunSettings:
    """How and where a command runs, beside what it computes (``BuildConfig``, ``LocalizerConfig``): the device,
    Ray (``workers`` for a local Ray with that many workers, or ``ray_address`` for a running cluster; neither: one
    process) and whether an earlier output of the command may be replaced. Each field's ``metadata["help"]`` is
    the help of its flag (``cli.common``); a command says after it what its own earlier output is.
    """

    device: str = field(default="auto", metadata={"help": "auto | cpu | cuda (default auto)"})
    workers: int | None = field(default=None, metadata={
        "help": "run on a local Ray with N worker processes (needs gsff-plugin[distributed])", "metavar": "N"})
    ray_address: str | None = field(default=None, metadata={
        "help": "run on the Ray cluster at ADDRESS (e.g. auto, or ray://head:10001); every worker needs this package "
                "and the inputs on a path it can read", "metavar": "ADDRESS"})
    overwrite: bool = field(default=False, metadata={
        "help": "replace an earlier output of this command (one it recognises as its own), never an input"})

    def __post_init__(self) -> None:
        if not isinstance(self.device, str) or not self.device:
            raise InvalidConfigError(f"device = {self.device!r} must be auto, cpu or cuda (or cuda:N)")
        if self.workers is not None:
            check_integers(self, {"workers": 1})
        if self.ray_address is not None and (not isinstance(self.ray_address, str) or not self.ray_address):
            raise InvalidConfigError(f"ray_address = {self.ray_address!r} must be an address such as auto")
        if self.workers is not None and self.ray_address is not None:
            raise InvalidConfigError(f"workers = {self.workers} and ray_address = {self.ray_address!r}: give one of "
                                     "them (a local Ray, or a running cluster)")
        if not isinstance(self.overwrite, bool):
            raise InvalidConfigError(f"overwrite = {self.overwrite!r} must be True or False")
