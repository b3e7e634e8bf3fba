"""Front-to-back compositing of tile lists in plain torch (CPU or CUDA), memory bounded by a budget.

Per pixel (Inria's ``renderCUDA``), for the tile's Gaussians in depth order: ``power = -0.5 (a dx^2 + c dy^2)
- b dx dy`` with ``d = mean - pixel centre`` (direct form, float32, as Inria); ``power > 0`` is impossible
for the positive-definite conics of ``project`` and can only come from float32 rounding next to the centre,
so it is clamped to 0 (Inria's code skips such a Gaussian; the float64 reference never sees the case);
``alpha = min(0.99, opacity exp(power))``, skipped when ``alpha < 1/255``; the pixel stops (this Gaussian not
counted) when ``T (1 - alpha) < 1e-4``; otherwise its weight is ``alpha T`` and ``T *= 1 - alpha``.

Vectorised over blocks (``tiles.TileLists``) and over a depth chunk of each block's list: one step
evaluates ``block^2 x blocks x chunk`` elements (at most ``budget``; pixel-major, so the long dimension is
innermost); the transmittance is a running ``cumprod`` seeded with the carried T, the same left-to-right
float32 products as the sequential loop. Chunks grow from ``FIRST_CHUNK`` by ``CHUNK_GROWTH`` while a block
is unfinished; a block is finished when its list ends or every pixel has ``T < stop`` (``stop = tau`` for
max weights: a later weight ``alpha T <= 0.99 T`` cannot reach tau, so this early stop is exact). For
tau >= 0.01 the T < 1e-4 pixel stop is not tracked in the max-weight pass: it drops only weights < 0.0099
and leaves T < 0.01, so no hit and no stop changes.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from .projection import TILE
from .tiles import ALPHA_MIN, TileLists

ALPHA_MAX = 0.99
BELOW_ALPHA_MIN = float(torch.nextafter(torch.tensor(ALPHA_MIN, dtype=torch.float32), torch.tensor(0.0)))
"""Largest float32 below 1/255: ``alpha > BELOW_ALPHA_MIN`` is Inria's ``alpha >= 1/255`` in float32."""
T_MIN = 1e-4
FIRST_CHUNK = 8
CHUNK_GROWTH = 1.5
UNTRACKED_STOP_TAU = 0.01
LOW_BITS = 0xFFFFFFFF


@dataclass
class Composite:
    """Compositing output, pixel-major like ``tiles.tile_pixels``: ``transmittance (block^2, num_blocks)``
    float32 final T; ``color (block^2, num_blocks, 3)`` float32 sum of weight x colour (when colours were
    given); ``best (N,)`` int64 packed max weight and pixel per Gaussian (``pack_keys``; 0 where no weight
    >= tau); ``elements``: the Gaussian-pixel evaluations done (padding included)."""

    transmittance: torch.Tensor
    color: torch.Tensor | None
    best: torch.Tensor | None
    elements: int


def pack_keys(weights: torch.Tensor, pixels: torch.Tensor) -> torch.Tensor:
    """int64 keys ``float32 bits of w << 32 | (0xFFFFFFFF - pixel)`` for ``w >= 0``: the largest key has the
    largest weight and, among equal weights, the smallest pixel index."""
    bits = weights.contiguous().view(torch.int32).to(torch.int64)
    return (bits << 32) | (LOW_BITS - pixels)


def unpack_keys(keys: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(weights float32, pixels int64) from ``pack_keys`` keys."""
    weights = (keys >> 32).to(torch.int32).view(torch.float32)
    return weights, LOW_BITS - (keys & LOW_BITS)


def composite(lists: TileLists, means2d: torch.Tensor, conics: torch.Tensor, opacities: torch.Tensor,
              pixels: torch.Tensor, *, stop: float, budget: int, tau: float | None = None,
              colors: torch.Tensor | None = None) -> Composite:
    """Composite every block of ``lists`` (``pixels`` from ``tiles.tile_pixels``); see the module docstring.

    ``tau``: collect per Gaussian the max weight >= tau and its pixel; ``colors (N,3)``: accumulate colour.
    """
    compositor = _Compositor(lists, means2d, conics, opacities, pixels, tau, colors)
    counts = lists.offsets[1:] - lists.offsets[:-1]
    block_pixels, num_blocks = pixels.shape
    cursor = torch.zeros(num_blocks, dtype=torch.int64, device=pixels.device)
    active = torch.nonzero(counts > 0).squeeze(1)
    chunk = FIRST_CHUNK
    max_chunk = max(1, budget // block_pixels)
    elements = 0
    while active.numel():
        chunk = min(chunk, max_chunk, int((counts[active] - cursor[active]).max()))
        per_step = max(1, budget // (chunk * block_pixels))
        for batch in torch.split(active, per_step):
            compositor.step(batch, cursor[batch], chunk)
            elements += batch.numel() * chunk * block_pixels
        cursor[active] += chunk
        open_pixels = compositor.open_transmittance(active) >= stop
        active = active[(cursor[active] < counts[active]) & open_pixels.any(0)]
        chunk = int(chunk * CHUNK_GROWTH)
    return Composite(compositor.transmittance, compositor.color, compositor.best, elements)


def gaussian_table(means2d: torch.Tensor, conics: torch.Tensor, opacities: torch.Tensor) -> torch.Tensor:
    """(N, 8) float32 rows ``-0.5 a, -b, -0.5 c, opacity, x_high, x_low, y_high, y_low``: one row gather per
    list entry. The centre is split into float32 high + low parts; ``high - tile corner`` is exact in
    float32, so the offset from the corner keeps float64-like precision."""
    high = means2d.to(torch.float32)
    low = (means2d - high.to(torch.float64)).to(torch.float32)
    return torch.stack([-0.5 * conics[:, 0], -conics[:, 1], -0.5 * conics[:, 2], opacities.to(torch.float32),
                        high[:, 0], low[:, 0], high[:, 1], low[:, 1]], 1).contiguous()


class _Compositor:
    """Per-pixel state (pixel-major ``(block^2, num_blocks)``) and the per-Gaussian tables of one view."""

    def __init__(self, lists, means2d, conics, opacities, pixels, tau, colors):
        device = means2d.device
        self.lists, self.pixels, self.tau, self.colors = lists, pixels, tau, colors
        self.params = gaussian_table(means2d, conics, opacities)
        self.centres = torch.arange(lists.block, device=device, dtype=torch.float32) + 0.5
        self.corners = (lists.origins - lists.origins % TILE).to(torch.float32)  # of the 16x16 tiles
        self.in_tile = (lists.origins % TILE).to(torch.float32)
        self.transmittance = torch.ones(pixels.shape, dtype=torch.float32, device=device)
        self.alive = pixels >= 0
        self.track_stop = colors is not None or tau is None or tau < UNTRACKED_STOP_TAU
        self.color = None if colors is None else torch.zeros(*pixels.shape, 3, dtype=torch.float32,
                                                             device=device)
        self.best = None if tau is None else torch.zeros(means2d.shape[0], dtype=torch.int64, device=device)

    def open_transmittance(self, blocks: torch.Tensor) -> torch.Tensor:
        """(block^2, n) T of the pixels still compositing, 0 for stopped ones and those off the image."""
        return self.transmittance[:, blocks] * self.alive[:, blocks]

    def step(self, blocks: torch.Tensor, cursor: torch.Tensor, chunk: int) -> None:
        """Composite entries ``cursor .. cursor + chunk`` of each block in ``blocks`` and update the state."""
        n, block = blocks.numel(), self.lists.block
        position = (self.lists.offsets[blocks] + cursor)[:, None] + torch.arange(chunk, device=blocks.device)
        inside = position < self.lists.offsets[blocks + 1][:, None]
        ids = self.lists.ids[torch.where(inside, position, 0)].reshape(-1)  # (n * C,)
        qa, qb, qc, opacity, high_x, low_x, high_y, low_y = self.params.index_select(0, ids).T.view(8, n, chunk)
        opacity = opacity * inside
        # Offsets from the 16x16 tile corner, then pixel centres inside the tile (as the Triton kernel).
        corner, in_tile = self.corners[:, blocks], self.in_tile[:, blocks]
        offset_x = (high_x - corner[0, :, None]) + low_x
        offset_y = (high_y - corner[1, :, None]) + low_y
        dx = offset_x - (in_tile[0, None, :] + self.centres[:, None])[..., None]  # (B, n, C): lx
        dy = offset_y - (in_tile[1, None, :] + self.centres[:, None])[..., None]  # (B, n, C): ly
        across = qa * dx * dx
        down = qc * dy * dy
        power = down[:, None] + across[None, :]  # (B, B, n, C): ly, lx
        power.addcmul_((qb * dx)[None, :], dy[:, None])
        power = power.view(block * block, n, chunk).clamp_(max=0.0)  # pixel ly * B + lx
        alpha = power.exp_().mul_(opacity).clamp_(max=ALPHA_MAX)
        torch.threshold_(alpha, BELOW_ALPHA_MIN, 0.0)  # skip alpha < 1/255
        start = self.open_transmittance(blocks)  # (B^2, n)
        after = torch.sub(1.0, alpha)
        after[..., 0] *= start
        after = after.cumprod_(dim=-1)  # T after each entry: sequential float32 products
        weight = alpha
        weight[..., 1:] *= after[..., :-1]
        weight[..., 0] *= start
        if self.track_stop:
            live = after >= T_MIN  # a prefix of each pixel's entries
            weight *= live
            num_live = live.sum(-1)
            last = torch.gather(after, -1, (num_live - 1).clamp(min=0)[..., None]).squeeze(-1)
            self.transmittance[:, blocks] = torch.where(num_live > 0, last, self.transmittance[:, blocks])
            self.alive[:, blocks] &= live[..., -1]
        else:
            self.transmittance[:, blocks] = after[..., -1]
        if self.color is not None:
            colors = self.colors.index_select(0, ids).view(n, chunk, 3)
            self.color[:, blocks] += torch.einsum("pnc,nck->pnk", weight, colors)
        if self.best is not None:
            self._collect(weight, ids.view(n, chunk), blocks)

    def _collect(self, weight: torch.Tensor, ids: torch.Tensor, blocks: torch.Tensor) -> None:
        row, entry = torch.nonzero(weight.amax(0) >= self.tau, as_tuple=True)
        if row.numel() == 0:
            return
        keys = pack_keys(weight[:, row, entry], self.pixels[:, blocks[row]]).amax(0)
        self.best.scatter_reduce_(0, ids[row, entry], keys, "amax")
