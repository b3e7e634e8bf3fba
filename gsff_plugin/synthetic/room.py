"""A box-shaped room covered by flat Gaussians, and cameras looking into it: the rasterizer's speed and memory
scene (no textures, no ground truth beyond the geometry; ``make_scene`` makes the localization scenes).

World frame: y down, the room spans ``ROOM`` (metres), the cameras stand near its open front at z = 0.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from ..gaussians import Gaussians, matrix_to_quaternion

ROOM = (-4.0, -2.5, 1.0, 4.0, 2.5, 12.0)
"""x0, y0, z0, x1, y1, z1."""


def surface_scene(num: int, seed: int = 0) -> Gaussians:
    """``num`` Gaussians on the inside surfaces of ROOM (back wall, floor, ceiling, side walls) and on 6 blocks,
    oriented along them with log-normal sizes (about 3 layers of overlap), plus 5% floaters; SH degree 0."""
    rng = np.random.default_rng(seed)
    x0, y0, z0, x1, y1, z1 = ROOM
    # Planes as (origin, axis u, axis v): back wall, floor, ceiling, left, right, then block faces.
    planes = [
        ((x0, y0, z1), (x1 - x0, 0, 0), (0, y1 - y0, 0)),
        ((x0, y1, z0), (x1 - x0, 0, 0), (0, 0, z1 - z0)),
        ((x0, y0, z0), (x1 - x0, 0, 0), (0, 0, z1 - z0)),
        ((x0, y0, z0), (0, y1 - y0, 0), (0, 0, z1 - z0)),
        ((x1, y0, z0), (0, y1 - y0, 0), (0, 0, z1 - z0)),
    ]
    for _ in range(6):
        cx, cz, size = rng.uniform(x0 + 1, x1 - 1), rng.uniform(z0 + 3, z1 - 2), rng.uniform(0.5, 1.2)
        top = y1 - 2 * size
        planes += [((cx - size, top, cz - size), (2 * size, 0, 0), (0, 2 * size, 0)),
                   ((cx - size, top, cz - size), (0, 0, 2 * size), (0, 2 * size, 0)),
                   ((cx + size, top, cz - size), (0, 0, 2 * size), (0, 2 * size, 0)),
                   ((cx - size, top, cz - size), (2 * size, 0, 0), (0, 0, 2 * size))]
    origins, us, vs = (np.array(p, dtype=np.float64) for p in zip(*planes, strict=True))
    areas = np.linalg.norm(np.cross(us, vs), axis=1)
    num_floaters = num // 20
    num_surface = num - num_floaters
    plane = rng.choice(len(planes), size=num_surface, p=areas / areas.sum())
    a, b = rng.uniform(size=(2, num_surface, 1))
    means = origins[plane] + a * us[plane] + b * vs[plane]
    # About 3 layers: pi s^2 N = 3 area.
    base = math.sqrt(3 * areas.sum() / (math.pi * num_surface))
    tangent = np.exp(rng.normal(math.log(base), 0.5, size=(num_surface, 2)))
    log_scales = np.log(np.c_[tangent, 0.02 * tangent.min(1, keepdims=True)])
    e1 = us[plane] / np.linalg.norm(us[plane], axis=1, keepdims=True)
    normal = np.cross(us[plane], vs[plane])
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    axes = np.stack([e1, np.cross(normal, e1), normal], axis=2)  # columns
    quats = matrix_to_quaternion(torch.from_numpy(axes)).numpy()
    means += rng.normal(0, 0.2 * base, size=(num_surface, 1)) * normal
    floater_means = rng.uniform([x0, y0, z0], [x1, y1, z1], size=(num_floaters, 3))
    floater_scales = rng.normal(math.log(base), 0.7, size=(num_floaters, 3))
    return Gaussians(
        means=torch.tensor(np.r_[means, floater_means], dtype=torch.float32),
        quats=torch.tensor(np.r_[quats, rng.normal(size=(num_floaters, 4))], dtype=torch.float32),
        log_scales=torch.tensor(np.r_[log_scales, floater_scales], dtype=torch.float32),
        opacity_logits=torch.tensor(np.r_[rng.normal(2.0, 1.5, num_surface), rng.normal(-2.0, 1.0, num_floaters)],
                                    dtype=torch.float32),
        sh=torch.tensor(rng.normal(0, 1, size=(num, 1, 3)), dtype=torch.float32),
    )


def room_view(index: int, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """``(K (3,3), cam_from_world (4,4))`` float64 of the ``index``-th camera: focal 0.9 x width, principal point
    at the image centre, near the room's front with small turns."""
    K = np.array([[0.9 * width, 0, width / 2], [0, 0.9 * width, height / 2], [0, 0, 1]])
    yaw, pitch = 0.15 * math.sin(index), 0.08 * math.cos(1.7 * index)
    cy, sy, cp, sp = math.cos(yaw), math.sin(yaw), math.cos(pitch), math.sin(pitch)
    R = np.array([[cy, 0, -sy], [0, 1, 0], [sy, 0, cy]]) @ np.array([[1, 0, 0], [0, cp, sp], [0, -sp, cp]])
    centre = np.array([0.3 * math.cos(index), -0.2, 0.0])
    pose = np.eye(4)
    pose[:3, :3], pose[:3, 3] = R, -R @ centre
    return K, pose
