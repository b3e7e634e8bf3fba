"""The export stage's settings: how the map folder stores what localization loads (``adapters.map_io``)."""

from __future__ import annotations

from dataclasses import dataclass, field

from ..codec import CODECS, FLOAT16
from ..settings import check_choice, check_integers


@dataclass(frozen=True)
class ExportSettings:
    """The map folder's storage of the map points (``codec``: the choices and what each stores) and how many views
    of each point's track the hloc export (``sparse/``, ``features.h5``) keeps."""

    descriptors: str = field(default=FLOAT16, metadata={
        "help": "descriptor codec of descriptors.h5: float16 (2 bytes per component) or pqN (a product quantizer "
                "of N bytes per descriptor, trained on the map's own descriptors with select.seed)",
        "choices": CODECS})
    track_views: int = field(default=0, metadata={
        "help": "views kept per map point in sparse/ and features.h5 (hloc's localize_sfm reads them; gsff localize "
                "does not): the N of its largest weights; 0: every view that sees it"})

    def __post_init__(self) -> None:
        check_choice(self, "descriptors", CODECS)
        check_integers(self, {"track_views": 0})
