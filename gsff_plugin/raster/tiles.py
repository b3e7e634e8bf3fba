"""Per-tile lists of Gaussians in front-to-back order (Inria's duplicateWithKeys + radix sort).

A Gaussian belongs to every 16x16 tile its radius box touches (``Projected.tile_rects``), ordered by float64
depth, ties by index (Inria's stable sort keeps the index order). Pairs that provably add nothing are left
out, which changes no result: Gaussians with opacity < 1/255, and tiles outside the box where
``opacity * exp(-0.5 d^T conic d) >= 1/255`` can hold for a pixel centre (such contributions are skipped by
the renderer and leave the transmittance unchanged).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from .projection import TILE, Projected, tiles_x, tiles_y

ALPHA_MIN = 1.0 / 255.0
SUPPORT_MARGIN = 1e-3
"""Relative widening of the alpha >= 1/255 box, far above float32 rounding of the exponent."""


@dataclass
class TileLists:
    """Gaussian ids (P,) int64 grouped by tile (row-major tile index), front to back inside a tile;
    ``offsets (num_tiles + 1,)`` int64 (tile k's entries are ``ids[offsets[k]:offsets[k + 1]]``);
    ``box_pairs``: the number of Gaussian-tile pairs of the radius boxes (Inria's list length)."""

    ids: torch.Tensor
    offsets: torch.Tensor
    box_pairs: int


def build_tile_lists(projected: Projected, opacities: torch.Tensor, width: int, height: int,
                     budget: int) -> TileLists:
    """Tile lists for one view; ``budget`` bounds the pairs expanded per step."""
    device = projected.means2d.device
    num_tiles = tiles_x(width) * tiles_y(height)
    rects = projected.tile_rects(width, height)
    box_pairs = int(((rects[:, 2] - rects[:, 0]) * (rects[:, 3] - rects[:, 1])).sum())
    rects = _shrink_to_support(rects, projected, opacities, width, height)
    counts = (rects[:, 2] - rects[:, 0]) * (rects[:, 3] - rects[:, 1])
    candidates = torch.nonzero(counts > 0).squeeze(1)
    order = torch.sort(projected.depths[candidates], stable=True).indices
    candidates = candidates[order]
    counts = counts[candidates]
    total = int(counts.sum())
    if total == 0:
        return TileLists(torch.zeros(0, dtype=torch.int64, device=device),
                         torch.zeros(num_tiles + 1, dtype=torch.int64, device=device), box_pairs)
    # Expand (Gaussian, tile) pairs in depth order, a bounded number at a time.
    x0, y0 = rects[candidates, 0], rects[candidates, 1]
    width_tiles = rects[candidates, 2] - x0
    ends = torch.cumsum(counts, 0)
    step = max(1, budget // 4)
    tiles, ranks = [], []
    start_rank = 0
    while start_rank < len(candidates):
        first = int(ends[start_rank - 1]) if start_rank else 0
        stop_rank = max(int(torch.searchsorted(ends, first + step, right=True)), start_rank + 1)
        rank = torch.arange(start_rank, stop_rank, device=device)
        rank = torch.repeat_interleave(rank, counts[start_rank:stop_rank])
        local = torch.arange(first, int(ends[stop_rank - 1]), device=device) - (ends[rank] - counts[rank])
        row, col = local // width_tiles[rank], local % width_tiles[rank]
        tile = (y0[rank] + row) * tiles_x(width) + x0[rank] + col
        tiles.append(tile.to(torch.int32))
        ranks.append(rank)
        start_rank = stop_rank
    tile = torch.cat(tiles)
    rank = torch.cat(ranks)
    del tiles, ranks
    by_tile = torch.sort(tile, stable=True).indices
    ids = candidates[rank[by_tile]]
    offsets = torch.zeros(num_tiles + 1, dtype=torch.int64, device=device)
    offsets[1:] = torch.cumsum(torch.bincount(tile.to(torch.int64), minlength=num_tiles), 0)
    return TileLists(ids, offsets, box_pairs)


def _shrink_to_support(rects: torch.Tensor, projected: Projected, opacities: torch.Tensor,
                       width: int, height: int) -> torch.Tensor:
    """Intersect the radius boxes with the tiles holding a pixel centre where alpha >= 1/255 is possible.

    That region is the ellipse ``d^T conic d <= 2 ln(255 opacity)``; its axis-aligned half-widths are
    ``sqrt(2 ln(255 opacity) cov_xx)`` and ``sqrt(... cov_yy)`` with cov = conic^-1.
    """
    conic = projected.conics.to(torch.float64)
    a, b, c = conic.unbind(1)
    det = a * c - b * b
    level = 2.0 * torch.log(255.0 * opacities.to(torch.float64).clamp(min=1e-30))
    usable = projected.valid & (level >= 0) & (det > 0)
    level = level.clamp(min=0) * (1 + SUPPORT_MARGIN) + SUPPORT_MARGIN
    det = torch.where(usable, det, torch.ones_like(det))
    half = torch.stack([torch.sqrt(level * c / det), torch.sqrt(level * a / det)], dim=1)
    # Pixels whose centre x + 0.5 lies in [mx - hx, mx + hx]; then the tiles holding them.
    low = torch.ceil(projected.means2d - half - 0.5)
    high = torch.floor(projected.means2d + half - 0.5)
    size = torch.tensor([width - 1, height - 1], dtype=torch.float64, device=rects.device)
    low = torch.minimum(low.clamp(min=0), size + 1)
    high = torch.minimum(high, size)
    low_tile = torch.floor(low / TILE).to(torch.int64)
    high_tile = torch.floor(high / TILE).to(torch.int64) + 1  # exclusive; negative high gives an empty range
    x0 = torch.maximum(rects[:, 0], low_tile[:, 0])
    y0 = torch.maximum(rects[:, 1], low_tile[:, 1])
    x1 = torch.minimum(rects[:, 2], high_tile[:, 0])
    y1 = torch.minimum(rects[:, 3], high_tile[:, 1])
    empty = ~usable | (low > high).any(1) | (x1 <= x0) | (y1 <= y0)
    x1 = torch.where(empty, x0, x1)
    y1 = torch.where(empty, y0, y1)
    return torch.stack([x0, y0, x1, y1], dim=1)



def tile_pixels(width: int, height: int, device: torch.device) -> torch.Tensor:
    """(num_tiles, 256) int64 flat pixel index ``y * width + x`` of each tile's pixels, row-major inside the
    tile (local index ``ly * 16 + lx``); -1 for positions outside the image."""
    local = torch.arange(TILE, device=device)
    ty, tx = torch.meshgrid(torch.arange(tiles_y(height), device=device),
                            torch.arange(tiles_x(width), device=device), indexing="ij")
    y = (ty.reshape(-1, 1, 1) * TILE + local.reshape(1, TILE, 1)).expand(-1, TILE, TILE)
    x = (tx.reshape(-1, 1, 1) * TILE + local.reshape(1, 1, TILE)).expand(-1, TILE, TILE)
    index = torch.where((x < width) & (y < height), y * width + x, -1)
    return index.reshape(-1, TILE * TILE)
