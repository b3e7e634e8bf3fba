"""Cameras of synthetic scenes: pinhole intrinsics, look-at poses, a training trajectory that covers the
layout, and query poses at novel places (between and away from the training views, close to surfaces).

Poses are world-to-camera (``p_cam = R p_world + t``) 4x4 float64 torch tensors, camera axes x right, y down,
z forward (OpenCV / COLMAP). ``K`` follows COLMAP's pixel convention: pixel (x, y) has its centre at
(x + 0.5, y + 0.5) and the principal point is the image centre (W/2, H/2). All in the layout's frame.
"""

from __future__ import annotations

import math

import torch

from ..errors import InvalidConfigError
from .layouts import Layout
from .surfaces import Surface, raycast

NEAR = 0.2
"""Near plane of the rasterizer (Inria 3DGS), metres."""


def intrinsics(width: int, height: int, hfov_deg: float) -> torch.Tensor:
    """(3,3) float64 PINHOLE K with square pixels, horizontal field of view ``hfov_deg``, centre (W/2, H/2)."""
    focal = width / 2 / math.tan(math.radians(hfov_deg) / 2)
    return torch.tensor([[focal, 0, width / 2], [0, focal, height / 2], [0, 0, 1]], dtype=torch.float64)


def look_at(eyes: torch.Tensor, targets: torch.Tensor, roll: torch.Tensor | None = None) -> torch.Tensor:
    """(N,4,4) world-to-camera poses at ``eyes (N,3)`` looking at ``targets (N,3)``, image up towards +z,
    turned by ``roll (N,)`` radians about the optical axis."""
    forward = targets - eyes
    forward = forward / forward.norm(dim=1, keepdim=True)
    up = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64).expand_as(forward)
    right = torch.linalg.cross(forward, up)
    # Looking straight up or down: any right vector orthogonal to forward.
    degenerate = right.norm(dim=1) < 1e-9
    x_axis = torch.tensor([[1.0, 0.0, 0.0]], dtype=torch.float64).expand_as(forward)
    right = torch.where(degenerate[:, None], torch.linalg.cross(forward, x_axis), right)
    right = right / right.norm(dim=1, keepdim=True)
    down = torch.linalg.cross(forward, right)
    if roll is not None:
        c, s = torch.cos(roll)[:, None], torch.sin(roll)[:, None]
        right, down = c * right + s * down, -s * right + c * down
    rotation = torch.stack([right, down, forward], dim=1)
    poses = torch.eye(4, dtype=torch.float64).repeat(len(eyes), 1, 1)
    poses[:, :3, :3] = rotation
    poses[:, :3, 3] = -(rotation @ eyes[:, :, None])[:, :, 0]
    return poses


def centres(poses: torch.Tensor) -> torch.Tensor:
    """(N,3) camera centres of world-to-camera poses (N,4,4)."""
    return -(poses[:, :3, :3].transpose(1, 2) @ poses[:, :3, 3:])[:, :, 0]


def pixel_rays(
    K: torch.Tensor, pose: torch.Tensor, width: int, height: int, step: int = 1
) -> tuple[torch.Tensor, torch.Tensor]:
    """World rays through the centres of every ``step``-th pixel (row-major): ``origins (P,3)`` and
    ``directions (P,3)`` scaled to camera depth 1, so a ray parameter is the depth along the optical axis."""
    ys = torch.arange(step // 2, height, step, dtype=torch.float64) + 0.5
    xs = torch.arange(step // 2, width, step, dtype=torch.float64) + 0.5
    y, x = torch.meshgrid(ys, xs, indexing="ij")
    pixels = torch.stack([x.reshape(-1), y.reshape(-1), torch.ones(x.numel(), dtype=torch.float64)], 1)
    cam = pixels @ torch.linalg.inv(K).T
    rotation = pose[:3, :3]
    directions = cam @ rotation  # R^T applied to each row
    origins = centres(pose[None])[0].expand_as(directions)
    return origins, directions


def depth_map(
    surfaces: list[Surface], K: torch.Tensor, pose: torch.Tensor, width: int, height: int, step: int = 1
) -> torch.Tensor:
    """Depth along the optical axis of the first surface at every ``step``-th pixel centre (inf: none), float64
    (H,W) for step 1 (pixels ``step // 2 + k step`` otherwise)."""
    origins, directions = pixel_rays(K, pose, width, height, step)
    rows, cols = len(range(step // 2, height, step)), len(range(step // 2, width, step))
    return raycast(surfaces, origins, directions)[0].reshape(rows, cols)


def visible(
    surfaces: list[Surface],
    points: torch.Tensor,
    K: torch.Tensor,
    poses: torch.Tensor,
    width: int,
    height: int,
    budget: int = 1 << 21,
) -> torch.Tensor:
    """(V,P) bool: which ``points (P,3)`` (on the surfaces) each view of ``poses (V,4,4)`` sees: inside its
    image, beyond the near plane and hidden by no surface. Works on chunks of views of about ``budget`` pairs."""
    out = torch.zeros(len(poses), len(points), dtype=torch.bool)
    step = max(1, budget // max(1, len(points)))
    for start in range(0, len(poses), step):
        chunk = poses[start : start + step]
        cam = points[None] @ chunk[:, :3, :3].transpose(1, 2) + chunk[:, None, :3, 3]
        z = cam[..., 2]
        uv = cam[..., :2] / z.clamp_min(1e-9)[..., None] * K[[0, 1], [0, 1]] + K[[0, 1], [2, 2]]
        inside = (z > NEAR) & (uv[..., 0] >= 0) & (uv[..., 0] < width) & (uv[..., 1] >= 0) & (uv[..., 1] < height)
        view_ids, point_ids = torch.nonzero(inside, as_tuple=True)
        if len(view_ids) == 0:
            continue
        eyes = centres(chunk)[view_ids]
        t, _ = raycast(surfaces, eyes, points[point_ids] - eyes)
        out[start + view_ids, point_ids] = t > 1 - 1e-6
    return out


def is_free(layout: Layout, eyes: torch.Tensor, margin: float) -> torch.Tensor:
    """(N,) bool: eyes inside the layout's camera box and at least ``margin`` outside every obstacle."""
    inside = ((eyes >= layout.eye_low) & (eyes <= layout.eye_high)).all(dim=1)
    if len(layout.obstacles) == 0:
        return inside
    obstacles = layout.obstacles
    horizontal = (eyes[:, None, :2] - obstacles[None, :, :2]).norm(dim=2)
    blocked = (horizontal < obstacles[None, :, 2] + margin) & (eyes[:, None, 2] < obstacles[None, :, 3] + margin)
    return inside & ~blocked.any(dim=1)


def push_out_of_obstacles(layout: Layout, eyes: torch.Tensor, margin: float) -> torch.Tensor:
    """``eyes (N,3)`` moved horizontally, straight away from the centre of each obstacle they are within
    ``margin`` of (below its top), to ``margin`` outside it."""
    for x, y, radius, top in layout.obstacles.tolist():
        offset = eyes[:, :2] - torch.tensor([x, y], dtype=torch.float64)
        distance = offset.norm(dim=1, keepdim=True).clamp_min(1e-9)
        inside = (distance[:, 0] < radius + margin) & (eyes[:, 2] < top + margin)
        moved = torch.tensor([x, y], dtype=torch.float64) + offset / distance * (radius + margin)
        eyes = torch.cat([torch.where(inside[:, None], moved, eyes[:, :2]), eyes[:, 2:]], dim=1)
    return eyes


def _rand(generator: torch.Generator, n: int, low: float, high: float) -> torch.Tensor:
    return low + (high - low) * torch.rand(n, generator=generator, dtype=torch.float64)


def _direction(yaw: torch.Tensor, pitch: torch.Tensor) -> torch.Tensor:
    return torch.stack([torch.cos(pitch) * torch.cos(yaw), torch.cos(pitch) * torch.sin(yaw), torch.sin(pitch)], 1)


def _room_train(layout: Layout, n: int, generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """An ellipse around the room's centre, looking across the room (past the centre) at the far walls and
    the objects along them, with a swinging yaw and pitch."""
    phase = _rand(generator, 4, 0, 2 * math.pi)
    theta = phase[0] + 2 * math.pi * torch.arange(n, dtype=torch.float64) / n
    height = float(layout.eye_high[2] + 0.25)
    radii = layout.path_radii * _rand(generator, n, 0.9, 1.05)[:, None]
    eyes = layout.path_centre + torch.stack(
        [
            radii[:, 0] * torch.cos(theta),
            radii[:, 1] * torch.sin(theta),
            0.12 * height * torch.sin(2 * theta + phase[1]) + _rand(generator, n, -0.05, 0.05),
        ],
        1,
    )
    swing = min(0.5, math.pi / n)
    yaw = theta + math.pi + swing * torch.sin(3 * theta + phase[2]) + _rand(generator, n, -0.1, 0.1)
    pitch = -0.12 + 0.25 * torch.sin(2 * theta + phase[3]) + _rand(generator, n, -0.08, 0.08)
    return eyes, eyes + _direction(yaw, pitch)


def _facade_train(layout: Layout, n: int, generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """Passes along the façade at two or three distances, looking at it (and now and then at a side wall)."""
    passes = 2 if n < 40 else 3
    index = torch.arange(n)
    pass_id = index * passes // n
    first = torch.searchsorted(pass_id, pass_id, right=False)
    count = torch.bincount(pass_id, minlength=passes)[pass_id]
    s = (index - first).double() / (count - 1).clamp_min(1).double()
    s = torch.where(pass_id % 2 == 0, s, 1 - s)
    rx, ry = float(layout.path_radii[0]), float(layout.path_radii[1])
    y_pass = float(layout.path_centre[1]) + ry * (
        torch.linspace(-1, 1, passes, dtype=torch.float64) if passes > 1 else torch.zeros(1, dtype=torch.float64)
    )
    eyes = torch.stack(
        [
            -rx + 2 * rx * s + _rand(generator, n, -0.3, 0.3),
            y_pass[pass_id] + _rand(generator, n, -0.5, 0.5),
            float(layout.path_centre[2]) + _rand(generator, n, -0.15, 0.15),
        ],
        1,
    )
    half = float(layout.eye_high[0])
    targets = torch.stack(
        [
            eyes[:, 0] + _rand(generator, n, -0.25, 0.25) * half,
            torch.zeros(n, dtype=torch.float64),
            _rand(generator, n, 2.0, 7.0),
        ],
        1,
    )
    side = torch.rand(n, generator=generator) < 0.12
    side_x = torch.where(eyes[:, 0] < 0, -half - 2.0, half + 2.0)
    side_targets = torch.stack(
        [side_x, _rand(generator, n, eyes[:, 1].min().item() * 0.5, -2.0), _rand(generator, n, 2.0, 6.0)], 1
    )
    return eyes, torch.where(side[:, None], side_targets, targets)


def train_poses(layout: Layout, n: int, generator: torch.Generator) -> torch.Tensor:
    """(n,4,4) training poses covering the layout (outside obstacles, inside its camera box)."""
    eyes, targets = (_room_train if layout.kind == "room" else _facade_train)(layout, n, generator)
    eyes = push_out_of_obstacles(layout, torch.maximum(torch.minimum(eyes, layout.eye_high), layout.eye_low), 0.15)
    return look_at(eyes, targets, _rand(generator, n, -0.05, 0.05))


QUERY_KINDS = ("between", "away", "close")
"""Query kinds, in the order ``query_poses`` cycles through them."""


def _propose_query(
    layout: Layout, surfaces: list[Surface], kind: str, train_eyes: torch.Tensor, generator: torch.Generator
) -> tuple[torch.Tensor, torch.Tensor]:
    """One candidate (eye (3,), target (3,)) of the given kind."""
    room = layout.kind == "room"
    if kind == "close":
        target_surface = surfaces[
            layout.close_targets[int(torch.randint(len(layout.close_targets), (1,), generator=generator))]
        ]
        sample = target_surface.random_samples(1, generator)
        distance = float(_rand(generator, 1, 0.6, 0.9) if room else _rand(generator, 1, 2.5, 5.0))
        tilt = torch.randn(3, generator=generator, dtype=torch.float64) * 0.3
        offset = sample.normals[0] + tilt - (tilt @ sample.normals[0]) * sample.normals[0]
        eye = sample.points[0] + distance * offset / offset.norm()
        return eye, sample.points[0]
    if kind == "between":
        i, j = torch.randint(len(train_eyes), (2,), generator=generator).tolist()
        if room:
            j = (i + 1) % len(train_eyes)
        w = float(_rand(generator, 1, 0.3, 0.7))
        eye = w * train_eyes[i] + (1 - w) * train_eyes[j]
        eye = eye + torch.randn(3, generator=generator, dtype=torch.float64) * (0.1 if room else 1.0)
    else:  # away: other distances and heights than the trajectory
        centre, radii = layout.path_centre, layout.path_radii
        angle = float(_rand(generator, 1, 0, 2 * math.pi))
        if room:
            r = float(_rand(generator, 1, 0.2, 1.6))
            eye = centre + torch.tensor(
                [r * radii[0] * math.cos(angle), r * radii[1] * math.sin(angle), 0.0], dtype=torch.float64
            )
            eye[2] = float(_rand(generator, 1, float(layout.eye_low[2]) + 0.1, float(layout.eye_high[2])))
        else:
            eye = torch.stack(
                [
                    _rand(generator, 1, -1, 1)[0] * radii[0],
                    _rand(generator, 1, float(layout.eye_low[1]) * 0.9, float(layout.eye_high[1]))[0],
                    _rand(generator, 1, 1.0, 3.5)[0],
                ]
            )
    if room:
        inward = layout.path_centre[:2] - eye[:2]
        yaw = math.atan2(float(inward[1]), float(inward[0])) + float(_rand(generator, 1, -1.2, 1.2))
        pitch = float(_rand(generator, 1, -0.6, 0.15))
        direction = _direction(torch.tensor([yaw], dtype=torch.float64), torch.tensor([pitch], dtype=torch.float64))
        return eye, eye + direction[0]
    target = torch.stack(
        [eye[0] + _rand(generator, 1, -8, 8)[0], torch.zeros((), dtype=torch.float64), _rand(generator, 1, 1.5, 7.0)[0]]
    )
    return eye, target


def evenly_spaced(count: int, at_most: int) -> torch.Tensor:
    """Indices of at most ``at_most`` of ``count`` items, evenly spaced (all of them when count <= at_most)."""
    if count <= at_most:
        return torch.arange(count)
    return torch.linspace(0, count - 1, at_most).round().long()


def _coverage(
    surfaces: list[Surface],
    K: torch.Tensor,
    pose: torch.Tensor,
    width: int,
    height: int,
    train: torch.Tensor,
    step: int,
) -> float:
    """Fraction of a grid of the view's pixels whose surface point is seen by at least two of ``train``."""
    origins, directions = pixel_rays(K, pose, width, height, step)
    t, _ = raycast(surfaces, origins, directions)
    points = origins + t.clamp_max(1e9)[:, None] * directions
    hit = torch.isfinite(t) & (t > NEAR)
    if not bool(hit.any()):
        return 0.0
    seen = visible(surfaces, points[hit], K, train, width, height).sum(dim=0)
    return float((seen >= 2).sum()) / len(t)


def query_poses(
    layout: Layout,
    surfaces: list[Surface],
    n: int,
    train: torch.Tensor,
    K: torch.Tensor,
    width: int,
    height: int,
    generator: torch.Generator,
    min_coverage: float = 0.6,
    attempts: int = 60,
) -> tuple[torch.Tensor, list[str]]:
    """(n,4,4) query poses and their kinds (cycling ``QUERY_KINDS``): free of obstacles, at least 5 cm
    (façade: 50 cm) from every training camera, with at least ``min_coverage`` of the view on surfaces seen
    by two training views (of at most 32 evenly spaced ones; the best of ``attempts`` candidates
    otherwise). Rolled up to 10 degrees."""
    train_eyes = centres(train)
    reference = train[evenly_spaced(len(train), 32)]
    min_distance = 0.05 if layout.kind == "room" else 0.5
    step = max(1, min(width, height) // 12)
    poses, kinds = [], []
    for q in range(n):
        kind = QUERY_KINDS[q % len(QUERY_KINDS)]
        best, best_score = None, -1.0
        for _ in range(attempts):
            eye, target = _propose_query(layout, surfaces, kind, train_eyes, generator)
            margin = 0.05 if kind == "close" else 0.15
            if not bool(is_free(layout, eye[None], margin)[0]):
                continue
            if float((train_eyes - eye).norm(dim=1).min()) < min_distance:
                continue
            roll = _rand(generator, 1, -0.17, 0.17)
            pose = look_at(eye[None], target[None], roll)[0]
            score = _coverage(surfaces, K, pose, width, height, reference, step)
            if score > best_score:
                best, best_score = pose, score
            if score >= min_coverage:
                break
        if best is None:
            raise InvalidConfigError(
                f"no free camera position found for a {kind!r} query in {attempts} tries; "
                "the layout is too cramped for its camera margins"
            )
        poses.append(best)
        kinds.append(kind)
    return torch.stack(poses), kinds
