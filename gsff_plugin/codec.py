"""How a map's descriptors and positions are stored: the descriptor codecs and their decoding (numpy only).

Codecs (``CODECS``), named after what they store per descriptor:
- ``float16``: the descriptor's D components as float16 (2 D bytes), positions as float64 (the default layout).
- ``pqN`` (``pq32``, ``pq16``, ``pq8``): a product quantizer of N sub-quantizers with 256 centroids each, one
  byte per sub-quantizer (N bytes); its codebooks are stored with the codes, as float16, and positions as float32
  offsets from a float64 origin (``Encoding``).

Decoded descriptors are re-normalised rows (``unit_rows``): whatever the codec, a map's consumers (matching, the
dense refinement) see float32 L2-normalised rows. The training (faiss) lives in ``adapters.quantizer``; the file
layout in ``adapters.descriptors_file``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import MapFormatError

FLOAT16 = "float16"
PQ_BYTES = {"pq32": 32, "pq16": 16, "pq8": 8}
"""Product-quantizer codecs and their bytes (sub-quantizers) per descriptor."""
CODECS = (FLOAT16, *PQ_BYTES)
CENTROIDS = 256
"""Centroids per sub-quantizer: a code is one uint8 per sub-quantizer."""


def check_codec(name: str, what: str = "codec") -> str:
    """``name`` if it is one of ``CODECS``, else MapFormatError naming them."""
    if name not in CODECS:
        raise MapFormatError(f"{what} {name!r} is unknown; use one of {', '.join(CODECS)}")
    return name


def unit_rows(descriptors: np.ndarray) -> np.ndarray:
    """``(M, D)`` rows as float32, each divided by its L2 norm (rows of norm 0 stay 0)."""
    rows = np.asarray(descriptors).astype(np.float32)
    if rows.ndim == 2 and len(rows):
        rows /= np.maximum(np.linalg.norm(rows, axis=1, keepdims=True), 1e-12)
    return rows


def float16_rows(descriptors: np.ndarray) -> np.ndarray:
    """The float32 unit rows a ``float16`` map gives back for ``descriptors``: rounded to float16, re-normalised."""
    return unit_rows(np.asarray(descriptors, dtype=np.float32).astype(np.float16))


@dataclass(frozen=True, eq=False)
class Encoding:
    """A map's points in a product-quantizer codec, as stored.

    ``codec``: a ``PQ_BYTES`` name; ``codes (M, N) uint8``: per point, its centroid in each of the N sub-quantizers;
    ``codebooks (N, CENTROIDS, D / N) float16``: sub-quantizer j's centroids over descriptor components
    ``j D/N .. (j+1) D/N``; ``origin (3,) float64``: positions are stored as float32 offsets from it.
    A mismatch between them raises MapFormatError.
    """

    codec: str
    codes: np.ndarray
    codebooks: np.ndarray
    origin: np.ndarray

    def __post_init__(self) -> None:
        check_codec(self.codec)
        if self.codec not in PQ_BYTES:
            raise MapFormatError(f"codec {self.codec!r} has no codes; an Encoding holds a pqN codec")
        codes, codebooks = np.asarray(self.codes), np.asarray(self.codebooks)
        parts = PQ_BYTES[self.codec]
        if codes.dtype != np.uint8 or codes.ndim != 2 or codes.shape[1] != parts:
            raise MapFormatError(f"codes: {codes.dtype} {codes.shape}, codec {self.codec} needs (M, {parts}) uint8")
        if codebooks.ndim != 3 or codebooks.shape[:2] != (parts, CENTROIDS) or codebooks.shape[2] == 0:
            raise MapFormatError(f"codebooks: shape {codebooks.shape} do not fit codes of codec {self.codec}: "
                                 f"expected ({parts}, {CENTROIDS}, D/{parts})")
        if not np.isfinite(codebooks).all():
            raise MapFormatError("codebooks: hold non-finite values")
        origin = np.asarray(self.origin, dtype=np.float64)
        if origin.shape != (3,) or not np.isfinite(origin).all():
            raise MapFormatError(f"origin: {origin.tolist()}, expected 3 finite coordinates")
        object.__setattr__(self, "codes", np.ascontiguousarray(codes))
        object.__setattr__(self, "codebooks", np.ascontiguousarray(codebooks, dtype=np.float16))
        object.__setattr__(self, "origin", origin)

    def __len__(self) -> int:
        return len(self.codes)

    @property
    def dim(self) -> int:
        """D, the decoded descriptors' dimension."""
        return int(self.codebooks.shape[0] * self.codebooks.shape[2])

    def decode(self) -> np.ndarray:
        """``(M, D)`` float32 unit rows: each point's centroids side by side, re-normalised."""
        books = self.codebooks.astype(np.float32)
        parts = np.arange(books.shape[0])
        return unit_rows(books[parts, self.codes].reshape(len(self.codes), self.dim))

    def positions(self, offsets: np.ndarray) -> np.ndarray:
        """``(M, 3)`` float64 positions of stored float32 ``offsets``."""
        return self.origin + np.asarray(offsets, dtype=np.float32).astype(np.float64)

    def offsets(self, xyz: np.ndarray) -> np.ndarray:
        """``(M, 3)`` float32 offsets from the origin that store the positions ``xyz``."""
        return (np.asarray(xyz, dtype=np.float64) - self.origin).astype(np.float32)

    def stored_bytes(self) -> int:
        """Bytes of what localization loads: codes, codebooks, float32 offsets and the origin."""
        return self.codes.nbytes + self.codebooks.nbytes + 12 * len(self) + self.origin.nbytes
