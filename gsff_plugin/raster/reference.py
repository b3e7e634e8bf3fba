"""Slow, obviously-correct float64 reference of the Inria 3DGS rasterizer: the oracle of the raster tests and of
``benchmarks/raster.py``.

Written from the Inria semantics, not from the rest of ``gsff_plugin.raster`` (it imports none of it): one Gaussian
at a time with explicit 3x3 / 2x2 matrices for the projection, then a sequential front-to-back loop over the
depth-sorted Gaussians in which every pixel of the image is updated at once (per pixel this is exactly the plain
per-pixel loop). Equal weights are exactly equal here (the 0.99 clamp gives the same float64 value), and
``np.argmax`` on the flat row-major image returns the smallest pixel index among them.
"""

from __future__ import annotations

import math

import numpy as np


def quaternion_matrix(q: np.ndarray) -> np.ndarray:
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def oracle_project(gaussians, K, cam_from_world, width, height):
    """Per Gaussian: dict of arrays means2d (COLMAP px), depth, conic [a, b, c], radius, rect, valid."""
    means = gaussians.means.double().numpy()
    quats = gaussians.quats.double().numpy()
    scales = np.exp(gaussians.log_scales.double().numpy())
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    R, t = cam_from_world[:3, :3], cam_from_world[:3, 3]
    grid = ((width + 15) // 16, (height + 15) // 16)
    n = len(means)
    out = {
        "means2d": np.zeros((n, 2)), "depth": np.zeros(n), "conic": np.zeros((n, 3)),
        "radius": np.zeros(n, dtype=np.int64), "rect": np.zeros((n, 4), dtype=np.int64),
        "valid": np.zeros(n, dtype=bool),
    }
    for i in range(n):
        x, y, z = R @ means[i] + t
        if not z > 0.2:
            continue
        u, v = fx * x / z + cx, fy * y / z + cy
        xc = min(max(x / z, -1.3 * cx / fx), 1.3 * (width - cx) / fx) * z
        yc = min(max(y / z, -1.3 * cy / fy), 1.3 * (height - cy) / fy) * z
        J = np.array([[fx / z, 0.0, -fx * xc / z**2], [0.0, fy / z, -fy * yc / z**2]])
        rot = quaternion_matrix(quats[i])
        sigma = rot @ np.diag(scales[i] ** 2) @ rot.T
        cov = J @ R @ sigma @ R.T @ J.T + 0.3 * np.eye(2)
        det = cov[0, 0] * cov[1, 1] - cov[0, 1] ** 2
        if det == 0 or not np.isfinite(det):
            continue
        inverse = np.array([[cov[1, 1], -cov[0, 1]], [-cov[0, 1], cov[0, 0]]]) / det
        mid = 0.5 * (cov[0, 0] + cov[1, 1])
        radius = math.ceil(3.0 * math.sqrt(mid + math.sqrt(max(0.1, mid * mid - det))))
        # Inria's getRect, in its pixel coordinates (centres at integers); int() truncates like a C cast.
        px, py = u - 0.5, v - 0.5
        x0 = min(grid[0], max(0, int((px - radius) / 16)))
        y0 = min(grid[1], max(0, int((py - radius) / 16)))
        x1 = min(grid[0], max(0, int((px + radius + 15) / 16)))
        y1 = min(grid[1], max(0, int((py + radius + 15) / 16)))
        if (x1 - x0) * (y1 - y0) == 0:
            continue
        out["means2d"][i] = (u, v)
        out["depth"][i] = z
        out["conic"][i] = (inverse[0, 0], inverse[0, 1], inverse[1, 1])
        out["radius"][i] = radius
        out["rect"][i] = (x0, y0, x1, y1)
        out["valid"][i] = True
    return out


def oracle_rasterize(gaussians, K, cam_from_world, width, height, tau=0.1, background=(0.0, 0.0, 0.0)):
    """Dict: ``hits`` {gaussian id: (max weight >= tau, pixel)}, ``rgb (3,H,W)``, ``alpha (H,W)`` (float64),
    ``stopped (H,W)``: pixels that reached the T < 1e-4 stop, ``projection``: ``oracle_project``'s output."""
    proj = oracle_project(gaussians, K, cam_from_world, width, height)
    opacity = 1.0 / (1.0 + np.exp(-gaussians.opacity_logits.double().numpy()))
    colors = np.clip(0.28209479177387814 * gaussians.sh[:, 0].double().numpy() + 0.5, 0.0, 1.0)
    ys, xs = np.divmod(np.arange(width * height), width)
    tile_x, tile_y = xs // 16, ys // 16
    T = np.ones(width * height)
    stopped = np.zeros(width * height, dtype=bool)
    color = np.zeros((width * height, 3))
    hits = {}
    valid = np.flatnonzero(proj["valid"])
    for i in valid[np.argsort(proj["depth"][valid], kind="stable")]:
        x0, y0, x1, y1 = proj["rect"][i]
        in_list = (tile_x >= x0) & (tile_x < x1) & (tile_y >= y0) & (tile_y < y1) & ~stopped
        dx = proj["means2d"][i, 0] - (xs + 0.5)
        dy = proj["means2d"][i, 1] - (ys + 0.5)
        a, b, c = proj["conic"][i]
        power = -0.5 * (a * dx * dx + c * dy * dy) - b * dx * dy
        alpha = np.minimum(0.99, opacity[i] * np.exp(power))
        used = in_list & (power <= 0) & (alpha >= 1.0 / 255.0)
        test_T = T * (1.0 - alpha)
        stops = used & (test_T < 1e-4)
        stopped |= stops
        used &= ~stops
        weight = np.where(used, alpha * T, 0.0)
        color += weight[:, None] * colors[i]
        T = np.where(used, test_T, T)
        best = int(np.argmax(weight))
        if weight[best] >= tau:
            hits[int(i)] = (float(weight[best]), best)
    rgb = color + T[:, None] * np.asarray(background)
    return {
        "hits": hits,
        "rgb": rgb.T.reshape(3, height, width),
        "alpha": (1.0 - T).reshape(height, width),
        "stopped": stopped.reshape(height, width),
        "projection": proj,
    }
