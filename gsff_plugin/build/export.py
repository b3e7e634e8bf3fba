"""The export stage's settings: how the map folder stores what localization loads (``adapters.map_io``)."""

from __future__ import annotations

from dataclasses import dataclass, field

from ..codec import CODECS, FLOAT16
from ..settings import check_choice


@dataclass(frozen=True)
class ExportSettings:
    """The map folder's storage of the map points (``codec``: the choices and what each stores)."""

    descriptors: str = field(default=FLOAT16, metadata={
        "help": "descriptor codec of descriptors.h5: float16 (2 bytes per component) or pqN (a product quantizer "
                "of N bytes per descriptor, trained on the map's own descriptors with select.seed)",
        "choices": CODECS})

    def __post_init__(self) -> None:
        check_choice(self, "descriptors", CODECS)
