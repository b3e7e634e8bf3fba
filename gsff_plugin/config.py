"""Settings of a map build and of the localizer: frozen dataclasses with named presets.

``BuildConfig`` composes the build stages' own settings (each beside its stage in ``gsff_plugin.build``) and is
saved with every map (``build.json``). Presets (``BuildConfig.preset(name, **overrides)``):
- ``split``: SplitGS-Loc as in the paper: tau 0.1, beta 1.4, 2 x 16384 anchors on parent centres, k 32.
- ``plug``: PlugGS-Loc: tau 0.1, 16384 anchors, k 32 (beta unused).
- ``split-fast`` / ``plug-fast``: the same method with a lighter feature extractor and a 480 px working size
  (feature registration is the slowest stage of a build: the paper's Table A1).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, fields
from typing import Any

from .build.aggregate import AggregateSettings
from .build.export import ExportSettings
from .build.refine_points import RefinePointsSettings
from .build.register import RegisterSettings
from .build.select import METHODS, SelectSettings
from .build.split import SplitSettings
from .errors import InvalidConfigError
from .features import BACKEND_HELP, BACKENDS, PRECISIONS
from .query.coarse import AUTO_MIN_POINTS, MATCHERS
from .query.refine import MAX_POINTS
from .settings import check_choice, check_integers, check_number, nested_class, replace_knobs

PLUG_ANCHORS = 16384
"""STDLoc's number of anchors, used by PlugGS-Loc; SplitGS-Loc uses twice as many (paper, impl. details)."""
RUN_RECORD = ("device", "package_version", "selector")
"""What ``build.json``'s config holds beside the settings: where the build ran, with which package, and the
baseline that chose the map Gaussians (``pipelines.build.build_map(selector=...)``; None: the method's own)."""
FLAT_NAMES = {
    "tau": "aggregate.tau", "backend": "aggregate.backend", "beta": "split.beta", "anchors": "select.anchors",
    "k": "select.k", "seed": "select.seed", "extractor": "register.extractor", "sample_at": "register.sample_at",
    "precision": "register.precision", "max_size": "register.max_size", "refine_points": "refine_points.enabled",
    **{f"refine_{name}": f"refine_points.{name}" for name in ("views", "radius", "min_score", "min_views",
                                                              "max_residual", "move_scale", "memory_mb",
                                                              "spill_mb")},
}
"""The flat names of the settings in the ``build.json`` of maps built before the stage settings (read by
``BuildConfig.from_dict``)."""


@dataclass(frozen=True)
class BuildConfig:
    """Settings of one map build: the method, each stage's settings, and the input checks' overrides.

    A knob is named ``stage.knob`` (``select.anchors``, ``refine_points.radius``): in ``preset`` and ``with_``
    overrides, ``gsff ... --set`` and ``to_dict``; its ``gsff build`` flag is ``--knob`` (the point refinement's
    ``--refine-points-knob``, its switch ``--refine-points``; ``cli.options``). Each field's
    ``metadata["help"]`` says what it sets.
    """

    method: str = field(default="split", metadata={"help": "split (SplitGS-Loc) or plug (PlugGS-Loc)",
                                                   "choices": METHODS})
    split: SplitSettings = field(default_factory=SplitSettings)
    aggregate: AggregateSettings = field(default_factory=AggregateSettings)
    select: SelectSettings = field(default_factory=SelectSettings)
    register: RegisterSettings = field(default_factory=RegisterSettings)
    refine_points: RefinePointsSettings = field(default_factory=RefinePointsSettings, metadata={
        "flag_prefix": "refine-points"})
    export: ExportSettings = field(default_factory=ExportSettings)
    allow_misaligned: bool = field(default=False, metadata={
        "help": "build even when the Gaussians look like another frame than the COLMAP model (recorded in "
                "build.json; by default that stops the build)"})
    allow_large_gaussians: bool = field(default=False, metadata={
        "help": "build even when many Gaussians are far larger than the whole scene (by default that stops the "
                "build before the rasterizer's passes)"})
    allow_mismatched_images: bool = field(default=False, metadata={
        "help": "write the map even when the point refinement (without it, registration's features) finds that the "
                "training images do not show the COLMAP model's scene (by default that stops the build before the map "
                "is written)"})

    def __post_init__(self) -> None:
        check_choice(self, "method", METHODS)
        for stage in fields(self):
            inner = nested_class(stage)
            if inner is not None and not isinstance(getattr(self, stage.name), inner):
                raise InvalidConfigError(f"{stage.name} = {getattr(self, stage.name)!r} must be a {inner.__name__}")
        for name in ("allow_misaligned", "allow_large_gaussians", "allow_mismatched_images"):
            if not isinstance(getattr(self, name), bool):
                raise InvalidConfigError(f"{name} = {getattr(self, name)!r} must be True or False")

    @staticmethod
    def preset(name: str, **overrides: Any) -> BuildConfig:
        """The named preset (``split``, ``plug``, ``split-fast``, ``plug-fast``) with some knobs replaced
        (``with_``): ``BuildConfig.preset("plug", select={"anchors": 60}, allow_misaligned=True)``."""
        return _preset(PRESETS, name, overrides)

    def with_(self, **overrides: Any) -> BuildConfig:
        """This config with some knobs replaced: ``method="plug"``, a stage's knobs as a dict
        (``select={"anchors": 60}``, the stage's others kept), a whole stage (``select=SelectSettings(...)``),
        or dotted names (``**{"select.anchors": 60}``, the names of ``--set``). InvalidConfigError for an
        unknown name."""
        return replace_knobs(self, overrides)

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-ready nested dict: ``{"method": ..., "split": {"beta": ...}, ...}``."""
        return asdict(self)

    @staticmethod
    def from_dict(values: dict[str, Any]) -> BuildConfig:
        """Inverse of ``to_dict``, also of a map's ``build.json`` config (``RUN_RECORD`` keys are skipped) and of
        the flat dict of maps built before the stage settings (``FLAT_NAMES``). Missing knobs take the defaults;
        unknown names are an error."""
        named = {FLAT_NAMES[key] if key in FLAT_NAMES and not isinstance(value, dict) else key: value
                 for key, value in values.items() if key not in RUN_RECORD}
        return BuildConfig().with_(**named)

    def __str__(self) -> str:
        named = _flatten(self.to_dict())
        width = max(len(name) for name, _ in named)
        return "\n".join(f"{name:>{width}}: {value}" for name, value in named)


def _flatten(values: dict[str, Any], prefix: str = "") -> list[tuple[str, Any]]:
    """``("stage.knob", value)`` of a nested dict."""
    found = []
    for key, value in values.items():
        found += _flatten(value, f"{prefix}{key}.") if isinstance(value, dict) else [(prefix + key, value)]
    return found


PRESETS: dict[str, BuildConfig] = {
    "split": BuildConfig(method="split"),
    "plug": BuildConfig(method="plug", select=SelectSettings(anchors=PLUG_ANCHORS)),
    "split-fast": BuildConfig(method="split", register=RegisterSettings(extractor="aliked-t16", max_size=480)),
    "plug-fast": BuildConfig(method="plug", select=SelectSettings(anchors=PLUG_ANCHORS),
                             register=RegisterSettings(extractor="aliked-t16", max_size=480)),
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
    matcher: str = field(default="auto", metadata={
        "help": f"exact (brute force), ivf (the map's inverted-file index, trained at load if it stores none) or auto "
                f"(ivf for maps of at least {AUTO_MIN_POINTS} points that store an index, else exact)",
        "choices": MATCHERS})
    nprobe: int = field(default=16, metadata={"help": "ivf: inverted lists searched per query keypoint"})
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
    feature_backend: str = field(default="torch", metadata={"help": BACKEND_HELP, "choices": BACKENDS})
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
        check_integers(self, {"num_keypoints": 1, "nprobe": 1, "min_trials": 1, "max_trials": 1, "refine_iterations": 0,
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
        check_choice(self, "feature_backend", BACKENDS)
        check_choice(self, "matcher", MATCHERS)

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
    """``presets[name]`` with the knobs of ``overrides`` replaced (``settings.replace_knobs``); InvalidConfigError
    for an unknown preset or knob."""
    if name not in presets:
        raise InvalidConfigError(f"preset {name!r} is unknown; use one of {', '.join(presets)}")
    return replace_knobs(presets[name], overrides)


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
