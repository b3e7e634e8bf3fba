"""``make_scene``: a synthetic 3DGS scene with exact ground truth (Gaussians, training and query views, their
images, and points on the surfaces for a COLMAP model).

Each stage draws from its own generator seeded by (seed, stage), so the geometry and the Gaussians do not
change with the number of views and the training views do not change with the number of queries.

What is exact: the surfaces, the Gaussians, the poses, the intrinsics and the points3D. The images are what
3DGS rendering makes of the Gaussians: splats on a plane are composited in the order of their centres' depths,
so the nearer ones dominate and a rendered texture moves, with the view, by up to about one splat std
(0.75 spacing; about 3 px in the tiny preset, 2-3 px in indoor at 640 x 480) towards where the surface
approaches the camera. More Gaussians (``num_gaussians``) shrink it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch

from ..gaussians import Gaussians
from ..views import View
from .artefacts import add_artefacts
from .cameras import depth_map, evenly_spaced, intrinsics, query_poses, train_poses, visible
from .imaging import degrade, render_views
from .layouts import LAYOUTS, Layout, random_frame, texture_surfaces
from .presets import NO_ARTEFACTS, Preset, get_preset
from .splats import flat_gaussians, transform_gaussians, with_sh_degree
from .surfaces import Surface, SurfaceSamples, sample_points, total_area

_STAGES = ("layout", "textures", "splats", "artefacts", "train", "query", "points", "frame", "shuffle", "degrade")


def stage_generator(seed: int, stage: str) -> torch.Generator:
    """The CPU generator of one stage of ``make_scene`` (see the module docstring)."""
    return torch.Generator().manual_seed(int(seed) * 1_000_003 + _STAGES.index(stage))


@dataclass
class SyntheticScene:
    """A synthetic scene in its world frame (z-up only when the preset has ``random_frame=False``).

    ``gaussians``: the 3DGS (surface splats and artefacts, shuffled); ``labels (N,) int8``: each Gaussian's
    kind (index into ``artefacts.KINDS``); ``surfaces``: the analytic surfaces (ray casting, ``depth``);
    ``train_views``/``query_views``: Views named ``train/0000.png`` / ``query/0000.png`` whose ``image_path``
    is that name (relative to an images folder); ``query_kinds``: "between", "away" or "close" per query;
    ``train_images``/``query_images``: (3, H, W) float32 RGB in [0, 1] (None when not rendered; queries
    degraded); ``points_xyz (M,3) float64`` / ``points_rgb (M,3) uint8``: points on the surfaces seen by at
    least two training views (of at most 24 evenly
    spaced ones; the COLMAP points3D); ``spacing``: the surface splats' spacing in metres.
    """

    preset: Preset
    seed: int
    gaussians: Gaussians
    labels: torch.Tensor
    surfaces: list[Surface]
    train_views: list[View]
    query_views: list[View]
    query_kinds: list[str]
    train_images: list[torch.Tensor] | None
    query_images: list[torch.Tensor] | None
    points_xyz: np.ndarray
    points_rgb: np.ndarray
    spacing: float

    def depth(self, view: View, step: int = 1) -> torch.Tensor:
        """(H,W) float64 analytic depth (along the optical axis) of the first surface at each pixel centre
        (inf where none); at every ``step``-th pixel with ``step`` > 1 (see ``cameras.depth_map``)."""
        return depth_map(
            self.surfaces,
            torch.as_tensor(view.K, dtype=torch.float64),
            torch.as_tensor(view.cam_from_world, dtype=torch.float64),
            view.width,
            view.height,
            step,
        )


def _resolve(
    preset: str | Preset,
    num_train: int | None,
    num_query: int | None,
    size: tuple[int, int] | None,
    num_gaussians: int | None,
    artefacts: bool,
) -> Preset:
    base = get_preset(preset) if isinstance(preset, str) else preset
    resolved = base.with_overrides(num_train=num_train, num_query=num_query, size=size, num_gaussians=num_gaussians)
    if not artefacts:
        resolved = replace(resolved, artefacts=NO_ARTEFACTS)
    return resolved


def _build_gaussians(
    preset: Preset, seed: int, photos: Sequence[torch.Tensor]
) -> tuple[Layout, list[Surface], Gaussians, torch.Tensor, float]:
    """Layout, textured surfaces, Gaussians with labels (layout frame, unshuffled) and the splat spacing."""
    layout = LAYOUTS[preset.layout](
        stage_generator(seed, "layout"), preset.extent, preset.num_boxes, preset.num_spheres
    )
    spacing = math.sqrt(total_area(layout.surfaces) / preset.num_gaussians)
    surfaces = texture_surfaces(layout.surfaces, 0.75 * spacing, stage_generator(seed, "textures"), photos)
    splat_generator = stage_generator(seed, "splats")
    samples = SurfaceSamples.cat([s.grid_samples(spacing, splat_generator) for s in surfaces])
    surface_gaussians = flat_gaussians(samples, spacing, splat_generator)
    gaussians, labels = add_artefacts(
        surface_gaussians,
        surfaces,
        spacing,
        layout.free_low,
        layout.free_high,
        preset.artefacts,
        stage_generator(seed, "artefacts"),
    )
    return layout, surfaces, gaussians, labels, spacing


def _world_frame(preset: Preset, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    if not preset.random_frame:
        return torch.eye(3, dtype=torch.float64), torch.zeros(3, dtype=torch.float64)
    return random_frame(stage_generator(seed, "frame"), max(preset.extent))


def _finish(
    gaussians: Gaussians,
    labels: torch.Tensor,
    preset: Preset,
    seed: int,
    rotation: torch.Tensor,
    translation: torch.Tensor,
) -> tuple[Gaussians, torch.Tensor]:
    """Move to the world frame, shuffle (a trained 3DGS has no spatial order), set the SH degree."""
    gaussians = transform_gaussians(gaussians, rotation, translation)
    order = torch.randperm(len(gaussians), generator=stage_generator(seed, "shuffle"))
    return with_sh_degree(gaussians[order], preset.sh_degree), labels[order]


def surface_gaussians(
    num_gaussians: int, seed: int = 0, preset: str | Preset = "indoor", artefacts: bool = True
) -> Gaussians:
    """Only the Gaussians of ``make_scene(preset, seed, num_gaussians=num_gaussians)`` (same values), without
    cameras or images: a cheap surface-like scene of about ``num_gaussians`` splats (plus artefacts) for
    benchmarks."""
    resolved = _resolve(preset, None, None, None, num_gaussians, artefacts)
    _, _, gaussians, labels, _ = _build_gaussians(resolved, seed, ())
    return _finish(gaussians, labels, resolved, seed, *_world_frame(resolved, seed))[0]


def _views(prefix: str, poses: torch.Tensor, K: torch.Tensor, width: int, height: int) -> list[View]:
    return [
        View(
            name=f"{prefix}/{i:04d}.png",
            image_path=Path(f"{prefix}/{i:04d}.png"),
            K=K.numpy().copy(),
            cam_from_world=pose.numpy().copy(),
            width=width,
            height=height,
            source_size=(width, height),
        )
        for i, pose in enumerate(poses)
    ]


def make_scene(
    preset: str | Preset = "tiny",
    seed: int = 0,
    num_train: int | None = None,
    num_query: int | None = None,
    size: tuple[int, int] | None = None,
    *,
    num_gaussians: int | None = None,
    texture_images: Sequence[torch.Tensor] = (),
    artefacts: bool = True,
    render: bool = True,
    device: str | torch.device = "cpu",
) -> SyntheticScene:
    """A synthetic scene from a preset name ("indoor", "outdoor", "tiny") or a ``Preset``.

    ``num_train``/``num_query``/``size`` (width, height)/``num_gaussians`` override the preset;
    ``texture_images``: photos ``(3,H,W)`` float in [0, 1] (``adapters.images.load_texture_images``) used
    on posters and on every third surface; ``artefacts=False`` leaves only
    the clean surface splats; ``render=False`` skips the images (views and Gaussians only); ``device``: where
    the rasterizer runs. Deterministic for a given seed (on one device).
    """
    preset = _resolve(preset, num_train, num_query, size, num_gaussians, artefacts)
    layout, surfaces, gaussians, labels, spacing = _build_gaussians(preset, seed, tuple(texture_images))

    K = intrinsics(preset.width, preset.height, preset.hfov_deg)
    train = train_poses(layout, preset.num_train, stage_generator(seed, "train"))
    queries, kinds = query_poses(
        layout, surfaces, preset.num_query, train, K, preset.width, preset.height, stage_generator(seed, "query")
    )
    candidates = sample_points(surfaces, 2 * preset.num_points3d, stage_generator(seed, "points"))
    reference = train[evenly_spaced(len(train), 24)]
    seen = visible(surfaces, candidates.points, K, reference, preset.width, preset.height).sum(dim=0) >= 2
    points = candidates.points[seen][: preset.num_points3d]
    colours = candidates.colours[seen][: preset.num_points3d]

    rotation, translation = _world_frame(preset, seed)
    world_from_layout = torch.eye(4, dtype=torch.float64)
    world_from_layout[:3, :3], world_from_layout[:3, 3] = rotation, translation
    layout_from_world = torch.linalg.inv(world_from_layout)
    gaussians, labels = _finish(gaussians, labels, preset, seed, rotation, translation)
    train_views = _views("train", train @ layout_from_world, K, preset.width, preset.height)
    query_views = _views("query", queries @ layout_from_world, K, preset.width, preset.height)

    train_images = query_images = None
    if render:
        on_device = gaussians.to(device)
        train_images = render_views(on_device, train_views, preset.background, "rendering training views")
        rendered = render_views(on_device, query_views, preset.background, "rendering queries")
        generator = stage_generator(seed, "degrade")
        query_images = [
            degrade(image, generator, preset.query_noise, preset.query_blur, preset.query_exposure)
            for image in rendered
        ]
    return SyntheticScene(
        preset=preset,
        seed=seed,
        gaussians=gaussians,
        labels=labels,
        surfaces=[s.transformed(rotation, translation) for s in surfaces],
        train_views=train_views,
        query_views=query_views,
        query_kinds=kinds,
        train_images=train_images,
        query_images=query_images,
        points_xyz=(points @ rotation.T + translation).numpy(),
        points_rgb=(colours * 255).round().clamp(0, 255).to(torch.uint8).numpy(),
        spacing=spacing,
    )
