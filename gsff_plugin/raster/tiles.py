"""Per-block lists of Gaussians in front-to-back order (Inria's duplicateWithKeys + radix sort).

Inria: a Gaussian belongs to every 16x16 tile its radius box touches (``Projected.tile_rects``), ordered by
float64 depth, ties by index (Inria's stable sort keeps the index order). Here the lists are made for square
blocks of ``block`` pixels (a divisor of 16, numbered row-major): a block's list is its tile's list without
the pairs that provably add nothing, so every pixel composites the same Gaussians in the same order as in
Inria. Left out: Gaussians with opacity < 1/255, and blocks outside the box of pixel centres where
``opacity exp(-0.5 d^T conic d) >= 1/255`` can hold (such contributions are skipped and leave the
transmittance unchanged). Small blocks keep the lists short where Gaussians are a few pixels wide (the torch
backend); 16 is Inria's tiling (the Triton backend).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from .projection import PROJECTION_CHUNK, TILE, Projected, radius_tile_rects

ALPHA_MIN = 1.0 / 255.0
SUPPORT_MARGIN = 1e-3
"""Relative widening of the alpha >= 1/255 box, far above float32 rounding of the exponent."""
BOX_CHUNK = PROJECTION_CHUNK


@dataclass
class TileLists:
    """Gaussian ids (P,) int64 grouped by block (row-major), front to back inside a block; ``offsets
    (num_blocks + 1,)`` int64 (block k's entries are ``ids[offsets[k]:offsets[k + 1]]``); ``origins
    (2, num_blocks)`` int64 pixel x, y of each block's top-left pixel; ``block``: the block edge in pixels;
    ``box_pairs``: the Gaussian-tile pairs of the 16x16 radius boxes (the length of Inria's list)."""

    ids: torch.Tensor
    offsets: torch.Tensor
    origins: torch.Tensor
    block: int
    box_pairs: int


def build_tile_lists(projected: Projected, opacities: torch.Tensor, width: int, height: int,
                     budget: int, block: int = TILE) -> TileLists:
    """Block lists for one view; ``budget`` bounds the pairs expanded per step."""
    if TILE % block:
        raise ValueError(f"block = {block}: must divide the tile size {TILE}")
    device = projected.means2d.device
    grid_x, grid_y = -(-width // block), -(-height // block)
    valid = torch.nonzero(projected.valid).squeeze(1)
    box_pairs, boxes = 0, []
    for rows in torch.split(valid, BOX_CHUNK):
        means2d = projected.means2d.index_select(0, rows)
        rects = radius_tile_rects(means2d, projected.radii.index_select(0, rows).to(torch.float64), width, height)
        box_pairs += int(((rects[:, 2] - rects[:, 0]) * (rects[:, 3] - rects[:, 1])).sum())
        # Inria's tile box (in blocks) cut to the blocks of the pixels where alpha >= 1/255 is possible.
        support = _support_pixels(means2d, projected.conics.index_select(0, rows), opacities.index_select(0, rows),
                                  width, height)
        low = torch.maximum(rects[:, :2] * (TILE // block), support[:, :2] // block)
        high = torch.minimum(rects[:, 2:] * (TILE // block), support[:, 2:] // block + 1)
        high = torch.minimum(high, torch.tensor([grid_x, grid_y], device=device))
        boxes.append(torch.cat([low, (high - low).clamp(min=0)], dim=1).to(torch.int32))  # x0, y0, w, h
    boxes = torch.cat(boxes) if boxes else torch.zeros(0, 4, dtype=torch.int32, device=device)
    counts = boxes[:, 2].to(torch.int64) * boxes[:, 3]
    keep = torch.nonzero(counts > 0).squeeze(1)
    # Depths of valid Gaussians are finite and > 0, where float64 bits as int64 sort in the same order (a radix
    # sort, twice as fast as comparing floats).
    keep = keep[torch.sort(projected.depths[valid[keep]].view(torch.int64), stable=True).indices]
    blocks, rows = _expand_pairs(boxes[keep, :3], counts[keep], grid_x, budget)
    ids = valid[keep][rows]  # rows ascend: a cheap gather before the random one
    del rows
    ids = ids[torch.sort(blocks, stable=True).indices]
    offsets = torch.zeros(grid_x * grid_y + 1, dtype=torch.int64, device=device)
    offsets[1:] = torch.cumsum(torch.bincount(blocks, minlength=grid_x * grid_y), 0)
    return TileLists(ids, offsets, block_origins(width, height, block, device), block, box_pairs)


def block_origins(width: int, height: int, block: int, device: torch.device) -> torch.Tensor:
    """(2, num_blocks) int64 x, y of each block's top-left pixel (blocks row-major)."""
    grid_x, grid_y = -(-width // block), -(-height // block)
    y, x = torch.meshgrid(torch.arange(grid_y, device=device) * block, torch.arange(grid_x, device=device) * block,
                          indexing="ij")
    return torch.stack([x.reshape(-1), y.reshape(-1)])


def tile_pixels(width: int, height: int, block: int, device: torch.device) -> torch.Tensor:
    """(block^2, num_blocks) int64 flat pixel index ``y * width + x`` of each block's pixels (pixel-major:
    row ``ly * block + lx`` inside the block); -1 for positions outside the image."""
    origin = block_origins(width, height, block, device)
    local = torch.arange(block, device=device)
    x = (origin[0][None, None, :] + local[None, :, None]).expand(block, block, -1)  # (ly, lx, block)
    y = (origin[1][None, None, :] + local[:, None, None]).expand(block, block, -1)
    index = torch.where((x < width) & (y < height), y * width + x, -1)
    return index.reshape(block * block, -1)


def _expand_pairs(boxes: torch.Tensor, counts: torch.Tensor, grid_x: int,
                  budget: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(block int32, row int64) of every (row, block) pair of ``boxes (n, 3)`` int32 ``[x0, y0, width]`` in
    blocks with ``counts (n,)`` blocks each, in row order; a bounded number of pairs per step."""
    device = boxes.device
    ends = torch.cumsum(counts, 0)
    table = torch.cat([boxes, (ends - counts).to(torch.int32)[:, None]], dim=1)  # + first pair index
    step = max(1, budget // 4)
    blocks, rows = [], []
    start = 0
    while start < len(counts):
        first = int(ends[start - 1]) if start else 0
        stop = max(int(torch.searchsorted(ends, first + step, right=True)), start + 1)
        row = torch.repeat_interleave(torch.arange(start, stop, device=device), counts[start:stop])
        x0, y0, span, row_first = table.index_select(0, row).unbind(1)
        local = torch.arange(first, int(ends[stop - 1]), device=device, dtype=torch.int32) - row_first
        blocks.append((y0 + local // span) * grid_x + x0 + local % span)
        rows.append(row)
        start = stop
    if not blocks:
        return torch.zeros(0, dtype=torch.int32, device=device), torch.zeros(0, dtype=torch.int64, device=device)
    return torch.cat(blocks), torch.cat(rows)


def _support_pixels(means2d: torch.Tensor, conics: torch.Tensor, opacities: torch.Tensor, width: int,
                    height: int) -> torch.Tensor:
    """(n, 4) int64 inclusive pixel box ``[x0, y0, x1, y1]`` of the pixel centres where alpha >= 1/255 is
    possible for valid projected Gaussians, clipped to the image; empty (x1 < x0) where there are none.

    That region is the ellipse ``d^T conic d <= 2 ln(255 opacity)``; its axis-aligned half-widths are
    ``sqrt(2 ln(255 opacity) cov_xx)`` and ``sqrt(... cov_yy)`` with cov = conic^-1.
    """
    a, b, c = conics.to(torch.float64).unbind(1)
    det = a * c - b * b
    level = 2.0 * torch.log(255.0 * opacities.to(torch.float64).clamp(min=1e-30))
    usable = (level >= 0) & (det > 0)
    level = level.clamp(min=0) * (1 + SUPPORT_MARGIN) + SUPPORT_MARGIN
    det = torch.where(usable, det, 1.0)
    half = torch.stack([torch.sqrt(level * c / det), torch.sqrt(level * a / det)], dim=1)
    # Pixels whose centre x + 0.5 lies in [mx - hx, mx + hx].
    size = torch.tensor([width - 1.0, height - 1.0], dtype=torch.float64, device=means2d.device)
    low = torch.ceil(means2d - half - 0.5).clamp(min=0)
    high = torch.minimum(torch.floor(means2d + half - 0.5), size)
    empty = ~usable | (low > high).any(1)
    low = torch.where(empty[:, None], 0.0, torch.minimum(low, size))
    high = torch.where(empty[:, None], -1.0, high.clamp(min=-1.0))
    return torch.cat([low, high], dim=1).to(torch.int64)
