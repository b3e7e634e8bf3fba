"""Scene geometry: a furnished room (7Scenes-like) or a façade on a square (Cambridge-like), in a z-up frame
with the floor / ground at z = 0, lengths in metres. Textures are attached afterwards (``texture_surfaces``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace

import torch

from ..gaussians import quaternion_to_matrix
from .surfaces import Rect, Sphere, Surface, box
from .textures import STYLES, crop_texture, procedural_texture


@dataclass
class Layout:
    """Untextured surfaces and where cameras may go.

    ``eye_low/eye_high (3,)``: the box camera centres must stay in; ``obstacles (K,4)`` float64 rows
    (x, y, radius, top z): vertical cylinders from the floor a camera must keep out of; ``path_centre (3,)`` and
    ``path_radii (2,)``: the ellipse (room) or the segment half-lengths (façade: x half-width, y depth range)
    the training trajectory follows; ``close_targets``: indices of surfaces worth close-up queries;
    ``free_low/free_high (3,)``: a box of mostly free space (where floaters and haze go).
    """

    kind: str
    surfaces: list[Surface]
    eye_low: torch.Tensor
    eye_high: torch.Tensor
    obstacles: torch.Tensor
    path_centre: torch.Tensor
    path_radii: torch.Tensor
    close_targets: list[int]
    free_low: torch.Tensor
    free_high: torch.Tensor


def _t(*values: float) -> torch.Tensor:
    return torch.tensor(values, dtype=torch.float64)


def _uniform(generator: torch.Generator, low: float, high: float) -> float:
    return low + (high - low) * float(torch.rand(1, generator=generator, dtype=torch.float64))


def _style(generator: torch.Generator, choices: Sequence[str]) -> str:
    return choices[int(torch.randint(len(choices), (1,), generator=generator))]


def _gain(generator: torch.Generator) -> float:
    """A per-surface brightness (lighting differs between walls, floor and objects)."""
    return _uniform(generator, 0.75, 1.1)


def _place_boxes(generator: torch.Generator, count: int, sizes: list[torch.Tensor], propose) -> list[torch.Tensor]:
    """Centres (x, y) for the first ``count`` boxes of ``sizes``, proposed by ``propose(index, size)`` and kept
    clear of each other (stops at the first box that finds no place)."""
    centres: list[torch.Tensor] = []
    for index, size in enumerate(sizes[:count]):
        radius = float(size[:2].norm()) / 2
        for _ in range(50):
            candidate = propose(index, size)
            if all(
                float((candidate - c).norm()) > radius + float(s[:2].norm()) / 2 + 0.05
                for c, s in zip(centres, sizes, strict=False)
            ):
                centres.append(candidate)
                break
        else:
            break
    return centres


def room_layout(
    generator: torch.Generator, extent: tuple[float, float, float], num_boxes: int, num_spheres: int
) -> Layout:
    """A room [0, L] x [0, W] x [0, H] seen from inside: floor, ceiling, four walls, posters on the walls,
    boxes in the corners (and, in rooms of 2.5 m or more, first a table-high one near the centre), spheres on the boxes
    (or on the floor)."""
    length, width, height = extent
    wall_styles = ("leaves", "noise", "tiles", "leaves")
    surfaces: list[Surface] = [
        Rect(_t(0, 0, 0), _t(length, 0, 0), _t(0, width, 0), _style(generator, ("tiles", "leaves")), gain=0.8),
        Rect(_t(0, 0, height), _t(0, width, 0), _t(length, 0, 0), _style(generator, ("noise", "leaves")), gain=0.9),
        Rect(_t(length, 0, 0), _t(-length, 0, 0), _t(0, 0, height), _style(generator, wall_styles), _gain(generator)),
        Rect(_t(0, width, 0), _t(length, 0, 0), _t(0, 0, height), _style(generator, wall_styles), _gain(generator)),
        Rect(_t(0, 0, 0), _t(0, width, 0), _t(0, 0, height), _style(generator, wall_styles), _gain(generator)),
        Rect(
            _t(length, width, 0), _t(0, -width, 0), _t(0, 0, height), _style(generator, wall_styles), _gain(generator)
        ),
    ]
    walls = surfaces[2:6]
    # Posters 1 cm in front of each wall (real photos go there first when given).
    for wall in walls:
        wall_length = float(wall.u.norm())
        w, h = _uniform(generator, 0.25, 0.45) * wall_length, _uniform(generator, 0.25, 0.4) * height
        a = _uniform(generator, 0.05, 0.95 - w / wall_length)
        z = _uniform(generator, 0.35 * height, 0.9 * height - h)
        origin = wall.origin + a * wall.u + _t(0, 0, z) + 0.01 * wall.normal
        surfaces.append(Rect(origin, wall.u / wall_length * w, _t(0, 0, h), "poster", gain=_gain(generator)))

    scale = min(length, width) / 3.0
    radii = _t(0.35 * length, 0.35 * width)
    sizes = [
        _t(
            _uniform(generator, 0.3, 0.7) * scale,
            _uniform(generator, 0.3, 0.6) * scale,
            _uniform(generator, 0.35, 0.9) * scale,
        )
        for _ in range(num_boxes)
    ]
    # In a room of 2.5 m or more the first box is a table-high stand near the centre, in view of the cameras
    # looking across the room (in a smaller one it would hide most of the floor).
    central = min(length, width) >= 2.5
    if central and sizes:
        sizes[0][2] = _uniform(generator, 0.75, 1.0)

    first_corner = int(torch.randint(4, (1,), generator=generator))

    def propose(index: int, size: torch.Tensor) -> torch.Tensor:
        if central and index == 0:  # near the centre, well inside the camera ellipse
            return (
                _t(length / 2, width / 2)
                + (torch.rand(2, generator=generator, dtype=torch.float64) - 0.5) * 0.1 * scale
            )
        # In a corner, clear of the walls by 5-15 cm.
        corner = (first_corner + index - int(central)) % 4
        gap = float(size[:2].norm()) / 2 + _uniform(generator, 0.05, 0.15)
        x = gap if corner in (0, 3) else length - gap
        y = gap if corner in (0, 1) else width - gap
        return _t(x, y)

    centres = _place_boxes(generator, num_boxes, sizes, propose)
    obstacles = []
    for centre, size in zip(centres, sizes, strict=False):
        yaw = _uniform(generator, -0.4, 0.4)
        surfaces += box(
            torch.cat([centre, _t(0)]), size, yaw, _style(generator, ("leaves", "noise", "tiles")), _gain(generator)
        )
        obstacles.append(torch.cat([centre, _t(float(size[:2].norm()) / 2, float(size[2]))]))
    for i in range(num_spheres):
        radius = _uniform(generator, 0.1, 0.2) * scale
        if i < len(centres):
            base = torch.cat([centres[i], _t(float(sizes[i][2]))])
        else:
            base = torch.cat([propose(i + 1, _t(2 * radius, 2 * radius, 0)), _t(0)])
            obstacles.append(torch.cat([base[:2], _t(radius, 2 * radius)]))
        surfaces.append(
            Sphere(base + _t(0, 0, radius), radius, _style(generator, ("leaves", "noise")), gain=_gain(generator))
        )
    close = [2, 3, 4, 5] + list(range(6 + len(walls), len(surfaces)))
    margin = 0.25
    return Layout(
        kind="room",
        surfaces=surfaces,
        eye_low=_t(margin, margin, 0.5),
        eye_high=_t(length - margin, width - margin, height - margin),
        obstacles=torch.stack(obstacles) if obstacles else torch.zeros(0, 4, dtype=torch.float64),
        path_centre=_t(length / 2, width / 2, 0.55 * height),
        path_radii=radii,
        close_targets=close,
        free_low=_t(0.1, 0.1, 0.1),
        free_high=_t(length - 0.1, width - 0.1, height - 0.1),
    )


def facade_layout(
    generator: torch.Generator, extent: tuple[float, float, float], num_boxes: int, num_spheres: int
) -> Layout:
    """A façade on the plane y = 0 (front side towards -y) with pilasters, a cornice and an entrance block,
    two side buildings, a paved square in front (y < 0), kiosks / benches and bushes near the façade."""
    width, height, depth = extent
    half = width / 2
    side_length, side_height = 0.6 * depth, 0.7 * height
    surfaces: list[Surface] = [
        Rect(_t(-half - 2, -depth, 0), _t(width + 4, 0, 0), _t(0, depth, 0), "tiles", gain=0.85),
        Rect(_t(-half - 2, 0, 0), _t(width + 4, 0, 0), _t(0, 0, height), "facade", gain=_gain(generator)),
        Rect(_t(-half - 2, -side_length, 0), _t(0, side_length, 0), _t(0, 0, side_height), "facade", _gain(generator)),
        Rect(_t(half + 2, 0, 0), _t(0, -side_length, 0), _t(0, 0, side_height), "facade", _gain(generator)),
    ]
    stone = _style(generator, ("bricks", "leaves"))
    count = max(2, round(width / 7))
    for i in range(count + 1):
        x = -half + 0.6 + i * (width - 1.2) / count
        surfaces += box(_t(x, -0.3, 0), _t(1.0, 0.6, height - 1.2), 0.0, stone, _gain(generator), ("-x", "+x", "-y"))
    cornice_faces = ("-x", "+x", "-y", "top", "bottom")
    surfaces += box(_t(0, -0.45, height - 1.2), _t(width, 0.9, 0.7), 0.0, stone, _gain(generator), cornice_faces)
    entrance = _style(generator, ("leaves", "noise"))
    surfaces += box(
        _t(0, -1.2, 0), _t(0.2 * width, 2.4, 0.3 * height), 0.0, entrance, _gain(generator), ("-x", "+x", "-y", "top")
    )
    sizes = [
        _t(_uniform(generator, 1.5, 3.5), _uniform(generator, 0.6, 2.0), _uniform(generator, 0.6, 2.8))
        for _ in range(num_boxes)
    ]

    def propose(index: int, size: torch.Tensor) -> torch.Tensor:
        return _t(_uniform(generator, -half + 2, half - 2), _uniform(generator, -8.0, -3.5))

    centres = _place_boxes(generator, num_boxes + num_spheres, sizes + [_t(3.0, 3.0, 0)] * num_spheres, propose)
    obstacles = []
    for centre, size in zip(centres[:num_boxes], sizes, strict=False):
        surfaces += box(
            torch.cat([centre, _t(0)]),
            size,
            _uniform(generator, -0.5, 0.5),
            _style(generator, ("leaves", "noise", "bricks")),
            _gain(generator),
        )
        obstacles.append(torch.cat([centre, _t(float(size[:2].norm()) / 2, float(size[2]))]))
    for centre in centres[num_boxes:]:
        radius = _uniform(generator, 0.7, 1.4)
        surfaces.append(Sphere(torch.cat([centre, _t(radius * 0.8)]), radius, "leaves", gain=_gain(generator)))
        obstacles.append(torch.cat([centre, _t(radius, 1.8 * radius)]))
    return Layout(
        kind="facade",
        surfaces=surfaces,
        eye_low=_t(-half, -depth, 0.8),
        eye_high=_t(half, -2.5, 0.3 * height),
        obstacles=torch.stack(obstacles) if obstacles else torch.zeros(0, 4, dtype=torch.float64),
        path_centre=_t(0.0, -0.55 * depth, 1.7),
        path_radii=_t(0.35 * width, 0.2 * depth),
        close_targets=[1] + list(range(4, len(surfaces))),
        free_low=_t(-half, -0.8 * depth, 0.2),
        free_high=_t(half, -1.5, height),
    )


LAYOUTS = {"room": room_layout, "facade": facade_layout}


def texture_surfaces(
    surfaces: list[Surface],
    texel: float,
    generator: torch.Generator,
    photos: Sequence[torch.Tensor] = (),
    max_texels: int = 1024,
) -> list[Surface]:
    """Attach a texture to each surface: about one texel per ``texel`` metres (at most ``max_texels`` per
    edge), procedural in the surface's style; "poster" surfaces (and every third other surface, when
    ``photos`` are given) get a random crop of a photo."""
    out = []
    for i, surface in enumerate(surfaces):
        length_u, length_v = surface.extent
        scale = min(1.0, max_texels / (max(length_u, length_v) / texel))
        w = max(8, round(length_u / texel * scale))
        h = max(8, round(length_v / texel * scale))
        if photos and (surface.style == "poster" or i % 3 == 0):
            texture = crop_texture(generator, photos[int(torch.randint(len(photos), (1,), generator=generator))], h, w)
        else:
            style = surface.style if surface.style in STYLES else _style(generator, ("leaves", "noise"))
            texture = procedural_texture(generator, h, w, style)
        out.append(replace(surface, texture=texture))
    return out


def random_frame(generator: torch.Generator, scale: float) -> tuple[torch.Tensor, torch.Tensor]:
    """A random rotation (3,3) and translation (3,) (about ``scale`` metres) from the layout's frame to the world."""
    rotation = quaternion_to_matrix(torch.randn(1, 4, generator=generator, dtype=torch.float64))[0]
    translation = (torch.rand(3, generator=generator, dtype=torch.float64) * 2 - 1) * scale
    return rotation, translation
