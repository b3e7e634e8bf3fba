"""The approximate matcher of large maps: faiss's inverted-file index over the map's descriptors, re-ranked exactly.

``train_coarse`` trains the coarse quantizer (faiss's spherical k-means on the map's unit descriptors, seeded, on
at most ``POINTS_PER_LIST`` sampled points a list) and puts each point in the list of its largest inner product.
``match_ivf`` searches the ``nprobe`` lists nearest each query (``faiss.IndexIVFFlat``, inner product, the map's
float32 unit rows), takes each query's ``RERANK`` best candidates, scores them as ``query.match`` does (float32 dot
products of the pairs) and keeps the best (ties: smallest map index) when it is > threshold: with ``nprobe`` the
number of lists this is the exact matcher's result. faiss runs as many OpenMP threads as torch.
"""

from __future__ import annotations

import math
import time
import weakref
from dataclasses import dataclass

import faiss
import numpy as np
import torch

from .. import logger
from ..errors import InvalidConfigError
from ..gsff_map import GSFFMap
from ..query.coarse import CoarseQuantizer, uses_index
from ..query.match import CPU_MAX_ELEMENTS, Matches, match_descriptors, mutual_only

ITERATIONS = 20
"""k-means iterations of the coarse quantizer."""
POINTS_PER_LIST = 32
"""k-means trains on at most this many (seeded, sampled) points per list."""
RERANK = 4
"""Candidates per query scored again exactly."""


def default_lists(num_points: int) -> int:
    """The power of two nearest 4 sqrt(M), at most M: the number of lists of an index trained at load."""
    return max(1, min(num_points, 2 ** round(math.log2(max(1.0, 4 * math.sqrt(num_points))))))


def train_coarse(descriptors: np.ndarray, lists: int, seed: int = 0) -> CoarseQuantizer:
    """The coarse quantizer of ``lists`` lists of the ``(M, D)`` float32 unit rows ``descriptors`` (module
    docstring); InvalidConfigError unless 1 <= lists <= M."""
    rows = np.ascontiguousarray(descriptors, dtype=np.float32)
    num, dim = rows.shape
    if not 1 <= lists <= num:
        raise InvalidConfigError(f"ivf lists = {lists}: must be between 1 and the map's {num} points")
    faiss.omp_set_num_threads(torch.get_num_threads())
    kmeans = faiss.Kmeans(dim, lists, niter=ITERATIONS, seed=seed, spherical=True,
                          max_points_per_centroid=POINTS_PER_LIST, min_points_per_centroid=1)
    kmeans.train(rows)
    flat = faiss.IndexFlatIP(dim)
    flat.add(kmeans.centroids)
    _, assigned = flat.search(rows, 1)
    return CoarseQuantizer(kmeans.centroids, assigned[:, 0].astype(np.int32))


@dataclass
class _Index:
    """A map's faiss index, its coarse quantizer (which the index does not own) and the rows it re-ranks with."""

    index: faiss.IndexIVFFlat
    quantizer: faiss.IndexFlatIP
    rows: torch.Tensor


_INDEXES: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def build_index(descriptors: np.ndarray, coarse: CoarseQuantizer) -> _Index:
    """The faiss index of ``descriptors (M, D)`` float32 in the lists of ``coarse`` (no assignment computed)."""
    rows = np.ascontiguousarray(descriptors, dtype=np.float32)
    quantizer = faiss.IndexFlatIP(coarse.dim)
    quantizer.add(coarse.centroids)
    index = faiss.IndexIVFFlat(quantizer, coarse.dim, len(coarse), faiss.METRIC_INNER_PRODUCT)
    index.is_trained = True
    lists = np.ascontiguousarray(coarse.lists, dtype=np.int64)  # kept referenced: faiss reads the raw pointers
    index.add_core(len(rows), faiss.swig_ptr(rows), None, faiss.swig_ptr(lists))
    return _Index(index, quantizer, torch.from_numpy(rows))


def map_index(gsff_map: GSFFMap) -> _Index:
    """``gsff_map``'s index, cached per map: of its stored coarse quantizer, else of one trained now
    (``default_lists``, seed 0; logged with its time)."""
    if gsff_map not in _INDEXES:
        coarse = gsff_map.coarse
        if coarse is None:
            start = time.perf_counter()
            coarse = train_coarse(gsff_map.descriptors, default_lists(len(gsff_map)))
            logger.info("ivf: the map stores no index; trained %d lists in %.2f s (gsff compress --ivf-lists N "
                        "stores one)", len(coarse), time.perf_counter() - start)
        _INDEXES[gsff_map] = build_index(gsff_map.descriptors, coarse)
    return _INDEXES[gsff_map]


def match_ivf(query: torch.Tensor, held: _Index, threshold: float = 0.0, nprobe: int = 16,
              mutual: bool = False) -> Matches:
    """``query (Q, D)`` matched to the rows of ``held`` (``build_index``) through ``nprobe`` lists each (module
    docstring); ``threshold`` and ``mutual`` as in ``query.match.match_descriptors``. CPU tensors."""
    rows = held.rows
    query = torch.as_tensor(query).detach().to("cpu", torch.float32).contiguous()
    if query.ndim != 2 or query.shape[1] != rows.shape[1]:
        raise ValueError(f"query descriptors of shape {tuple(query.shape)} do not fit map descriptors of shape "
                         f"{tuple(rows.shape)}: both must be (N, D) with the same D (same feature extractor)")
    num = len(query)
    if num == 0 or len(rows) == 0:
        empty = torch.empty(0, dtype=torch.int64)
        return Matches(empty, empty.clone(), torch.empty(0, dtype=torch.float32))
    probed = faiss.SearchParametersIVF(nprobe=max(1, min(int(nprobe), held.index.nlist)))
    faiss.omp_set_num_threads(torch.get_num_threads())
    _, found = held.index.search(query.numpy(), min(RERANK, len(rows)), params=probed)
    found = torch.from_numpy(found)
    width = found.shape[1]
    # Candidates by map index (a missing one, -1, last), then the first of the best scores: ties to the smallest.
    found, _ = torch.where(found < 0, len(rows), found).sort(dim=1)
    valid = found < len(rows)
    pairs = torch.arange(num).repeat_interleave(width)
    scores = (query[pairs] * rows[found.clamp(max=len(rows) - 1).reshape(-1)]).sum(dim=1).view(num, width)
    scores = scores.masked_fill(~valid, -torch.inf)
    best = scores.argmax(dim=1)
    picked = torch.arange(num)
    map_idx, best_scores = found[picked, best], scores[picked, best]
    keep = best_scores > threshold
    matches = Matches(picked[keep], map_idx[keep], best_scores[keep])
    return mutual_only(query, rows, matches, CPU_MAX_ELEMENTS) if mutual else matches


def match_map(query: torch.Tensor, gsff_map: GSFFMap, matcher: str, nprobe: int, threshold: float, mutual: bool,
              device: str | torch.device) -> Matches:
    """``query`` matched to ``gsff_map`` by ``matcher`` (``query.coarse.MATCHERS``): the exact matcher on
    ``device``, or the map's inverted-file index (``match_ivf``); the matches on ``device``."""
    if not uses_index(len(gsff_map), gsff_map.coarse is not None, matcher):
        return match_descriptors(query, gsff_map.descriptors_on(device), threshold=threshold, mutual=mutual)
    found = match_ivf(query, map_index(gsff_map), threshold, nprobe, mutual)
    return Matches(*(tensor.to(device) for tensor in (found.query_idx, found.map_idx, found.scores)))
