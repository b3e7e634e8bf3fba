"""A map's coarse quantizer: the inverted lists of the approximate matcher (``adapters.inverted_index``).

``centroids (L, D) float32`` are the lists' centres (k-means on the map's unit descriptors, inner product);
``lists (M,) int32`` names each map point's list. Stored in ``descriptors.h5`` beside the descriptors
(``adapters.descriptors_file``); a mismatch raises MapFormatError.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import MapFormatError


@dataclass(frozen=True, eq=False)
class CoarseQuantizer:
    """``centroids (L, D) float32`` and each point's list ``lists (M,) int32`` in ``0 .. L-1``."""

    centroids: np.ndarray
    lists: np.ndarray

    def __post_init__(self) -> None:
        centroids, lists = np.asarray(self.centroids), np.asarray(self.lists)
        if centroids.ndim != 2 or len(centroids) == 0 or centroids.shape[1] == 0:
            raise MapFormatError(f"inverted-file index: centroids of shape {centroids.shape}, expected (L, D)")
        if not np.isfinite(centroids).all():
            raise MapFormatError("inverted-file index: centroids hold non-finite values")
        if lists.ndim != 1 or not np.issubdtype(lists.dtype, np.integer):
            raise MapFormatError(f"inverted-file index: lists {lists.dtype} {lists.shape}, expected (M,) integers")
        if len(lists) and (lists.min() < 0 or lists.max() >= len(centroids)):
            raise MapFormatError(f"inverted-file index: list numbers {lists.min()}..{lists.max()} outside the "
                                 f"{len(centroids)} lists")
        object.__setattr__(self, "centroids", np.ascontiguousarray(centroids, dtype=np.float32))
        object.__setattr__(self, "lists", np.ascontiguousarray(lists, dtype=np.int32))

    def __len__(self) -> int:
        """L, the number of lists."""
        return int(self.centroids.shape[0])

    @property
    def dim(self) -> int:
        return int(self.centroids.shape[1])


MATCHERS = ("exact", "ivf", "auto")
"""The localizer's matchers: brute force, the inverted-file index, or by map (``AUTO_MIN_POINTS``)."""
AUTO_MIN_POINTS = 150_000
"""``auto`` matches with the inverted-file index a map of at least this many points that stores one, else exactly
(where the two cross over on a CPU: docs/THROUGHPUT.md, "Matching large maps")."""


def uses_index(num_points: int, has_index: bool, matcher: str) -> bool:
    """Whether ``matcher`` (``MATCHERS``) matches a map of ``num_points`` (storing an index or not) by its index."""
    return matcher == "ivf" or (matcher == "auto" and has_index and num_points >= AUTO_MIN_POINTS)
