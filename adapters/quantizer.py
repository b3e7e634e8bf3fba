"""Training a map's descriptor codec with faiss, and a map re-stored in another codec (``gsff_plugin.codec``).

``compress_map(gsff_map, codec, seed)`` trains on the descriptors a ``float16`` map of it stores
(``codec.float16_rows``), so that compressing a float16 map folder and building with that codec give the same
codes. faiss runs as many OpenMP threads as torch (``cli.threads`` sets torch's). A seeded training repeats byte
for byte, whatever the thread count.
"""

from __future__ import annotations

import dataclasses
import time

import faiss
import numpy as np
import torch

from .. import logger
from ..codec import CENTROIDS, FLOAT16, PQ_BYTES, Encoding, check_codec, float16_rows
from ..errors import InvalidConfigError
from ..gsff_map import GSFFMap

ITERATIONS = 25
"""k-means iterations of each sub-quantizer (faiss's default)."""
MIN_PART = 8
"""Sub-vectors narrower than this are zero-padded to it for faiss, which finds nearest centroids many times slower
below 8 dimensions; zeros change no distance and no centroid."""


def train_pq(descriptors: np.ndarray, codec: str, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """``(codes (M, N) uint8, codebooks (N, CENTROIDS, D/N) float16)`` of a product quantizer of ``codec``
    trained on the ``(M, D)`` float32 rows ``descriptors`` (k-means seeded with ``seed``); the codes are chosen
    against the float16 codebooks as stored. InvalidConfigError when D is not a multiple of N or M < CENTROIDS."""
    parts = PQ_BYTES[codec]
    rows = np.ascontiguousarray(descriptors, dtype=np.float32)
    num, dim = rows.shape
    if dim % parts:
        raise InvalidConfigError(f"descriptors {codec}: {dim}-D descriptors do not split into {parts} equal parts; "
                                 f"use one of {', '.join(c for c, n in PQ_BYTES.items() if dim % n == 0) or FLOAT16}")
    if num < CENTROIDS:
        raise InvalidConfigError(f"descriptors {codec}: a map of {num} points is too small to train {CENTROIDS} "
                                 f"centroids per sub-quantizer; use --descriptors {FLOAT16}")
    part, width = dim // parts, max(dim // parts, MIN_PART)
    padded = np.zeros((num, parts, width), dtype=np.float32)
    padded[:, :, :part] = rows.reshape(num, parts, part)
    padded = padded.reshape(num, parts * width)
    faiss.omp_set_num_threads(torch.get_num_threads())
    pq = faiss.ProductQuantizer(parts * width, parts, 8)
    pq.cp.seed = seed
    pq.cp.niter = ITERATIONS
    pq.cp.min_points_per_centroid = 1  # a map trains on the points it has: no warning below faiss's 39 a centroid
    pq.train(padded)
    books = faiss.vector_to_array(pq.centroids).reshape(parts, CENTROIDS, width).astype(np.float16)
    faiss.copy_array_to_vector(books.astype(np.float32).ravel(), pq.centroids)
    return pq.compute_codes(padded), np.ascontiguousarray(books[:, :, :part])


def compress_map(gsff_map: GSFFMap, codec: str, seed: int = 0) -> GSFFMap:
    """``gsff_map`` as a map stored in ``codec``: its descriptors the decoded ones, for a pqN codec its
    ``encoding`` and its positions as stored (float32 offsets from the centre of their bounding box);
    ``stats["descriptor_codec"]``: the codec, its training seconds and the cosine of each descriptor to its decoded
    copy (median, and p10: 90 % of the descriptors keep at least that cosine); ``config["export"]`` names the
    codec."""
    check_codec(codec, "descriptors")
    source = float16_rows(gsff_map.descriptors)
    start = time.perf_counter()
    if codec == FLOAT16:
        encoding, decoded, xyz = None, source, gsff_map.xyz
    else:
        codes, books = train_pq(source, codec, seed)
        xyz = gsff_map.xyz
        centre = (xyz.min(axis=0) + xyz.max(axis=0)) / 2 if len(xyz) else np.zeros(3)
        encoding = Encoding(codec, codes, books, centre)
        decoded, xyz = encoding.decode(), encoding.positions(encoding.offsets(xyz))
    seconds = time.perf_counter() - start
    cosines = np.einsum("ij,ij->i", source, decoded) if len(source) else np.ones(1)
    record = {"codec": codec, "train_seconds": seconds, "seed": seed,
              "cosine_median": float(np.median(cosines)), "cosine_p10": float(np.percentile(cosines, 10))}
    logger.info("descriptors %s: trained in %.2f s, cosine to the stored float16 median %.4f, p10 %.4f", codec,
                seconds, record["cosine_median"], record["cosine_p10"])
    config = {**gsff_map.config, "export": {**gsff_map.config.get("export", {}), "descriptors": codec}}
    return dataclasses.replace(gsff_map, xyz=xyz, descriptors=decoded, encoding=encoding, config=config,
                               stats={**gsff_map.stats, "descriptor_codec": record})
