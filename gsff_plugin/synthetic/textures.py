"""Textures for synthetic surfaces: procedural images with detail at several scales, or real photos.

A texture is a float32 tensor ``(3, H, W)`` in [0, 1], RGB. Texture coordinates ``uv`` are in [0, 1]^2 with
u along the width and v along the height, (0, 0) at the image corner (row 0 is v = 0).

The procedural styles give learned local features (ALIKED, DISK) something to find and match at every
viewing distance: multi-octave colour noise for fine detail, a "dead leaves" layer of overlapping sharp-edged
discs and rectangles whose sizes follow a power law (corners and edges at all scales, never periodic), and
structured layouts (tiles, bricks, façades with windows) with a per-element colour variation so that no two
regions look the same.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

STYLES = ("leaves", "tiles", "bricks", "noise", "facade")
"""Procedural styles ``procedural_texture`` knows."""


def _uniform(generator: torch.Generator, *shape: int, low: float = 0.0, high: float = 1.0) -> torch.Tensor:
    return low + (high - low) * torch.rand(shape, generator=generator)


def _grid(height: int, width: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Texel-centre coordinates (y (H,W), x (H,W)) in texels."""
    ys = torch.arange(height, dtype=torch.float32) + 0.5
    xs = torch.arange(width, dtype=torch.float32) + 0.5
    return torch.meshgrid(ys, xs, indexing="ij")


def palette(generator: torch.Generator, count: int, saturation: float = 0.5) -> torch.Tensor:
    """(count, 3) colours around one random base hue, with random lightness: a coherent material palette."""
    base = torch.rand(3, generator=generator)
    base = base / base.max().clamp_min(1e-6)
    grey = torch.full((3,), 1.0)
    hue = saturation * base + (1 - saturation) * grey
    jitter = 0.25 * (torch.rand(count, 3, generator=generator) - 0.5)
    lightness = _uniform(generator, count, 1, low=0.15, high=0.95)
    return ((hue[None] + jitter) * lightness).clamp(0.0, 1.0)


def octave_noise(
    generator: torch.Generator, height: int, width: int, coarsest: int = 4, decay: float = 0.6
) -> torch.Tensor:
    """(3, H, W) zero-mean band-limited colour noise: bicubic upsampled random grids, from ``coarsest`` cells
    per edge down to about 2 texels per cell, octave amplitudes multiplied by ``decay``; roughly in [-1, 1]."""
    out = torch.zeros(3, height, width)
    cells, amplitude, total = coarsest, 1.0, 0.0
    while cells <= max(height, width) / 2:
        gh = max(2, round(cells * height / max(height, width)))
        gw = max(2, round(cells * width / max(height, width)))
        grid = torch.rand(1, 3, gh, gw, generator=generator) * 2 - 1
        out += amplitude * F.interpolate(grid, size=(height, width), mode="bicubic", align_corners=False)[0]
        total += amplitude
        cells *= 2
        amplitude *= decay
    return out / max(total, 1e-6) * 2.0


def dead_leaves(
    generator: torch.Generator,
    height: int,
    width: int,
    colours: torch.Tensor,
    coverage: float,
    min_radius: float,
    max_radius: float,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Paint ellipses and rotated rectangles in order (later ones on top), of total area ``coverage`` times
    the image's.

    Radii (texels) follow the scale-invariant density r^-3 on [min_radius, max_radius]; colours are drawn
    from ``colours (C,3)``. Returns ``(image (3,H,W), covered (H,W) bool)``. Each shape is evaluated only in
    a square around its bounding box; shapes are processed in chunks of equal square size (a ladder of
    sizes growing by 25 %).
    """
    a, b = min_radius, max(max_radius, min_radius * 1.01)
    mean_r2 = 2 * a * a * b * b * math.log(b / a) / (b * b - a * a)
    # A shape of radius r and aspect q covers q r^2 (pi for ellipses, 4 for rectangles); mean q = 0.65.
    count = max(1, math.ceil(coverage * height * width / (0.65 * (math.pi + 4) / 2 * mean_r2)))
    # Inverse CDF of p(r) ~ r^-3 on [a, b]: r = (a^-2 - s (a^-2 - b^-2))^-1/2.
    s = torch.rand(count, generator=generator)
    radius = (a**-2 - s * (a**-2 - b**-2)) ** -0.5
    centre = torch.rand(count, 2, generator=generator) * torch.tensor([width, height], dtype=torch.float32)
    angle = torch.rand(count, generator=generator) * math.pi
    aspect = 0.3 + 0.7 * torch.rand(count, generator=generator)
    is_disc = torch.rand(count, generator=generator) < 0.5
    colour = colours[torch.randint(len(colours), (count,), generator=generator)]
    top = torch.full((height * width,), -1, dtype=torch.int64)
    cos, sin = torch.cos(angle).abs(), torch.sin(angle).abs()
    extent = torch.maximum(radius * cos + radius * aspect * sin, radius * sin + radius * aspect * cos)
    ladder = torch.unique(torch.ceil(2 * 1.25 ** torch.arange(64, dtype=torch.float64)).long())
    half = ladder[torch.searchsorted(ladder, torch.ceil(extent).long() + 1)]
    for size in torch.unique(half).tolist():
        ids = torch.nonzero(half == size).squeeze(1)
        offsets = torch.arange(-size, size + 1)
        oy, ox = torch.meshgrid(offsets, offsets, indexing="ij")
        px = centre[ids, 0].floor().long()[:, None, None] + ox
        py = centre[ids, 1].floor().long()[:, None, None] + oy
        dx = px + 0.5 - centre[ids, 0, None, None]
        dy = py + 0.5 - centre[ids, 1, None, None]
        c, sn = torch.cos(angle[ids])[:, None, None], torch.sin(angle[ids])[:, None, None]
        a, b = dx * c + dy * sn, -dx * sn + dy * c
        r, minor = radius[ids, None, None], (radius[ids] * aspect[ids])[:, None, None]
        ellipse = (a / r) ** 2 + (b / minor) ** 2 <= 1.0
        rect = (a.abs() <= r) & (b.abs() <= minor)
        inside = (
            torch.where(is_disc[ids, None, None], ellipse, rect) & (px >= 0) & (px < width) & (py >= 0) & (py < height)
        )
        shape_ids = ids[:, None, None].expand_as(inside)[inside]
        top.scatter_reduce_(0, (py * width + px)[inside], shape_ids, reduce="amax")
    covered = top >= 0
    image = torch.zeros(height * width, 3)
    image[covered] = colour[top[covered]]
    return image.T.reshape(3, height, width), covered.reshape(height, width)


def _leaves_style(generator: torch.Generator, height: int, width: int) -> torch.Tensor:
    colours = palette(generator, 12, saturation=float(_uniform(generator, 1, low=0.2, high=0.8)))
    background = octave_noise(generator, height, width, coarsest=2)
    image = colours[0][:, None, None] * (1 + 0.3 * background)
    size = max(height, width)
    leaves, covered = dead_leaves(generator, height, width, colours, coverage=1.8, min_radius=3.0, max_radius=size / 5)
    image = torch.where(covered[None], leaves, image)
    return image * (1 + 0.12 * octave_noise(generator, height, width, coarsest=8))


def _tiles_style(generator: torch.Generator, height: int, width: int) -> torch.Tensor:
    colours = palette(generator, 6, saturation=float(_uniform(generator, 1, low=0.1, high=0.6)))
    tile = float(_uniform(generator, 1, low=max(height, width) / 12, high=max(height, width) / 5))
    y, x = _grid(height, width)
    iy, ix = (y / tile).floor().long(), (x / tile).floor().long()
    ny, nx = int(iy.max()) + 1, int(ix.max()) + 1
    per_tile = colours[torch.randint(len(colours), (ny, nx), generator=generator)]
    per_tile = per_tile * _uniform(generator, ny, nx, 1, low=0.75, high=1.25)
    image = per_tile[iy, ix].permute(2, 0, 1)
    grout = ((y % tile) < 0.06 * tile) | ((x % tile) < 0.06 * tile)
    image = torch.where(grout[None], 0.25 * image.mean(0, keepdim=True) + 0.1, image)
    stains, covered = dead_leaves(
        generator, height, width, palette(generator, 8), coverage=0.4, min_radius=3.0, max_radius=tile
    )
    image = torch.where(covered[None], 0.5 * image + 0.5 * stains, image)
    return image * (1 + 0.15 * octave_noise(generator, height, width, coarsest=8))


def _brick_field(generator: torch.Generator, height: int, width: int, brick_h: float) -> torch.Tensor:
    colours = palette(generator, 5, saturation=0.6)
    brick_w = brick_h * float(_uniform(generator, 1, low=1.8, high=3.0))
    y, x = _grid(height, width)
    row = (y / brick_h).floor()
    shifted = x + (row % 2) * brick_w / 2
    col = (shifted / brick_w).floor()
    key = (row * 7919 + col).long()
    lut = torch.randint(len(colours), (int(key.max()) + 1,), generator=generator)
    gain = _uniform(generator, int(key.max()) + 1, low=0.7, high=1.3)
    image = (colours[lut[key]] * gain[key][..., None]).permute(2, 0, 1)
    mortar = ((y % brick_h) < 0.12 * brick_h) | ((shifted % brick_w) < 0.12 * brick_h)
    return torch.where(mortar[None], torch.full((3, 1, 1), 0.78), image)


def _bricks_style(generator: torch.Generator, height: int, width: int) -> torch.Tensor:
    brick_h = float(_uniform(generator, 1, low=max(height, width) / 60, high=max(height, width) / 25))
    image = _brick_field(generator, height, width, max(brick_h, 4.0))
    stains, covered = dead_leaves(
        generator,
        height,
        width,
        palette(generator, 8),
        coverage=0.15,
        min_radius=3.0,
        max_radius=max(height, width) / 8,
    )
    image = torch.where(covered[None], 0.4 * image + 0.6 * stains, image)
    return image * (1 + 0.2 * octave_noise(generator, height, width, coarsest=4))


def _noise_style(generator: torch.Generator, height: int, width: int) -> torch.Tensor:
    colours = palette(generator, 8)
    noise = octave_noise(generator, height, width, coarsest=3, decay=0.75)
    image = colours[0][:, None, None] + 0.35 * noise
    strokes, covered = dead_leaves(
        generator, height, width, colours, coverage=0.6, min_radius=3.0, max_radius=max(height, width) / 6
    )
    return torch.where(covered[None], 0.7 * strokes + 0.3 * image, image)


def _facade_style(generator: torch.Generator, height: int, width: int) -> torch.Tensor:
    """A wall (bricks or plaster) with a grid of windows of varying glass, frames and blinds."""
    if bool(torch.rand(1, generator=generator) < 0.5):
        image = _bricks_style(generator, height, width)
    else:
        image = _leaves_style(generator, height, width) * 0.5 + 0.35
    rows = int(torch.randint(2, 5, (1,), generator=generator))
    cols = int(torch.randint(4, 9, (1,), generator=generator))
    y, x = _grid(height, width)
    cell_h, cell_w = height / rows, width / cols
    wy, wx = (y / cell_h).floor().long(), (x / cell_w).floor().long()
    fy, fx = (y % cell_h) / cell_h, (x % cell_w) / cell_w
    frame = float(_uniform(generator, 1, low=0.2, high=0.3))
    window = (fy > frame) & (fy < 1 - frame * 0.6) & (fx > frame) & (fx < 1 - frame)
    glass = palette(generator, rows * cols, saturation=0.3).reshape(rows, cols, 3) * 0.5
    reflections = 0.25 * octave_noise(generator, height, width, coarsest=6)
    blind = _uniform(generator, rows, cols, low=0.0, high=0.8)
    blinded = (fy - frame) / (1 - 1.6 * frame) < blind[wy, wx]
    pane = glass[wy, wx].permute(2, 0, 1) + reflections
    pane = torch.where(blinded[None], 0.8 * pane + 0.35, pane)
    border = window & ~(
        (fy > frame + 0.03) & (fy < 1 - frame * 0.6 - 0.03) & (fx > frame + 0.03) & (fx < 1 - frame - 0.03)
    )
    image = torch.where(window[None], pane, image)
    return torch.where(border[None], torch.full((3, 1, 1), 0.9), image)


_STYLE_FUNCTIONS = {
    "leaves": _leaves_style,
    "tiles": _tiles_style,
    "bricks": _bricks_style,
    "noise": _noise_style,
    "facade": _facade_style,
}


def procedural_texture(generator: torch.Generator, height: int, width: int, style: str = "leaves") -> torch.Tensor:
    """A ``(3, height, width)`` float32 texture in [0, 1] of one of ``STYLES``, every choice from ``generator``."""
    if style not in _STYLE_FUNCTIONS:
        raise ValueError(f"unknown texture style {style!r}; choose one of {STYLES}")
    return _STYLE_FUNCTIONS[style](generator, height, width).clamp(0.0, 1.0).contiguous()


def crop_texture(generator: torch.Generator, photo: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """A random crop of ``photo`` with the aspect ratio ``width/height``, resized to (3, height, width)."""
    ph, pw = photo.shape[1:]
    scale = min(ph / height, pw / width) * float(_uniform(generator, 1, low=0.6, high=1.0))
    ch, cw = max(1, int(height * scale)), max(1, int(width * scale))
    y0 = int(torch.randint(ph - ch + 1, (1,), generator=generator))
    x0 = int(torch.randint(pw - cw + 1, (1,), generator=generator))
    crop = photo[:, y0 : y0 + ch, x0 : x0 + cw]
    return F.interpolate(crop[None], size=(height, width), mode="bilinear", align_corners=False, antialias=True)[0]


def sample_texture(texture: torch.Tensor, uv: torch.Tensor) -> torch.Tensor:
    """Bilinear colours ``(N, 3)`` of ``texture (3,H,W)`` at ``uv (N,2)`` in [0, 1]^2 (clamped at the border)."""
    grid = (uv * 2 - 1).to(texture.dtype)[None, None]
    out = F.grid_sample(texture[None], grid, mode="bilinear", padding_mode="border", align_corners=False)
    return out[0, :, 0].T.contiguous()
