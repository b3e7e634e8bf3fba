"""The outcome of one query (``LocalizationResult``): what the per-image method returns, the confidence gate
judges and the batch writes (the pose to the hloc results, the rest as one JSON-lines record)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np


@dataclass
class LocalizationResult:
    """One query's outcome. ``cam_from_world`` (4x4 world-to-camera) is None when ``success`` is False, and
    ``reason`` then says why.

    Counts: ``num_keypoints`` detected, ``num_matches`` to the map (``num_many_to_one`` of them share a map point
    with another), ``num_inliers`` of the first pose; ``num_refined`` correspondences of the last refinement round
    kept and its ``num_refined_inliers``. ``inlier_ratio`` = first-pose inliers / matches; ``refine_rotation_deg``
    and ``refine_shift`` (camera-centre move per median inlier depth) compare the refined pose with the first one
    (0 without refinement); ``doubts`` lists the gate's failed tests (reason ``gate.LOW_CONFIDENCE``); the
    ``*_ms`` fields are wall-clock milliseconds of each stage; ``precision`` the extractor arithmetic that ran
    ("float32" or "bfloat16"), ``feature_backend`` what ran its network ("torch" or "onnxruntime").
    """

    name: str
    success: bool
    cam_from_world: np.ndarray | None
    num_keypoints: int = 0
    num_matches: int = 0
    num_many_to_one: int = 0
    num_inliers: int = 0
    num_refined: int = 0
    num_refined_inliers: int = 0
    inlier_ratio: float = 0.0
    refine_rotation_deg: float = 0.0
    refine_shift: float = 0.0
    reason: str = ""
    doubts: list[str] = dataclasses.field(default_factory=list)
    extract_ms: float = 0.0
    match_ms: float = 0.0
    pnp_ms: float = 0.0
    refine_ms: float = 0.0
    precision: str = ""
    feature_backend: str = ""

    def stats(self) -> dict:
        """The JSON-lines record: every field but the pose."""
        record = dataclasses.asdict(self)
        record.pop("cam_from_world")
        return record
