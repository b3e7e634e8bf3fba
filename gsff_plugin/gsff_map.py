"""The in-memory localization map: 3D points with descriptors, their tracks into the training views, metadata.

Arrays are numpy (torch tensors are accepted and converted). Pixel coordinates are COLMAP's: the centre of
pixel (x, y) is (x + 0.5, y + 0.5). Poses are world-to-camera. The map is treated as immutable once made.
Files: ``gsff_plugin.adapters.map_io`` writes (``write_map``) and reads (``read_map``) the map folder.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from .codec import FLOAT16, Encoding
from .errors import MapFormatError
from .query.coarse import CoarseQuantizer
from .query.match import MapDescriptors, prepare_map
from .views import View

DESCRIPTOR_BYTES_ON_DISK = 2
"""Descriptors of a map without an ``encoding`` are stored as float16."""


def _array(value, dtype, name: str, shape: tuple) -> np.ndarray:
    """``value`` as a C-contiguous numpy array of ``dtype`` with shape ``shape`` (None = any size)."""
    if isinstance(value, torch.Tensor):
        value = value.detach().cpu().numpy()
    array = np.ascontiguousarray(value, dtype=dtype)
    if array.ndim != len(shape) or any(
        s is not None and s != a for s, a in zip(shape, array.shape, strict=True)
    ):
        wanted = "(" + ", ".join("*" if s is None else str(s) for s in shape) + ")"
        raise MapFormatError(f"GSFFMap.{name}: shape {array.shape}, expected {wanted}")
    return array


@dataclass(frozen=True, eq=False)
class Observations:
    """Per map point, the training views that see it: CSR over the map's points.

    Entries ``offsets[m]:offsets[m+1]`` belong to point row ``m``, sorted by view, one per (point, view).
    ``view_ids (E,) int64`` index ``GSFFMap.views``; ``pixels_xy (E,2) float64`` the argmax pixel in that view
    (COLMAP convention, at the working resolution); ``weights (E,) float32`` the max composition weight there.
    """

    offsets: np.ndarray
    view_ids: np.ndarray
    pixels_xy: np.ndarray
    weights: np.ndarray

    def __post_init__(self) -> None:
        offsets = _array(self.offsets, np.int64, "observations.offsets", (None,))
        num = int(offsets[-1]) if len(offsets) else -1
        if len(offsets) == 0 or offsets[0] != 0 or np.any(np.diff(offsets) < 0):
            raise MapFormatError(
                "GSFFMap.observations.offsets: must start at 0 and never decrease (CSR offsets)"
            )
        object.__setattr__(self, "offsets", offsets)
        object.__setattr__(self, "view_ids", _array(self.view_ids, np.int64, "observations.view_ids", (num,)))
        object.__setattr__(
            self, "pixels_xy", _array(self.pixels_xy, np.float64, "observations.pixels_xy", (num, 2))
        )
        object.__setattr__(self, "weights", _array(self.weights, np.float32, "observations.weights", (num,)))
        rows = self.point_rows
        if np.any((np.diff(self.view_ids) <= 0) & (np.diff(rows) == 0)):
            raise MapFormatError(
                "GSFFMap.observations: view ids must increase strictly within each point "
                "(one entry per view, sorted by view)"
            )

    @classmethod
    def from_flat_pixels(cls, offsets, view_ids, pixels, weights, view_widths) -> Observations:
        """From flat pixel indices ``y * width + x`` (``aggregation.WeightSets``) and each view's width."""
        view_ids = _array(view_ids, np.int64, "observations.view_ids", (None,))
        pixels = _array(pixels, np.int64, "observations.pixels", (len(view_ids),))
        widths = np.asarray(view_widths, dtype=np.int64)[view_ids]
        pixels_xy = np.stack([pixels % widths, pixels // widths], axis=1) + 0.5
        return cls(offsets, view_ids, pixels_xy, weights)

    @property
    def counts(self) -> np.ndarray:
        """(M,) number of views per point (|W_n|)."""
        return np.diff(self.offsets)

    @property
    def point_rows(self) -> np.ndarray:
        """(E,) the map row of each entry."""
        return np.repeat(np.arange(len(self.offsets) - 1), self.counts)

    def __len__(self) -> int:
        return len(self.view_ids)

    def strongest(self, views_per_point: int) -> Observations:
        """Each point's ``views_per_point`` entries of the largest weights (equal weights: the lower view id
        first), still sorted by view within the point; a point with fewer keeps all of them."""
        rows = self.point_rows
        by_weight = np.lexsort((self.view_ids, -self.weights, rows))
        rank = np.empty(len(self), dtype=np.int64)
        rank[by_weight] = np.arange(len(self)) - np.repeat(self.offsets[:-1], self.counts)
        keep = np.flatnonzero(rank < views_per_point)
        counts = np.bincount(rows[keep], minlength=len(self.offsets) - 1)
        return Observations(np.concatenate([[0], np.cumsum(counts)]), self.view_ids[keep], self.pixels_xy[keep],
                            self.weights[keep])


@dataclass(frozen=True, eq=False, kw_only=True)
class GSFFMap:
    """M map points; every per-point array has M rows in the same order.

    - ``point_ids (M,) int64``: unique positive ids (the exported COLMAP point3D ids); 1..M if omitted.
    - ``xyz (M,3) float64``: positions in the COLMAP world frame.
    - ``descriptors (M,D) float32``: L2-normalised rows from the extractor named ``extractor``.
    - ``scores (M,) float32``: psi (mean informative weight; 0 if omitted); ``parent_ids (M,) int64``: the
      Gaussian each split child came from, -1 for un-split maps; ``rgb (M,3) uint8``: colour (0 if omitted).
    - ``max_size``: longest edge in pixels of the working resolution of features, views and PnP.
    - ``views``: the training views (working resolution); ``observations``: the tracks into them, or None for
      a map without tracks (localization needs none).
    - ``encoding``: how the points are stored when the codec is a product quantizer (``codec.Encoding``: codes,
      codebooks, the positions' origin; then ``descriptors`` are its decoded rows and ``xyz`` its stored
      positions), or None for the ``float16`` codec.
    - ``coarse``: the inverted lists of the approximate matcher (``query.coarse.CoarseQuantizer``), or None.
    - ``config``, ``stats``: JSON-able build configuration and statistics (saved to ``build.json``).
    """

    xyz: np.ndarray
    descriptors: np.ndarray
    extractor: str
    max_size: int
    point_ids: np.ndarray | None = None
    scores: np.ndarray | None = None
    parent_ids: np.ndarray | None = None
    rgb: np.ndarray | None = None
    views: list[View] = field(default_factory=list)
    observations: Observations | None = None
    encoding: Encoding | None = None
    coarse: CoarseQuantizer | None = None
    config: dict = field(default_factory=dict)
    stats: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        def put(name, value):
            object.__setattr__(self, name, value)

        xyz = _array(self.xyz, np.float64, "xyz", (None, 3))
        num = len(xyz)
        descriptors = _array(self.descriptors, np.float32, "descriptors", (num, None))
        put("xyz", xyz)
        put("descriptors", descriptors)
        defaults = {
            "point_ids": np.arange(1, num + 1),
            "scores": np.zeros(num),
            "parent_ids": np.full(num, -1),
            "rgb": np.zeros((num, 3)),
        }
        for name, dtype, shape in [
            ("point_ids", np.int64, (num,)),
            ("scores", np.float32, (num,)),
            ("parent_ids", np.int64, (num,)),
            ("rgb", np.uint8, (num, 3)),
        ]:
            value = getattr(self, name)
            if (
                name == "rgb"
                and value is not None
                and np.any((np.asarray(value) < 0) | (np.asarray(value) > 255))
            ):
                raise MapFormatError("GSFFMap.rgb: values must lie in 0..255 (uint8 colours)")
            put(name, _array(defaults[name] if value is None else value, dtype, name, shape))
        put("views", list(self.views))
        put("max_size", int(self.max_size))
        put("_descriptor_cache", {})
        self._validate()

    def _validate(self) -> None:
        if not isinstance(self.extractor, str) or not self.extractor:
            raise MapFormatError("GSFFMap.extractor: must name the feature extractor (e.g. 'aliked-n16')")
        if self.max_size <= 0:
            raise MapFormatError(f"GSFFMap.max_size: {self.max_size}, must be a positive number of pixels")
        if not np.isfinite(self.xyz).all() or not np.isfinite(self.descriptors).all():
            raise MapFormatError("GSFFMap.xyz / descriptors: hold non-finite values")
        if self.descriptor_dim == 0 and len(self):
            raise MapFormatError("GSFFMap.descriptors: zero-length descriptors")
        norms = np.linalg.norm(self.descriptors, axis=1)
        if np.any(np.abs(norms - 1.0) > 1e-3):
            raise MapFormatError("GSFFMap.descriptors: rows must be L2-normalised (divide each by its norm)")
        if np.any(self.point_ids <= 0) or len(np.unique(self.point_ids)) != len(self):
            raise MapFormatError("GSFFMap.point_ids: must be unique positive integers (COLMAP point3D ids)")
        if np.any(self.parent_ids < -1):
            raise MapFormatError("GSFFMap.parent_ids: must be a Gaussian index or -1")
        names = [view.name for view in self.views]
        if len(set(names)) != len(names):
            raise MapFormatError("GSFFMap.views: view names must be unique")
        if self.encoding is not None and (len(self.encoding) != len(self) or self.encoding.dim != self.descriptor_dim):
            raise MapFormatError(
                f"GSFFMap.encoding: codes of {len(self.encoding)} points of {self.encoding.dim}-D descriptors, the "
                f"map has {len(self)} points of {self.descriptor_dim}-D descriptors"
            )
        if self.coarse is not None and (len(self.coarse.lists) != len(self) or self.coarse.dim != self.descriptor_dim):
            raise MapFormatError(
                f"GSFFMap.coarse: an inverted-file index of {len(self.coarse.lists)} points of {self.coarse.dim}-D "
                f"centroids, the map has {len(self)} points of {self.descriptor_dim}-D descriptors"
            )
        obs = self.observations
        if obs is None:
            return
        if len(obs.offsets) != len(self) + 1:
            raise MapFormatError(
                f"GSFFMap.observations: {len(obs.offsets) - 1} points, the map has {len(self)}"
            )
        if len(obs) and (obs.view_ids.min() < 0 or obs.view_ids.max() >= len(self.views)):
            raise MapFormatError(f"GSFFMap.observations.view_ids: must index the {len(self.views)} views")
        sizes = np.array([(view.width, view.height) for view in self.views], dtype=np.float64).reshape(-1, 2)
        if np.any(obs.pixels_xy < 0) or np.any(obs.pixels_xy > sizes[obs.view_ids]):
            raise MapFormatError(
                "GSFFMap.observations.pixels_xy: must lie inside their view (COLMAP convention)"
            )

    def __len__(self) -> int:
        return int(self.xyz.shape[0])

    @property
    def descriptor_dim(self) -> int:
        return int(self.descriptors.shape[1])

    @property
    def codec(self) -> str:
        """The codec the descriptors are stored in (``codec.CODECS``)."""
        return FLOAT16 if self.encoding is None else self.encoding.codec

    def size_mb(self) -> float:
        """MB (10^6 bytes) of what localization needs, as stored in the map's codec: positions and descriptors
        (``float16``: xyz float64 + descriptors float16; pqN: ``Encoding.stored_bytes``)."""
        if self.encoding is not None:
            return self.encoding.stored_bytes() / 1e6
        return (self.xyz.nbytes + len(self) * self.descriptor_dim * DESCRIPTOR_BYTES_ON_DISK) / 1e6

    def descriptors_on(self, device: str | torch.device = "cpu") -> MapDescriptors:
        """The descriptors prepared for matching on ``device`` (``matching.prepare_map``), cached per device:
        many queries against one map pay the preparation once."""
        key = str(torch.device(device))
        cache = self._descriptor_cache
        if key not in cache:
            cache[key] = prepare_map(torch.from_numpy(self.descriptors).to(device))
        return cache[key]
