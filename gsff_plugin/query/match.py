"""Nearest-neighbour matching of query descriptors to map descriptors by cosine, chunked over the map.

Each query descriptor goes to the map descriptor with the largest dot product (the cosine, for L2-normalised
rows), ties to the smallest map index; it is kept when that score is > ``threshold``. The result equals the
float32 brute force, but no ``Q x M`` similarity matrix is ever held: the map is processed in chunks of
``max_elements // Q`` rows, in two passes:

1. every chunk's per-query maximum, from a fast product (bfloat16 on CPUs with AMX, else float32);
2. in the blocks of chunks (``CPU_SEARCH_ROWS`` map rows on a CPU, one chunk on a GPU) whose maximum can
   still be the best one, given a bound on the error of pass 1 (for bfloat16: 3 * 2^-8 * |q| * max|m|), the
   rows that can be: the product again for those queries only, then float32 dot products of the few
   candidate pairs. For a query with a clear best match that is one block and one row; for ambiguous ones
   a few.

Scores of the returned pairs are float32 dot products of the pairs themselves. With TF32 or reduced float32
matmul precision enabled in torch, the float32 products inherit that precision.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

CPU_MAX_ELEMENTS = 1 << 20
"""Screening block (query rows x map rows) on a CPU: 2 MB in bfloat16, 4 MB in float32 (512 map rows for 2048
keypoints, which measured fastest here: the block stays in a core's cache)."""
CUDA_MAX_ELEMENTS = 1 << 26
"""On a GPU: 256 MB in float32 (fewer, larger chunks)."""
CPU_SEARCH_ROWS = 2048
"""Map rows per block of the second pass on a CPU (whole screening chunks): fewer, larger products."""

_BF16_UNIT_ROUNDOFF = 2.0**-8
_FP32_UNIT_ROUNDOFF = 2.0**-24


@dataclass(frozen=True)
class Matches:
    """Query-to-map matches: ``query_idx (K,)``, ``map_idx (K,)`` int64, ``scores (K,)`` float32 cosines.

    Sorted by query index; on the device of the map descriptors.
    """

    query_idx: torch.Tensor
    map_idx: torch.Tensor
    scores: torch.Tensor

    def __len__(self) -> int:
        return int(self.query_idx.shape[0])


@dataclass(frozen=True)
class MapDescriptors:
    """Map descriptors ready for matching: ``descriptors (M, D)`` float32, optional bfloat16 copy ``low``.

    ``max_norm`` is the largest row norm (1 for L2-normalised rows); it scales the error bound of pass 1.
    Build once per map with :func:`prepare_map` when matching many queries against one map.
    """

    descriptors: torch.Tensor
    low: torch.Tensor | None
    max_norm: float

    def __len__(self) -> int:
        return int(self.descriptors.shape[0])


def _bf16_is_fast(device: torch.device) -> bool:
    """bfloat16 matrix products beat float32 ones: CPUs with AMX tiles (on CUDA float32 is fast enough)."""
    if device.type != "cpu":
        return False
    is_amx = getattr(torch.cpu, "_is_amx_tile_supported", None)
    return bool(is_amx and is_amx())


def prepare_map(descriptors: torch.Tensor, prefilter: str = "auto") -> MapDescriptors:
    """Float32 map descriptors ``(M, D)`` and, for ``prefilter`` "bfloat16" (or "auto" on AMX CPUs), a copy.

    ``prefilter`` is "auto", "bfloat16" or "float32": the precision of the first, screening pass.
    """
    if prefilter not in ("auto", "bfloat16", "float32"):
        raise ValueError(f"prefilter must be 'auto', 'bfloat16' or 'float32', got {prefilter!r}")
    descriptors = torch.as_tensor(descriptors)
    if descriptors.ndim != 2:
        raise ValueError(f"map descriptors must be (M, D), got shape {tuple(descriptors.shape)}")
    descriptors = descriptors.float().contiguous()
    use_low = prefilter == "bfloat16" or (prefilter == "auto" and _bf16_is_fast(descriptors.device))
    low = descriptors.to(torch.bfloat16) if use_low else None
    max_norm = float(torch.linalg.vector_norm(descriptors, dim=1).max()) if len(descriptors) else 0.0
    return MapDescriptors(descriptors=descriptors, low=low, max_norm=max_norm)


def _float32_error(device: torch.device) -> float:
    """Bound on the difference of one float32 dot product between two matmul calls, per unit |q||m|."""
    reduced = torch.get_float32_matmul_precision() != "highest" or (
        device.type == "cuda" and torch.backends.cuda.matmul.allow_tf32
    )
    return 3 * _BF16_UNIT_ROUNDOFF if reduced else 512 * _FP32_UNIT_ROUNDOFF


def _chunk_maxima(
    query: torch.Tensor, map_rows: torch.Tensor, chunk: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """Pass 1: per chunk and query, an upper and a lower bound of the chunk's best score, ``(C, Q)`` each.

    Each block is ``query @ chunk.T`` (queries as rows), so every maximum reduces along contiguous memory. In
    bfloat16 the maximum is taken over the raw 16-bit patterns (a fast integer reduction): exact for the
    non-negative scores; a chunk whose scores are all negative gets upper bound 0 and lower bound -inf.
    """
    low = map_rows.dtype == torch.bfloat16
    num_map = len(map_rows)
    num_chunks = -(-num_map // chunk)
    block = torch.empty(len(query), min(chunk, num_map), dtype=map_rows.dtype, device=query.device)
    maxima = torch.empty(
        num_chunks, len(query), dtype=torch.int16 if low else torch.float32, device=query.device
    )
    for index in range(num_chunks):
        start = index * chunk
        out = block[:, : min(chunk, num_map - start)]
        torch.matmul(query, map_rows[start : start + chunk].T, out=out)
        if low:
            torch.amax(out.view(torch.int16), dim=1, out=maxima[index])
        else:
            torch.amax(out, dim=1, out=maxima[index])
    if not low:
        return maxima, maxima
    positive = maxima >= 0
    values = maxima.view(torch.bfloat16).float()
    upper = torch.where(positive, values, torch.zeros_like(values))
    lower = torch.where(positive, values, torch.full_like(values, -torch.inf))
    return upper, lower


def _bucket_size(count: int) -> int:
    """The smallest of 16, 24, 32, 48, 64, 96, ... (powers of two and their 1.5 multiples) >= count."""
    size = 16
    while size < count:
        size = size * 3 // 2 if size & (size - 1) == 0 else size * 4 // 3
    return size


def _nearest(
    query: torch.Tensor, prepared: MapDescriptors, threshold: float, chunk: int, search_rows: int
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Exact float32 nearest map row of every query row that scores > threshold: (query, map, score).

    If ``e`` bounds the screening error of one score and ``b`` is the best screening score of a query, its
    float32 best scores >= b - e, so its screening score is >= b - 2e (and > threshold - e to count): only rows
    above that floor are candidates, and only blocks (of ``search_rows`` map rows, rounded up to whole chunks)
    whose maximum reaches it are searched again.
    """
    screen_map = prepared.low if prepared.low is not None else prepared.descriptors
    screen_query = query.to(screen_map.dtype)
    upper, lower = _chunk_maxima(screen_query, screen_map, chunk)
    unit = 3 * _BF16_UNIT_ROUNDOFF if prepared.low is not None else _float32_error(query.device)
    error = unit * prepared.max_norm * torch.linalg.vector_norm(query, dim=1)
    floor = torch.maximum(lower.amax(dim=0) - 2 * error, threshold - error)
    # Pass 2 works on blocks of `group` chunks: fewer, larger products than per chunk.
    group = max(1, search_rows // chunk)
    rows_per_block = group * chunk
    num_blocks = -(-len(upper) // group)
    upper = torch.nn.functional.pad(upper, (0, 0, 0, num_blocks * group - len(upper)))
    upper = upper.view(num_blocks, group, -1).amax(dim=1)
    block_ids, query_ids = (upper >= floor).nonzero(as_tuple=True)
    # The floor in the screening dtype, rounded down (bfloat16: lowered by 2^-7 relative, then rounded).
    # Against a non-negative bfloat16 floor, comparing the 16-bit patterns as integers is exact and faster.
    bit_compare = False
    if prepared.low is not None:
        floor_low = (floor - floor.abs() * 2 * _BF16_UNIT_ROUNDOFF).to(torch.bfloat16)
        bit_compare = bool((floor_low >= 0).all())
        if bit_compare:
            floor_low = floor_low.view(torch.int16)
    else:
        floor_low = floor
    # Pass 2: the rows above the floor in the blocks that reach it. nonzero() lists the (block, query) pairs
    # block by block, so each block's queries are one contiguous run.
    counts = torch.bincount(block_ids, minlength=num_blocks).tolist()
    candidate_queries, candidate_rows = [query_ids[:0]], [query_ids[:0]]
    offset = 0
    for index, count in enumerate(counts):
        if count == 0:
            continue
        queries = query_ids[offset : offset + count]
        offset += count
        start = index * rows_per_block
        # Padded to a bucket size (repeating the last query) so that the matrix library meets few shapes:
        # on CPU, oneDNN compiles a kernel per new shape (about 1 ms each, more than the product itself).
        padded = torch.cat([queries, queries[-1:].expand(_bucket_size(count) - count)])
        block = (screen_query[padded] @ screen_map[start : start + rows_per_block].T)[:count]
        if bit_compare:
            block = block.view(torch.int16)
        columns, rows = (block >= floor_low[queries, None]).nonzero(as_tuple=True)
        candidate_queries.append(queries[columns])
        candidate_rows.append(rows + start)
    queries = torch.cat(candidate_queries)
    rows = torch.cat(candidate_rows)
    # One float32 dot product per candidate pair decides (ties: smallest map index).
    scores = (query[queries] * prepared.descriptors[rows]).sum(dim=1)
    order = torch.argsort(rows, stable=True)
    order = order[torch.argsort(scores[order], descending=True, stable=True)]
    order = order[torch.argsort(queries[order], stable=True)]
    queries, rows, scores = queries[order], rows[order], scores[order]
    first = torch.ones_like(queries, dtype=torch.bool)
    first[1:] = queries[1:] != queries[:-1]
    keep = first & (scores > threshold)
    return queries[keep], rows[keep], scores[keep]


def _best_queries(query: torch.Tensor, map_rows: torch.Tensor, max_elements: int) -> torch.Tensor:
    """For each of ``map_rows (U, D)``: the index of its nearest query row (ties: smallest index)."""
    step = max(1, max_elements // max(1, len(query)))
    return torch.cat(
        [(map_rows[s : s + step] @ query.T).argmax(dim=1) for s in range(0, len(map_rows), step)]
    )


def match_descriptors(
    query: torch.Tensor,
    map_descriptors: torch.Tensor | MapDescriptors,
    threshold: float = 0.0,
    mutual: bool = False,
    chunk: int | None = None,
    max_elements: int | None = None,
    prefilter: str = "auto",
) -> Matches:
    """Match ``query (Q, D)`` descriptors to their nearest ``map_descriptors (M, D)`` by cosine.

    A query row is kept when its best score is > ``threshold``; with ``mutual`` only when it is also the
    nearest query row of that map row (ties: smallest index). ``chunk`` map rows are processed at a time
    (default ``max_elements // Q``; ``max_elements`` defaults to ``CPU_MAX_ELEMENTS`` or
    ``CUDA_MAX_ELEMENTS`` by the map's device); ``prefilter`` is the precision of the screening pass (see the module
    docstring; the result is the float32 one either way). Works on CPU or CUDA tensors; the query is moved to
    the map's device.
    """
    if not isinstance(map_descriptors, MapDescriptors):
        map_descriptors = prepare_map(map_descriptors, prefilter)
    map_rows = map_descriptors.descriptors
    query = torch.as_tensor(query).to(device=map_rows.device, dtype=torch.float32).contiguous()
    if query.ndim != 2 or (len(map_rows) and query.shape[1] != map_rows.shape[1]):
        raise ValueError(
            f"query descriptors of shape {tuple(query.shape)} do not fit map descriptors of shape "
            f"{tuple(map_rows.shape)}: both must be (N, D) with the same D (same feature extractor)"
        )
    if len(query) == 0 or len(map_rows) == 0:
        empty = torch.empty(0, dtype=torch.int64, device=map_rows.device)
        return Matches(empty, empty.clone(), torch.empty(0, dtype=torch.float32, device=map_rows.device))
    if max_elements is None:
        max_elements = CUDA_MAX_ELEMENTS if map_rows.device.type == "cuda" else CPU_MAX_ELEMENTS
    chunk = int(chunk) if chunk is not None else max(1, max_elements // len(query))
    if chunk < 1:
        raise ValueError(f"chunk must be >= 1 map rows, got {chunk}")
    search_rows = chunk if map_rows.device.type == "cuda" else CPU_SEARCH_ROWS
    matches = Matches(*_nearest(query, map_descriptors, float(threshold), chunk, search_rows))
    return mutual_only(query, map_rows, matches, max_elements) if mutual else matches


def mutual_only(query: torch.Tensor, map_rows: torch.Tensor, matches: Matches, max_elements: int) -> Matches:
    """The ``matches`` of float32 ``query (Q, D)`` rows to ``map_rows (M, D)`` whose query row is also the nearest
    query row of its map row (ties: smallest index); products of at most ``max_elements`` entries at a time."""
    if not len(matches):
        return matches
    unique_rows, inverse = torch.unique(matches.map_idx, return_inverse=True)
    best_query = _best_queries(query, map_rows[unique_rows], max_elements)
    keep = best_query[inverse] == matches.query_idx
    return Matches(matches.query_idx[keep], matches.map_idx[keep], matches.scores[keep])


def many_to_one_count(map_idx: torch.Tensor) -> int:
    """Number of matches whose map point is matched by at least one other query keypoint too."""
    map_idx = torch.as_tensor(map_idx)
    if map_idx.numel() == 0:
        return 0
    _, counts = torch.unique(map_idx, return_counts=True)
    return int(counts[counts > 1].sum())
