"""Named settings of synthetic scenes: ``indoor`` (a 7Scenes-like room), ``outdoor`` (a Cambridge-like
façade), ``tiny`` (a small room for unit tests) and ``demo`` (that room at 640x480 with 100k Gaussians, for
``gsff demo``). Lengths in metres, sizes in pixels."""

from __future__ import annotations

from dataclasses import dataclass, field, replace

from ..errors import InvalidConfigError


@dataclass(frozen=True)
class ArtefactConfig:
    """How many training artefacts to add, as fractions of the surface Gaussians, and their sizes.

    ``large``: big flattened blobs under the surfaces; ``needles``: elongated Gaussians along the surfaces;
    ``duplicates``: jittered copies of surface Gaussians; ``floaters``: small Gaussians in free space;
    ``haze``: large, nearly transparent Gaussians in free space. Sizes are standard deviations: ``large`` and
    ``needles`` in multiples of the surface spacing, ``floater_size`` and ``haze_size`` in metres.
    """

    large: float = 0.01
    needles: float = 0.01
    duplicates: float = 0.05
    floaters: float = 0.003
    haze: float = 0.001
    large_size: tuple[float, float] = (2.0, 6.0)
    needle_length: tuple[float, float] = (2.0, 6.0)
    floater_size: tuple[float, float] = (0.005, 0.03)
    haze_size: tuple[float, float] = (0.08, 0.25)


NO_ARTEFACTS = ArtefactConfig(large=0.0, needles=0.0, duplicates=0.0, floaters=0.0, haze=0.0)


@dataclass(frozen=True)
class Preset:
    """Everything ``make_scene`` needs besides the seed.

    ``layout``: "room" or "facade"; ``extent``: room (length x, width y, height z) or façade (width, height,
    depth of the square in front of it); ``num_gaussians``: surface Gaussians (artefacts come on top);
    ``hfov_deg``: horizontal field of view of every camera; ``num_points3d``: points sampled on the surfaces
    for the COLMAP model; ``query_noise``: std of additive pixel noise (0-1 scale); ``query_blur``: max std
    of the Gaussian blur (pixels); ``query_exposure``: range of the exposure gain; ``background``: RGB where
    no surface is seen (the sky outdoors); ``random_frame``: put the scene in a random rigid world frame (as
    a COLMAP reconstruction is) instead of z-up axis-aligned.
    """

    name: str
    layout: str
    extent: tuple[float, float, float]
    num_gaussians: int
    width: int
    height: int
    hfov_deg: float
    num_train: int
    num_query: int
    num_points3d: int
    num_boxes: int
    num_spheres: int
    artefacts: ArtefactConfig = field(default_factory=ArtefactConfig)
    query_noise: float = 0.01
    query_blur: float = 0.8
    query_exposure: tuple[float, float] = (0.8, 1.2)
    background: tuple[float, float, float] = (0.0, 0.0, 0.0)
    random_frame: bool = True
    sh_degree: int = 0

    def with_overrides(
        self,
        num_train: int | None = None,
        num_query: int | None = None,
        size: tuple[int, int] | None = None,
        num_gaussians: int | None = None,
    ) -> Preset:
        """A copy with the given counts or image size (width, height) replaced; checks them."""
        changes: dict = {}
        minimum = {"num_train": 2, "num_query": 1, "num_gaussians": 1}  # a COLMAP model needs two views
        for name, value in (("num_train", num_train), ("num_query", num_query), ("num_gaussians", num_gaussians)):
            if value is not None:
                if int(value) < minimum[name]:
                    raise InvalidConfigError(f"{name} must be >= {minimum[name]}, got {value}")
                changes[name] = int(value)
        if size is not None:
            width, height = (int(s) for s in size)
            if width < 16 or height < 16:
                raise InvalidConfigError(f"size must be at least 16 x 16 pixels, got {width} x {height}")
            changes.update(width=width, height=height)
        return replace(self, **changes)


TINY = Preset(  # a small room for unit tests; the demo preset is it at 640x480
    name="tiny",
    layout="room",
    extent=(2.4, 2.0, 2.1),
    num_gaussians=36_000,
    width=320,
    height=240,
    hfov_deg=62.0,
    num_train=12,
    num_query=4,
    num_points3d=3000,
    num_boxes=2,
    num_spheres=1,
)


PRESETS: dict[str, Preset] = {
    "tiny": TINY,
    "demo": replace(TINY, name="demo", num_gaussians=100_000, width=640, height=480),
    "indoor": Preset(
        name="indoor",
        layout="room",
        extent=(4.0, 3.0, 2.5),
        num_gaussians=400_000,
        width=640,
        height=480,
        hfov_deg=62.0,
        num_train=100,
        num_query=30,
        num_points3d=20_000,
        num_boxes=4,
        num_spheres=2,
    ),
    "outdoor": Preset(
        name="outdoor",
        layout="facade",
        extent=(32.0, 16.0, 30.0),
        num_gaussians=400_000,
        width=640,
        height=360,
        hfov_deg=64.0,
        num_train=100,
        num_query=30,
        num_points3d=20_000,
        num_boxes=6,
        num_spheres=4,
        artefacts=ArtefactConfig(floater_size=(0.05, 0.3), haze_size=(0.8, 2.5)),
        background=(0.62, 0.72, 0.86),
    ),
}


def get_preset(name: str) -> Preset:
    """The preset called ``name``; raises InvalidConfigError listing the known names."""
    if name not in PRESETS:
        raise InvalidConfigError(f"unknown synthetic preset {name!r}; choose one of {sorted(PRESETS)}")
    return PRESETS[name]
