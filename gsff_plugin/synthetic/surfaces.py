"""Analytic surfaces of a synthetic scene: textured rectangles and spheres, with exact ray casting.

Every surface has a front side (rectangles: the normal ``u x v`` normalised; spheres: outward), the side the
cameras see; Gaussians lie on the surface and artefacts that hide behind it go to the back side. Geometry is
float64 torch tensors in world units; texture coordinates ``uv`` in [0, 1]^2 (see ``textures``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace

import torch

from .textures import sample_texture


@dataclass(frozen=True)
class Rect:
    """The rectangle ``origin + a u + b v``, a, b in [0, 1], u orthogonal to v; uv = (a, b); front normal
    along u x v; ``style``: the texture style it gets (see ``layouts.texture_surfaces``)."""

    origin: torch.Tensor
    u: torch.Tensor
    v: torch.Tensor
    style: str
    texture: torch.Tensor | None = None
    gain: float = 1.0

    def __post_init__(self) -> None:
        if abs(float(self.u @ self.v)) > 1e-9 * float(self.u.norm() * self.v.norm()):
            raise ValueError(f"Rect edges must be orthogonal, got u = {self.u.tolist()}, v = {self.v.tolist()}")

    @property
    def normal(self) -> torch.Tensor:
        n = torch.linalg.cross(self.u, self.v)
        return n / n.norm()

    @property
    def area(self) -> float:
        return float(torch.linalg.cross(self.u, self.v).norm())

    @property
    def extent(self) -> tuple[float, float]:
        """World lengths along u and v (the texture's width and height)."""
        return float(self.u.norm()), float(self.v.norm())

    def transformed(self, rotation: torch.Tensor, translation: torch.Tensor) -> Rect:
        return replace(self, origin=rotation @ self.origin + translation, u=rotation @ self.u, v=rotation @ self.v)

    def grid_samples(self, spacing: float, generator: torch.Generator) -> SurfaceSamples:
        """A jittered grid with about one sample per ``spacing^2`` of area (uniform jitter in each cell)."""
        nu = max(1, math.ceil(float(self.u.norm()) / spacing))
        nv = max(1, math.ceil(float(self.v.norm()) / spacing))
        ia, ib = torch.meshgrid(torch.arange(nu), torch.arange(nv), indexing="ij")
        jitter = torch.rand(nu * nv, 2, generator=generator, dtype=torch.float64)
        uv = (torch.stack([ia.reshape(-1), ib.reshape(-1)], 1) + jitter) / torch.tensor([nu, nv], dtype=torch.float64)
        return self.at(uv)

    def random_samples(self, count: int, generator: torch.Generator) -> SurfaceSamples:
        return self.at(torch.rand(count, 2, generator=generator, dtype=torch.float64))

    def at(self, uv: torch.Tensor) -> SurfaceSamples:
        points = self.origin + uv[:, :1] * self.u + uv[:, 1:] * self.v
        n = len(uv)
        tangent = (self.u / self.u.norm()).expand(n, 3)
        colours = sample_texture(self.texture, uv.float()) * self.gain
        lu, lv = self.extent
        edge = torch.minimum(torch.minimum(uv[:, 0], 1 - uv[:, 0]) * lu, torch.minimum(uv[:, 1], 1 - uv[:, 1]) * lv)
        return SurfaceSamples(points, self.normal.expand(n, 3).clone(), tangent.clone(), colours.clamp(0, 1), edge)

    def intersect(self, origins: torch.Tensor, directions: torch.Tensor) -> torch.Tensor:
        """Ray parameter t > 0 of the hit of rays ``origins + t directions`` (both sides), inf where none."""
        # Rays parallel to the plane give t = +-inf or nan, and then fail every test below.
        t = ((self.origin - origins) @ self.normal) / (directions @ self.normal)
        p = origins + t[:, None] * directions - self.origin
        a = p @ (self.u / (self.u @ self.u))
        b = p @ (self.v / (self.v @ self.v))
        hit = (t > 1e-9) & (a >= 0) & (a <= 1) & (b >= 0) & (b <= 1)
        return torch.where(hit, t, torch.full_like(t, math.inf))


@dataclass(frozen=True)
class Sphere:
    """A sphere; uv = (longitude / 2 pi, colatitude / pi) around the world z axis of its own frame."""

    centre: torch.Tensor
    radius: float
    style: str
    texture: torch.Tensor | None = None
    gain: float = 1.0
    frame: torch.Tensor | None = None
    """(3,3) rotation whose columns are the sphere's axes in the world (identity when None)."""

    @property
    def area(self) -> float:
        return 4 * math.pi * self.radius**2

    @property
    def extent(self) -> tuple[float, float]:
        """World lengths along the texture's width (the equator) and height (a meridian)."""
        return 2 * math.pi * self.radius, math.pi * self.radius

    def transformed(self, rotation: torch.Tensor, translation: torch.Tensor) -> Sphere:
        frame = rotation if self.frame is None else rotation @ self.frame
        return replace(self, centre=rotation @ self.centre + translation, frame=frame)

    def grid_samples(self, spacing: float, generator: torch.Generator) -> SurfaceSamples:
        """A jittered Fibonacci lattice with about one sample per ``spacing^2`` of area."""
        count = max(4, math.ceil(self.area / spacing**2))
        i = torch.arange(count, dtype=torch.float64) + torch.rand(count, generator=generator, dtype=torch.float64) * 0.5
        z = 1 - 2 * i / count
        longitude = (i * math.pi * (3 - math.sqrt(5))) % (2 * math.pi)
        return self._at_angles(longitude, torch.arccos(z.clamp(-1, 1)))

    def random_samples(self, count: int, generator: torch.Generator) -> SurfaceSamples:
        longitude = torch.rand(count, generator=generator, dtype=torch.float64) * 2 * math.pi
        z = 1 - 2 * torch.rand(count, generator=generator, dtype=torch.float64)
        return self._at_angles(longitude, torch.arccos(z))

    def _at_angles(self, longitude: torch.Tensor, colatitude: torch.Tensor) -> SurfaceSamples:
        local = torch.stack(
            [
                torch.sin(colatitude) * torch.cos(longitude),
                torch.sin(colatitude) * torch.sin(longitude),
                torch.cos(colatitude),
            ],
            1,
        )
        tangent_local = torch.stack([-torch.sin(longitude), torch.cos(longitude), torch.zeros_like(longitude)], 1)
        frame = torch.eye(3, dtype=torch.float64) if self.frame is None else self.frame
        normals = local @ frame.T
        uv = torch.stack([longitude / (2 * math.pi), colatitude / math.pi], 1)
        colours = sample_texture(self.texture, uv.float()) * self.gain
        edge = torch.full_like(longitude, math.inf)
        return SurfaceSamples(
            self.centre + self.radius * normals, normals, tangent_local @ frame.T, colours.clamp(0, 1), edge
        )

    def intersect(self, origins: torch.Tensor, directions: torch.Tensor) -> torch.Tensor:
        """Ray parameter t > 0 of the first hit (from outside or inside), inf where none."""
        oc = origins - self.centre
        a = (directions * directions).sum(1)
        b = 2 * (oc * directions).sum(1)
        c = (oc * oc).sum(1) - self.radius**2
        disc = b * b - 4 * a * c
        root = torch.sqrt(disc.clamp_min(0))
        near, far = (-b - root) / (2 * a), (-b + root) / (2 * a)
        t = torch.where(near > 1e-9, near, far)
        return torch.where((disc >= 0) & (t > 1e-9), t, torch.full_like(t, math.inf))


Surface = Rect | Sphere


@dataclass
class SurfaceSamples:
    """Points on surfaces: ``points (N,3)`` float64, unit ``normals (N,3)`` (front side), unit ``tangents (N,3)``
    orthogonal to the normals, ``colours (N,3)`` float32 RGB in [0, 1], ``edge_distance (N,)`` float64: the
    distance to the surface's boundary (inf on spheres)."""

    points: torch.Tensor
    normals: torch.Tensor
    tangents: torch.Tensor
    colours: torch.Tensor
    edge_distance: torch.Tensor

    @staticmethod
    def cat(parts: list[SurfaceSamples]) -> SurfaceSamples:
        return SurfaceSamples(*(torch.cat([getattr(p, f.name) for p in parts]) for f in fields(SurfaceSamples)))

    def __len__(self) -> int:
        return len(self.points)


BOX_FACES = ("-x", "+x", "-y", "+y", "top", "bottom")


def box(
    centre: torch.Tensor,
    size: torch.Tensor,
    yaw: float,
    style: str,
    gain: float = 1.0,
    faces: tuple[str, ...] = ("-x", "+x", "-y", "+y", "top"),
) -> list[Rect]:
    """The ``faces`` (names in ``BOX_FACES``, in the box's own axes) of a box, front sides outward, of
    ``size (3,)`` = (length, width, height), its bottom face centred at ``centre`` and turned by ``yaw``
    (radians) about z. Leave out faces nobody sees (the bottom on the floor, a side against a wall)."""
    c, s = math.cos(yaw), math.sin(yaw)
    ex = torch.tensor([c, s, 0.0], dtype=torch.float64) * size[0]
    ey = torch.tensor([-s, c, 0.0], dtype=torch.float64) * size[1]
    ez = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64) * size[2]
    corner = centre - ex / 2 - ey / 2
    # (origin, u, v) with u x v along the outward normal.
    geometry = {
        "-x": (corner, ez, ey),
        "+x": (corner + ex, ey, ez),
        "-y": (corner, ex, ez),
        "+y": (corner + ey, ez, ex),
        "top": (corner + ez, ex, ey),
        "bottom": (corner, ey, ex),
    }
    return [Rect(*geometry[name], style, gain=gain) for name in faces]


def raycast(
    surfaces: list[Surface], origins: torch.Tensor, directions: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Nearest hit of each ray over all surfaces: ``(t (P,), surface index (P,) int64, -1 where none)``.

    ``origins, directions (P,3)`` float64; ``t`` is in units of ``directions`` (pass directions with camera
    z = 1 to get the depth along the optical axis).
    """
    best = torch.full((len(origins),), math.inf, dtype=torch.float64)
    index = torch.full((len(origins),), -1, dtype=torch.int64)
    for i, surface in enumerate(surfaces):
        t = surface.intersect(origins, directions)
        closer = t < best
        best = torch.where(closer, t, best)
        index = torch.where(closer, torch.full_like(index, i), index)
    return best, index


def sample_points(surfaces: list[Surface], count: int, generator: torch.Generator) -> SurfaceSamples:
    """``count`` points drawn uniformly by area over ``surfaces`` (each surface gets its area's share)."""
    areas = torch.tensor([s.area for s in surfaces], dtype=torch.float64)
    counts = torch.bincount(
        torch.multinomial(areas, count, replacement=True, generator=generator), minlength=len(surfaces)
    )
    return SurfaceSamples.cat([s.random_samples(int(k), generator) for s, k in zip(surfaces, counts, strict=True)])


def total_area(surfaces: list[Surface]) -> float:
    return sum(s.area for s in surfaces)
