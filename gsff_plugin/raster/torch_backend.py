"""Front-to-back compositing of tile lists in plain torch (CPU or CUDA), memory bounded by a budget.

Per pixel (Inria's ``renderCUDA``), for the tile's Gaussians in depth order: ``power = -0.5 (a dx^2 + c dy^2)
- b dx dy`` with ``d = mean - pixel centre`` (direct form, float32, as Inria), skipped when ``power > 0``;
``alpha = min(0.99, opacity exp(power))``, skipped when ``alpha < 1/255``; the pixel stops (this Gaussian not
counted) when ``T (1 - alpha) < 1e-4``; otherwise its weight is ``alpha T`` and ``T *= 1 - alpha``.

Vectorised over tiles and over a depth chunk of each tile's list: one step evaluates ``tiles x chunk x 256``
elements (at most ``budget``); the transmittance is a running ``cumprod`` seeded with the carried T, the same
left-to-right float32 products as the sequential loop. Chunks double from ``FIRST_CHUNK`` while a tile is
unfinished; a tile is finished when its list ends or every pixel has ``T < stop`` (``stop = tau`` for max
weights: a later weight ``alpha T <= 0.99 T`` cannot reach tau, so this early stop is exact).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from .projection import TILE, tiles_x
from .tiles import ALPHA_MIN, TileLists

PIXELS = TILE * TILE
ALPHA_MAX = 0.99
T_MIN = 1e-4
FIRST_CHUNK = 16
LOW_BITS = 0xFFFFFFFF


@dataclass
class Composite:
    """Compositing output per tile: ``transmittance (num_tiles, 256)`` float32 final T; ``color
    (num_tiles, 256, 3)`` float32 sum of weight x colour (when colours were given); ``best (N,)`` int64 packed
    max weight and pixel per Gaussian (``pack_keys``; 0 where no weight >= tau); ``elements``: the
    Gaussian-pixel evaluations done."""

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
              pixels: torch.Tensor, width: int, *, stop: float, budget: int, tau: float | None = None,
              colors: torch.Tensor | None = None) -> Composite:
    """Composite every tile of ``lists`` (``pixels`` from ``tiles.tile_pixels``); see the module docstring.

    ``tau``: collect per Gaussian the max weight >= tau and its pixel; ``colors (N,3)``: accumulate colour.
    """
    device = means2d.device
    num_tiles = pixels.shape[0]
    counts = lists.offsets[1:] - lists.offsets[:-1]
    transmittance = torch.ones(num_tiles, PIXELS, dtype=torch.float32, device=device)
    alive = pixels >= 0
    color = None if colors is None else torch.zeros(num_tiles, PIXELS, 3, dtype=torch.float32, device=device)
    best = None if tau is None else torch.zeros(means2d.shape[0], dtype=torch.int64, device=device)
    cursor = torch.zeros(num_tiles, dtype=torch.int64, device=device)
    active = torch.nonzero(counts > 0).squeeze(1)
    chunk = FIRST_CHUNK
    max_chunk = max(1, budget // PIXELS)
    elements = 0
    state = _State(lists, means2d, conics, opacities, pixels, width, transmittance, alive, color, best,
                   colors, tau)
    while active.numel():
        chunk = min(chunk, max_chunk, int((counts[active] - cursor[active]).max()))
        per_step = max(1, budget // (chunk * PIXELS))
        for batch in torch.split(active, per_step):
            state.step(batch, cursor[batch], chunk)
            elements += batch.numel() * chunk * PIXELS
        cursor[active] += chunk
        open_pixels = (transmittance[active] * alive[active]) >= stop
        unfinished = (cursor[active] < counts[active]) & open_pixels.any(1)
        active = active[unfinished]
        chunk *= 2
    return Composite(transmittance, color, best, elements)


@dataclass
class _State:
    lists: TileLists
    means2d: torch.Tensor
    conics: torch.Tensor
    opacities: torch.Tensor
    pixels: torch.Tensor
    width: int
    transmittance: torch.Tensor
    alive: torch.Tensor
    color: torch.Tensor | None
    best: torch.Tensor | None
    colors: torch.Tensor | None
    tau: float | None

    def step(self, tiles: torch.Tensor, cursor: torch.Tensor, chunk: int) -> None:
        """Composite entries ``cursor .. cursor + chunk`` of each tile in ``tiles`` and update the state."""
        device = tiles.device
        position = (self.lists.offsets[tiles] + cursor)[:, None] + torch.arange(chunk, device=device)
        inside = position < self.lists.offsets[tiles + 1][:, None]
        ids = self.lists.ids[torch.where(inside, position, 0)]  # (n, C)
        local = torch.arange(TILE, device=device, dtype=torch.float64) + 0.5
        grid_x = tiles_x(self.width)
        origin_x = ((tiles % grid_x) * TILE).to(torch.float64)
        origin_y = ((tiles // grid_x) * TILE).to(torch.float64)
        means = self.means2d[ids]  # float64: d = mean - centre is exact before rounding to float32
        dx = ((means[..., 0] - origin_x[:, None])[..., None] - local).to(torch.float32)  # (n, C, 16) columns
        dy = ((means[..., 1] - origin_y[:, None])[..., None] - local).to(torch.float32)  # (n, C, 16) rows
        conic = self.conics[ids]
        a, b, c = conic[..., 0:1], conic[..., 1:2], conic[..., 2:3]
        across = a * dx * dx  # (n, C, 16) over lx
        down = c * dy * dy  # (n, C, 16) over ly
        power = (down[..., :, None] + across[..., None, :]).mul_(-0.5)
        power -= (b * dx)[..., None, :] * dy[..., :, None]
        power = power.reshape(*ids.shape, PIXELS)  # (n, C, 256), pixel ly * 16 + lx
        opacity = torch.where(inside, self.opacities[ids], 0.0)
        alpha = torch.exp(power).mul_(opacity[..., None]).clamp_(max=ALPHA_MAX)
        alpha = torch.where((alpha >= ALPHA_MIN) & (power <= 0), alpha, 0.0)
        del power
        start = self.transmittance[tiles] * self.alive[tiles]  # (n, 256), 0 for finished pixels
        after = torch.sub(1.0, alpha)
        after[:, 0] *= start
        after = torch.cumprod(after, dim=1)  # T after each entry, sequential float32 products
        live = after >= T_MIN
        weight = torch.empty_like(alpha)
        torch.mul(alpha[:, :1], start[:, None], out=weight[:, :1])
        torch.mul(alpha[:, 1:], after[:, :-1], out=weight[:, 1:])
        weight *= live
        # T stays at its value before the entry that stops the pixel.
        num_live = live.sum(1)  # (n, 256): live entries form a prefix
        last = torch.gather(after, 1, (num_live - 1).clamp(min=0)[:, None]).squeeze(1)
        self.transmittance[tiles] = torch.where(num_live > 0, last, self.transmittance[tiles])
        self.alive[tiles] &= live[:, -1]
        if self.color is not None:
            self.color[tiles] += torch.einsum("ncp,nck->npk", weight, self.colors[ids])
        if self.best is not None:
            self._collect(weight, ids, tiles)

    def _collect(self, weight: torch.Tensor, ids: torch.Tensor, tiles: torch.Tensor) -> None:
        row, entry = torch.nonzero(weight.amax(2) >= self.tau, as_tuple=True)
        if row.numel() == 0:
            return
        keys = pack_keys(weight[row, entry], self.pixels[tiles[row]]).amax(1)
        self.best.scatter_reduce_(0, ids[row, entry], keys, "amax")
