"""Dense refinement of 2D-3D correspondences around a coarse pose, from the query's dense descriptor map.

Under a pose, every map point that projects into the query image is looked for in a window of
``(2 radius + 1)^2`` pixel centres around its projection: the pixel whose dense query descriptor has the
largest cosine with the point's map descriptor. A point is kept when that cosine is > ``min_score`` and the
best pixel is not on the window's border (a maximum the window cuts off is no local maximum); its 2D location
is then that pixel centre moved by a parabola fit through the scores of its neighbours, along x and along y
(at most half a pixel each way). The kept pairs go to PnP again (``pipelines.localize_image``).

A round looks for at most ``max_points`` of the points in view (``spread_points``: the image's ``CELL``-pixel
cells take turns), so that a map of a million points costs what one of ``MAX_POINTS`` does and keeps its
coverage of the image.

Pixel convention: COLMAP's (the centre of pixel (x, y) at (x + 0.5, y + 0.5)); the dense map is ``(H, W, D)``
(channels last) at the query image's resolution, ``dense[y, x]`` being the descriptor at that pixel centre.
Poses are world-to-camera 4x4 arrays.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np
import torch

NEAR_PLANE = 1e-6
"""Points with a camera-frame depth at or below this (in map units) are behind the camera and skipped."""
TILE = 1
"""Side (px) of the image tiles whose points are scored together: one matrix product of their descriptors with
the ``(TILE + 2 radius)^2`` pixels their windows can reach (the tile and a ``radius`` border). 1 px (the points
of a pixel against its window) with 8-point row blocks was the fastest tried at 18k and at 1M map points
(docs/THROUGHPUT.md)."""
POINTS_PER_ROW_BLOCK = 8
"""A tile's points go into row blocks of this many (the last one padded with zero rows)."""
BLOCKS_PER_STEP = 512
"""Row blocks scored at once: ``BLOCKS_PER_STEP * (TILE + 2 radius)^2 * D`` floats of pixels (6.6 MB for
radius 2, D 128, TILE 1) and as many ``POINTS_PER_ROW_BLOCK``-row score blocks (0.4 MB)."""


MAX_POINTS = 16384
"""Default most map points one refinement round looks for (20k points take about 0.3 s on 2 CPU cores)."""
CELL = 16
"""Side (px) of the image cells that take turns in ``spread_points``."""


class QueryCamera(Protocol):
    """What refinement needs of a query camera; a ``pycolmap.Camera`` is one (the method never imports pycolmap).

    ``width`` x ``height`` px; ``img_from_cam(points (N, 3), check_cheirality)`` -> ``(N, 2)`` COLMAP pixels of
    camera-frame points, its distortion included.
    """

    width: int
    height: int

    def img_from_cam(self, points: np.ndarray, check_cheirality: bool = ...) -> np.ndarray: ...


@dataclass(frozen=True)
class RefinedMatches:
    """``points2d (P, 2)`` float64 COLMAP pixels in the query, ``map_idx (P,)`` int64, ``scores (P,)`` float32."""

    points2d: np.ndarray
    map_idx: np.ndarray
    scores: np.ndarray

    def __len__(self) -> int:
        return int(self.map_idx.shape[0])


def project_points(xyz: np.ndarray, camera: QueryCamera, cam_from_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """COLMAP pixels ``(N, 2)`` of world points ``xyz (N, 3)`` through the pycolmap ``camera`` (its distortion
    included) and the indices ``(N,)`` of the points in front of the camera they belong to."""
    in_camera = np.asarray(xyz, dtype=np.float64) @ cam_from_world[:3, :3].T + cam_from_world[:3, 3]
    in_front = np.nonzero(in_camera[:, 2] > NEAR_PLANE)[0]
    pixels = camera.img_from_cam(np.ascontiguousarray(in_camera[in_front]), check_cheirality=False)
    return np.asarray(pixels, dtype=np.float64).reshape(-1, 2), in_front


def window_corners(pixels: torch.Tensor, width: int, height: int, radius: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The pixels (x, y) ``(N, 2)`` int64 whose area holds the COLMAP points ``pixels (N, 2)`` and whether the
    window of radius ``radius`` around each lies inside a ``width`` x ``height`` image ``(N,)``; far-off or
    non-finite points are clipped outside the image first, so that no cast overflows. The one window rule of the
    query-side and the map-point refinement."""
    clipped = torch.nan_to_num(pixels, nan=-1.0).clamp(-1, max(width, height) + 1)
    corner = torch.floor(clipped).long()
    inside = ((corner[:, 0] >= radius) & (corner[:, 0] < width - radius)
              & (corner[:, 1] >= radius) & (corner[:, 1] < height - radius))
    return corner, inside


def _parabola_offset(left: torch.Tensor, centre: torch.Tensor, right: torch.Tensor) -> torch.Tensor:
    """Sub-pixel offset in [-0.5, 0.5] of the maximum of the parabola through (-1, left), (0, centre), (1, right)."""
    curvature = (left - 2 * centre + right).clamp(max=-1e-6)
    return (0.5 * (left - right) / curvature).clamp(-0.5, 0.5)


def window_peaks(scores: torch.Tensor, min_score: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The sub-pixel maxima of score windows ``scores (N, S, S)`` (row-major: ``scores[:, dy, dx]``).

    Returns ``keep (N,) bool`` (best score > ``min_score`` and not on the window's border), ``offsets (N, 2)``
    float32 (x, y) of the maximum in window pixels from the top-left entry (best entry plus the parabola fit
    along x and along y, at most half a pixel each way; meaningful where ``keep``) and ``best (N,)`` the best
    scores. Shared by the query-side refinement and the map-point refinement (``point_refinement``).
    """
    side = scores.shape[1]
    best_score, best = scores.reshape(len(scores), -1).max(dim=1)
    by, bx = best // side, best % side
    keep = (best_score > min_score) & (by > 0) & (by < side - 1) & (bx > 0) & (bx < side - 1)
    rows = torch.arange(len(scores), device=scores.device)
    cy, cx = by.clamp(1, side - 2), bx.clamp(1, side - 2)
    centre = scores[rows, cy, cx]
    dx = _parabola_offset(scores[rows, cy, cx - 1], centre, scores[rows, cy, cx + 1])
    dy = _parabola_offset(scores[rows, cy - 1, cx], centre, scores[rows, cy + 1, cx])
    offsets = torch.stack([bx + torch.where(keep, dx, 0), by + torch.where(keep, dy, 0)], dim=1).float()
    return keep, offsets, best_score


def spread_points(pixels: np.ndarray, max_points: int, cell: int = CELL) -> np.ndarray:
    """Indices (sorted) of at most ``max_points`` of the points at integer pixels ``pixels (P, 2)`` (x, y >= 0):
    all of them if they are that few, else the ``cell`` x ``cell`` px cells take turns, each giving its next
    point (in index order) per turn, until ``max_points`` are taken (the last turn goes by cell index)."""
    if len(pixels) <= max_points:
        return np.arange(len(pixels))
    columns = int(pixels[:, 0].max()) // cell + 1
    cells = (pixels[:, 1] // cell) * columns + pixels[:, 0] // cell
    num_cells = int(cells.max()) + 1
    # numpy's stable sort of 16-bit integers is a radix sort: 10x faster than that of int64 at 1M points
    by_cell = np.argsort(cells.astype(np.int16) if num_cells <= np.iinfo(np.int16).max else cells, kind="stable")
    sorted_cells = cells[by_cell]
    run_start = np.ones(len(by_cell), dtype=bool)
    run_start[1:] = sorted_cells[1:] != sorted_cells[:-1]
    position = np.arange(len(by_cell))
    rank = position - np.maximum.accumulate(np.where(run_start, position, 0))
    turn = rank * num_cells + sorted_cells  # unique per point: (turn, cell) in taking order
    return np.sort(by_cell[np.argpartition(turn, max_points - 1)[:max_points]])


def refine_correspondences(
    dense: torch.Tensor,
    xyz: np.ndarray,
    map_descriptors: torch.Tensor,
    camera: QueryCamera,
    cam_from_world: np.ndarray,
    radius: int = 2,
    min_score: float = 0.75,
    max_points: int = MAX_POINTS,
) -> RefinedMatches:
    """Correspondences of the map points ``xyz (M, 3)`` with descriptors ``map_descriptors (M, D)`` (L2-normalised,
    on the dense map's device) found in ``dense (H, W, D)`` (L2-normalised) around their projections under
    ``cam_from_world`` by ``camera`` (a pycolmap.Camera of the query image, H x W), looking for at most
    ``max_points`` of them (``spread_points``). See the module docstring."""
    if radius < 1:
        raise ValueError(f"refinement radius must be >= 1 pixel, got {radius}")
    height, width, dim = dense.shape
    if (camera.width, camera.height) != (width, height):
        raise ValueError(f"the dense map is {width}x{height} but the camera is {camera.width}x{camera.height}")
    if map_descriptors.shape != (len(xyz), dim):
        raise ValueError(f"map descriptors of shape {tuple(map_descriptors.shape)} for {len(xyz)} points of {dim}-D")
    pixels, in_front = project_points(xyz, camera, cam_from_world)
    corner, inside = window_corners(torch.from_numpy(pixels), width, height, radius)
    corner, inside = corner.numpy(), torch.nonzero(inside)[:, 0].numpy()
    inside = inside[spread_points(corner[inside], max_points)]
    point_ids, corner = in_front[inside], corner[inside]
    corner_t = torch.from_numpy(corner).to(dense.device)
    ids_t = torch.from_numpy(point_ids).to(dense.device)
    kept_points, kept_ids, kept_scores = [], [], []
    for rows, scores in _window_scores(dense, map_descriptors, ids_t, corner_t, radius):
        points, ids, best_scores = _best_in_windows(scores, corner_t[rows], ids_t[rows], radius, min_score)
        kept_points.append(points.double().cpu())
        kept_ids.append(ids.cpu())
        kept_scores.append(best_scores.float().cpu())
    if not kept_ids:
        return RefinedMatches(np.zeros((0, 2)), np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.float32))
    order = torch.argsort(torch.cat(kept_ids))
    return RefinedMatches(
        points2d=torch.cat(kept_points)[order].numpy(),
        map_idx=torch.cat(kept_ids)[order].numpy().astype(np.int64),
        scores=torch.cat(kept_scores)[order].numpy(),
    )


def _window_scores(dense: torch.Tensor, map_descriptors: torch.Tensor, point_ids: torch.Tensor,
                   corner: torch.Tensor, radius: int):
    """Yields ``(rows, scores)``: ``rows`` indexes ``point_ids (P,)`` / ``corner (P, 2)`` (x, y pixel of each
    projection, its window inside the image), ``scores (len(rows), (2 radius + 1)^2)`` the cosines of those
    points' descriptors with the pixels of their windows, row-major (dy, dx).

    The points are grouped by the ``TILE``-pixel image tile holding their pixel; each group's descriptors are
    multiplied with the block of pixels its windows can reach (the tile and a ``radius`` border, moved inside
    the image at its edges), and each point's window is read off its row of the product."""
    height, width, dim = dense.shape
    if len(corner) == 0:
        return
    block_w, block_h = min(TILE + 2 * radius, width), min(TILE + 2 * radius, height)
    tiles_x = -(-width // TILE)
    tile = (corner[:, 1] // TILE) * tiles_x + corner[:, 0] // TILE
    order = torch.argsort(tile, stable=True)
    tile = tile[order]
    index = torch.arange(len(order), device=dense.device)
    run_start = torch.ones_like(tile, dtype=torch.bool)
    run_start[1:] = tile[1:] != tile[:-1]
    rank = index - torch.cummax(torch.where(run_start, index, 0), dim=0).values
    block_start = rank % POINTS_PER_ROW_BLOCK == 0
    block_of = torch.cumsum(block_start, dim=0) - 1
    slot = rank % POINTS_PER_ROW_BLOCK
    first_point = torch.nonzero(block_start)[:, 0].tolist() + [len(order)]
    block_tile = tile[block_start]
    origin_x = (block_tile % tiles_x * TILE - radius).clamp(0, width - block_w)
    origin_y = (block_tile // tiles_x * TILE - radius).clamp(0, height - block_h)
    block_y, block_x = torch.meshgrid(torch.arange(block_h, device=dense.device),
                                      torch.arange(block_w, device=dense.device), indexing="ij")
    block_pixels = (block_y * width + block_x).reshape(-1)
    offsets = torch.arange(-radius, radius + 1, device=dense.device)
    window = (offsets[:, None] * block_w + offsets[None, :]).reshape(-1)  # row-major (dy, dx)
    flat_dense = dense.reshape(height * width, dim)
    for start in range(0, len(first_point) - 1, BLOCKS_PER_STEP):
        stop = min(start + BLOCKS_PER_STEP, len(first_point) - 1)
        rows = order[first_point[start]:first_point[stop]]
        pixels = (origin_y[start:stop, None] * width + origin_x[start:stop, None] + block_pixels).reshape(-1)
        pixels = flat_dense.index_select(0, pixels).view(stop - start, block_h * block_w, dim)
        blocks = block_of[first_point[start]:first_point[stop]] - start
        slots = slot[first_point[start]:first_point[stop]]
        descriptors = torch.zeros(stop - start, POINTS_PER_ROW_BLOCK, dim, device=dense.device, dtype=dense.dtype)
        descriptors[blocks, slots] = map_descriptors[point_ids[rows]].to(dense.dtype)
        products = torch.bmm(descriptors, pixels.transpose(1, 2)).view(-1, block_h * block_w)
        centre = (corner[rows, 1] - origin_y[start + blocks]) * block_w + corner[rows, 0] - origin_x[start + blocks]
        product_rows = blocks * POINTS_PER_ROW_BLOCK + slots
        yield rows, products[product_rows[:, None], centre[:, None] + window]


def _best_in_windows(scores: torch.Tensor, corner: torch.Tensor, ids: torch.Tensor, radius: int,
                     min_score: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The kept points of windows ``scores (P, side^2)`` around pixels ``corner (P, 2)``: their refined COLMAP
    pixels ``(K, 2)``, ids ``(K,)`` and best cosines ``(K,)`` (the module docstring's rule, ``window_peaks``)."""
    side = 2 * radius + 1
    keep, peak, best_score = window_peaks(scores.view(-1, side, side), min_score)
    base = corner[keep] - radius + 0.5
    return base + peak[keep], ids[keep], best_score[keep]
