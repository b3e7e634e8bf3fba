"""Triton kernel for the per-view max weights: one program per 16x16 tile, one lane per pixel.

The same arithmetic as ``torch_backend`` (pixel offsets from the float32 high/low centre parts, the exponent
in direct form clamped to <= 0, ``alpha = min(0.99, opacity exp(power))``, skipped below 1/255, sequential
``T *= 1 - alpha``), walking the tile's Inria list front to back until every pixel has ``T < tau`` or the list
ends. Per Gaussian the lanes' packed keys (``torch_backend.pack_keys``) of weights >= tau are max-reduced and
merged with ``tl.atomic_max`` into one int64 per Gaussian. Runs on CUDA tensors, or on CPU tensors when
``TRITON_INTERPRET=1`` was set before triton was imported (slow: tests on tiny scenes only).
"""

from __future__ import annotations

import torch
import triton
import triton.language as tl

from .projection import TILE
from .tiles import ALPHA_MIN, TileLists
from .torch_backend import ALPHA_MAX, T_MIN, UNTRACKED_STOP_TAU, gaussian_table

TRITON_BLOCK = TILE
"""The Triton backend composites Inria's 16x16 tile lists."""


@triton.jit
def _max_weight_kernel(ids_ptr, offsets_ptr, table_ptr, best_ptr, width, height, tiles_per_row, tau,
                       TRACK_STOP: tl.constexpr, ALPHA_LOW: tl.constexpr, ALPHA_HIGH: tl.constexpr,
                       T_LOW: tl.constexpr, TILE_SIZE: tl.constexpr):
    tile = tl.program_id(0)
    start = tl.load(offsets_ptr + tile)
    end = tl.load(offsets_ptr + tile + 1)
    lane = tl.arange(0, TILE_SIZE * TILE_SIZE)
    local_x = lane % TILE_SIZE
    local_y = lane // TILE_SIZE
    origin_x = (tile % tiles_per_row) * TILE_SIZE
    origin_y = (tile // tiles_per_row) * TILE_SIZE
    x = origin_x + local_x
    y = origin_y + local_y
    on_image = (x < width) & (y < height)
    pixel = (y * width + x).to(tl.int64)
    low_key = 0xFFFFFFFF - pixel
    centre_x = local_x.to(tl.float32) + 0.5
    centre_y = local_y.to(tl.float32) + 0.5
    corner_x = origin_x.to(tl.float32)
    corner_y = origin_y.to(tl.float32)
    transmittance = tl.where(on_image, 1.0, 0.0)
    alive = on_image
    entry = start
    running = end > start
    while running:
        gaussian = tl.load(ids_ptr + entry)
        row = table_ptr + gaussian * 8
        qa = tl.load(row)
        qb = tl.load(row + 1)
        qc = tl.load(row + 2)
        opacity = tl.load(row + 3)
        dx = ((tl.load(row + 4) - corner_x) + tl.load(row + 5)) - centre_x
        dy = ((tl.load(row + 6) - corner_y) + tl.load(row + 7)) - centre_y
        power = tl.minimum(qc * dy * dy + qa * dx * dx + (qb * dx) * dy, 0.0)
        alpha = tl.minimum(tl.exp(power) * opacity, ALPHA_HIGH)
        alpha = tl.where(alpha >= ALPHA_LOW, alpha, 0.0)
        after = transmittance * (1.0 - alpha)
        weight = alpha * transmittance
        if TRACK_STOP:
            live = alive & (after >= T_LOW)
            weight = tl.where(live, weight, 0.0)
            transmittance = tl.where(live, after, transmittance)
            alive = live
        else:
            weight = tl.where(alive, weight, 0.0)
            transmittance = after
        bits = weight.to(tl.int32, bitcast=True).to(tl.int64)
        key = tl.where(weight >= tau, (bits << 32) | low_key, 0)
        best = tl.max(key, axis=0)
        tl.atomic_max(best_ptr + gaussian, best, mask=best > 0)
        entry += 1
        open_t = tl.where(alive, transmittance, 0.0)
        running = (entry < end) & (tl.max(open_t, axis=0) >= tau)


def max_weight_keys(lists: TileLists, means2d: torch.Tensor, conics: torch.Tensor, opacities: torch.Tensor,
                    width: int, height: int, tau: float) -> torch.Tensor:
    """(N,) int64 packed max weight >= tau and pixel per Gaussian (0 where none), from Inria's tile lists."""
    if lists.block != TRITON_BLOCK:
        raise ValueError(f"the Triton backend needs {TRITON_BLOCK}x{TRITON_BLOCK} tile lists, got {lists.block}")
    best = torch.zeros(means2d.shape[0], dtype=torch.int64, device=means2d.device)
    num_tiles = lists.offsets.numel() - 1
    if lists.ids.numel() == 0:
        return best
    table = gaussian_table(means2d, conics, opacities)
    _max_weight_kernel[(num_tiles,)](
        lists.ids, lists.offsets, table, best, width, height, -(-width // TILE), float(tau),
        TRACK_STOP=tau < UNTRACKED_STOP_TAU, ALPHA_LOW=ALPHA_MIN, ALPHA_HIGH=ALPHA_MAX, T_LOW=T_MIN,
        TILE_SIZE=TILE,
    )
    return best
