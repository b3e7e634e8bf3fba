"""Chunked cosine nearest-neighbour matching (gsff_plugin.query.match) against a numpy brute force."""

import numpy as np
import pytest
import torch

from gsff_plugin.query.match import CPU_SEARCH_ROWS, _bucket_size, many_to_one_count, match_descriptors, prepare_map

PREFILTERS = ["float32", "bfloat16"]


def unit_rows(rng: np.random.Generator, count: int, dim: int) -> np.ndarray:
    rows = rng.normal(size=(count, dim)).astype(np.float32)
    return rows / np.linalg.norm(rows, axis=1, keepdims=True)


def brute_force(query: np.ndarray, map_rows: np.ndarray, threshold: float, mutual: bool):
    """The whole similarity matrix in float64; np.argmax takes the first (smallest) index on ties."""
    sims = query.astype(np.float64) @ map_rows.astype(np.float64).T
    best = sims.argmax(axis=1)
    scores = sims[np.arange(len(query)), best]
    keep = scores > threshold
    if mutual:
        keep &= sims.argmax(axis=0)[best] == np.arange(len(query))
    query_idx = np.nonzero(keep)[0]
    return query_idx, best[query_idx], scores[query_idx]


def check(matches, expected):
    query_idx, map_idx, scores = expected
    np.testing.assert_array_equal(matches.query_idx.numpy(), query_idx)
    np.testing.assert_array_equal(matches.map_idx.numpy(), map_idx)
    np.testing.assert_allclose(matches.scores.numpy(), scores, atol=1e-5, rtol=0)
    assert matches.query_idx.dtype == torch.int64 and matches.scores.dtype == torch.float32


@pytest.mark.parametrize("prefilter", PREFILTERS)
@pytest.mark.parametrize("chunk", [1, 7, 64, None])
@pytest.mark.parametrize("mutual", [False, True])
@pytest.mark.parametrize("threshold", [0.0, 0.3, -1.0])
def test_random_descriptors_match_the_brute_force(prefilter, chunk, mutual, threshold):
    rng = np.random.default_rng(1)
    map_rows = unit_rows(rng, 300, 32)
    # Half the queries are noisy copies of map rows (clear matches), half random (ambiguous, low scores).
    copies = map_rows[rng.integers(0, 300, 40)] + 0.3 * rng.normal(size=(40, 32)).astype(np.float32)
    query = np.concatenate([copies / np.linalg.norm(copies, axis=1, keepdims=True), unit_rows(rng, 40, 32)])
    matches = match_descriptors(
        torch.from_numpy(query),
        torch.from_numpy(map_rows),
        threshold=threshold,
        mutual=mutual,
        chunk=chunk,
        prefilter=prefilter,
    )
    check(matches, brute_force(query, map_rows, threshold, mutual))


@pytest.mark.parametrize("prefilter", PREFILTERS)
@pytest.mark.parametrize("chunk", [5, 512, None])
def test_maps_of_several_search_blocks_match_the_brute_force(prefilter, chunk):
    """A map of 2.5 second-pass blocks; the queries' best rows sit on and beside the block boundaries."""
    rng = np.random.default_rng(7)
    num_map = 5 * CPU_SEARCH_ROWS // 2
    map_rows = unit_rows(rng, num_map, 16)
    block = CPU_SEARCH_ROWS
    edges = np.array([0, block - 1, block, 2 * block - 1, 2 * block, num_map - 1])
    targets = np.concatenate([edges, rng.integers(0, num_map, 30)])
    copies = map_rows[targets] + 0.2 * rng.normal(size=(len(targets), 16)).astype(np.float32)
    query = np.concatenate([copies / np.linalg.norm(copies, axis=1, keepdims=True), unit_rows(rng, 60, 16)])
    matches = match_descriptors(torch.from_numpy(query), torch.from_numpy(map_rows), chunk=chunk, prefilter=prefilter)
    check(matches, brute_force(query, map_rows, 0.0, False))


def test_bucket_sizes_cover_every_count_with_few_shapes():
    sizes = [_bucket_size(count) for count in range(1, 5000)]
    assert all(size >= count for count, size in zip(range(1, 5000), sizes, strict=True))
    assert all(size <= max(16, 1.5 * count) for count, size in zip(range(1, 5000), sizes, strict=True))
    assert sorted(set(sizes))[:6] == [16, 24, 32, 48, 64, 96] and len(set(sizes)) == 18


@pytest.mark.parametrize("prefilter", PREFILTERS)
def test_ties_go_to_the_smallest_map_index_across_chunk_boundaries(prefilter):
    """Map row 5 repeated at rows 6, 13 and 20 (chunks of 7 start at 0, 7, 14): the best is always 5."""
    rng = np.random.default_rng(2)
    map_rows = unit_rows(rng, 30, 16)
    map_rows[[6, 13, 20]] = map_rows[5]
    query = np.concatenate([map_rows[[5]], map_rows[[5]], unit_rows(rng, 5, 16)])
    for chunk in (1, 3, 6, 7, 30):
        matches = match_descriptors(
            torch.from_numpy(query), torch.from_numpy(map_rows), chunk=chunk, prefilter=prefilter
        )
        expected = brute_force(query, map_rows, 0.0, False)
        check(matches, expected)
        assert matches.map_idx[:2].tolist() == [5, 5]
        # Mutual: queries 0 and 1 tie for row 5, which keeps the first of them only.
        mutual = match_descriptors(
            torch.from_numpy(query), torch.from_numpy(map_rows), chunk=chunk, mutual=True, prefilter=prefilter
        )
        check(mutual, brute_force(query, map_rows, 0.0, True))
        assert 0 in mutual.query_idx.tolist() and 1 not in mutual.query_idx.tolist()


@pytest.mark.parametrize("chunk", [2, 33, 400])
def test_bfloat16_screening_keeps_differences_below_its_resolution(chunk):
    """Per query a winner and a runner-up 2e-4 apart (bfloat16 resolves ~4e-3), in different chunks.

    The rounded products put the runner-up first for about half the queries; the float32 winner must win.
    """
    rng = np.random.default_rng(3)
    count, dim = 200, 64
    query = unit_rows(rng, count, dim)
    map_rows = np.empty((2 * count, dim), dtype=np.float32)
    for offset, cosine in ((0, 0.9), (count, 0.9002)):  # runner-ups first, winners after them
        side = unit_rows(rng, count, dim)
        side -= np.sum(side * query, axis=1, keepdims=True) * query
        side /= np.linalg.norm(side, axis=1, keepdims=True)
        map_rows[offset : offset + count] = cosine * query + np.sqrt(1 - cosine**2) * side
    map_rows /= np.linalg.norm(map_rows, axis=1, keepdims=True)
    matches = match_descriptors(
        torch.from_numpy(query), torch.from_numpy(map_rows), chunk=chunk, prefilter="bfloat16"
    )
    assert matches.map_idx.tolist() == list(range(count, 2 * count))
    check(matches, brute_force(query, map_rows, 0.0, False))


@pytest.mark.parametrize("prefilter", PREFILTERS)
def test_all_negative_scores_with_a_negative_threshold(prefilter):
    """Every cosine negative: bfloat16 bit patterns of negatives sort backwards; the result must not."""
    rng = np.random.default_rng(4)
    axis = np.eye(8, dtype=np.float32)[0]
    query = axis + 0.3 * unit_rows(rng, 6, 8)
    map_rows = -axis + 0.3 * unit_rows(rng, 40, 8)
    query /= np.linalg.norm(query, axis=1, keepdims=True)
    map_rows /= np.linalg.norm(map_rows, axis=1, keepdims=True)
    expected = brute_force(query, map_rows, -0.97, False)
    assert (expected[2] < 0).all() and len(expected[0]) == len(query)
    for chunk in (3, 40):
        check(
            match_descriptors(
                torch.from_numpy(query),
                torch.from_numpy(map_rows),
                threshold=-0.97,
                chunk=chunk,
                prefilter=prefilter,
            ),
            expected,
        )
        assert (
            len(
                match_descriptors(
                    torch.from_numpy(query), torch.from_numpy(map_rows), chunk=chunk, prefilter=prefilter
                )
            )
            == 0
        )


def test_prepared_map_gives_the_same_matches_and_respects_the_budget():
    rng = np.random.default_rng(5)
    map_rows = torch.from_numpy(unit_rows(rng, 500, 32))
    query = torch.from_numpy(unit_rows(rng, 50, 32))
    prepared = prepare_map(map_rows, prefilter="bfloat16")
    assert prepared.low.dtype == torch.bfloat16 and abs(prepared.max_norm - 1) < 1e-6
    expected = brute_force(query.numpy(), map_rows.numpy(), 0.0, False)
    for max_elements in (50, 1000, 10**6):
        check(match_descriptors(query, prepared, max_elements=max_elements), expected)


def test_empty_inputs_and_mismatched_dimensions():
    rows = torch.nn.functional.normalize(torch.randn(10, 8), dim=1)
    assert len(match_descriptors(torch.empty(0, 8), rows)) == 0
    assert len(match_descriptors(rows, torch.empty(0, 8))) == 0
    with pytest.raises(ValueError, match="same D"):
        match_descriptors(torch.randn(3, 16), rows)
    with pytest.raises(ValueError, match="prefilter"):
        match_descriptors(rows, rows, prefilter="int8")


def test_many_to_one_count():
    assert many_to_one_count(torch.tensor([4, 4, 7, 9, 9, 9, 1])) == 5
    assert many_to_one_count(torch.tensor([1, 2, 3])) == 0
    assert many_to_one_count(torch.empty(0, dtype=torch.int64)) == 0


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_cuda_matches_equal_the_cpu_ones():
    rng = np.random.default_rng(6)
    map_rows = torch.from_numpy(unit_rows(rng, 5000, 64))
    query = torch.from_numpy(unit_rows(rng, 300, 64))
    cpu = match_descriptors(query, map_rows, chunk=700, mutual=True)
    cuda = match_descriptors(query.cuda(), map_rows.cuda(), chunk=700, mutual=True)
    assert cuda.map_idx.is_cuda
    assert torch.equal(cuda.query_idx.cpu(), cpu.query_idx) and torch.equal(cuda.map_idx.cpu(), cpu.map_idx)
