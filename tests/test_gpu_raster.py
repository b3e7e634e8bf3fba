"""The CUDA paths of the rasterizer and the matcher against independent references.

Each test runs on the CPU in CI ("cpu") and, marked ``gpu``, on the ``gpu_device`` fixture (CUDA; the CPU under
``GSFF_GPU_TESTS_ON_CPU=1``, which checks the tests' logic). The compiled Triton kernel is the "triton" backend
on CUDA (on a CPU it needs ``TRITON_INTERPRET=1`` set before the run).

References: the float64 sequential oracle (gsff_plugin/raster/reference.py), the torch backend on the CPU, and a float64
brute-force nearest neighbour.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from test_matching import brute_force, check, unit_rows
from test_raster import HEIGHT, POSE, WIDTH, K, make, random_scene, surface_scene

from gsff_plugin.gaussians import Gaussians
from gsff_plugin.query.match import match_descriptors, prepare_map
from gsff_plugin.raster import render, view_max_weights
from gsff_plugin.raster.reference import oracle_rasterize

WEIGHT_ATOL = 1e-6
"""Max weights against the float64 oracle (float32 compositing of up to a few hundred layers)."""
NEAR = 1e-5
"""A hit this close to tau may fall either side of it; pixels whose weights are this close are near-ties."""


def large_blob_scene(seed: int = 33):
    """8 translucent blobs that each cover most of the view (long per-tile lists over every tile), in front of
    and behind 300 small random Gaussians."""
    rng = np.random.default_rng(seed)
    blobs = make(rng.uniform([-1, -1, 2.5], [1, 1, 7.0], (8, 3)), rng.uniform(0.0, 0.8, (8, 3)),
                 logits=rng.normal(-1.0, 0.5, 8), seed=seed)
    small = random_scene(300, seed=seed)
    fields = ("means", "quats", "log_scales", "opacity_logits", "sh")
    return Gaussians(**{f: torch.cat([getattr(blobs, f), getattr(small, f)]) for f in fields})


SCENES = {
    "random": lambda: random_scene(400, seed=31),
    "surface": lambda: surface_scene(25, seed=32, layers=2),
    "large_blob": large_blob_scene,
}

RUNS = [
    pytest.param("torch", "cpu", id="torch-cpu"),
    pytest.param("torch", "gpu", id="torch-gpu", marks=pytest.mark.gpu),
    pytest.param("triton", "gpu", id="triton-gpu", marks=pytest.mark.gpu),
]
DEVICES = [pytest.param("cpu", id="cpu"), pytest.param("gpu", id="gpu", marks=pytest.mark.gpu)]


def on(device: str, gpu_device) -> torch.device:
    return gpu_device if device == "gpu" else torch.device("cpu")


def as_dict(hits) -> dict[int, tuple[float, int]]:
    """ViewHits as the oracle gives them: {gaussian id: (weight, pixel)}."""
    return {int(i): (float(w), int(p)) for i, w, p in
            zip(hits.gaussian_ids.cpu(), hits.weights.cpu(), hits.pixels.cpu(), strict=True)}


def assert_hits_agree(got: dict, expected: dict, tau: float, atol: float) -> None:
    """Same Gaussians (but those within NEAR of tau), weights within ``atol``, the same pixels but at most
    max(1, 1 %) near-ties (a different pixel whose weight equals the reference's maximum within ``atol``)."""
    differ = set(got) ^ set(expected)
    borderline = {i for i in differ if (got.get(i) or expected.get(i))[0] < tau + NEAR}
    assert differ == borderline, f"Gaussians hit by one side only, not near tau: {sorted(differ - borderline)}"
    common = sorted(set(got) & set(expected))
    assert len(common) >= 20, "too few hits for the comparison to mean something"
    weights = np.array([[got[i][0], expected[i][0]] for i in common])
    np.testing.assert_allclose(weights[:, 0], weights[:, 1], rtol=0, atol=atol)
    moved = [i for i in common if got[i][1] != expected[i][1]]
    assert len(moved) <= max(1, len(common) // 100), f"{len(moved)} of {len(common)} hits at another pixel"


@pytest.mark.parametrize("scene", SCENES)
@pytest.mark.parametrize(("backend", "device"), RUNS)
def test_max_weights_match_the_oracle_and_the_cpu(scene, backend, device, gpu_device):
    gaussians, tau = SCENES[scene](), 0.1
    device = on(device, gpu_device)
    hits = view_max_weights(gaussians.to(device), K, POSE, WIDTH, HEIGHT, tau=tau, backend=backend)
    assert hits.stats["backend"] == backend and hits.gaussian_ids.device.type == device.type
    got = as_dict(hits)
    assert_hits_agree(got, oracle_rasterize(gaussians, K, POSE, WIDTH, HEIGHT, tau=tau)["hits"], tau, WEIGHT_ATOL)
    reference = as_dict(view_max_weights(gaussians, K, POSE, WIDTH, HEIGHT, tau=tau, backend="torch"))
    assert_hits_agree(got, reference, tau, WEIGHT_ATOL)


@pytest.mark.parametrize("scene", ["surface", "large_blob"])
@pytest.mark.parametrize("device", DEVICES)
def test_render_matches_the_oracle_and_the_cpu(scene, device, gpu_device):
    gaussians, background = SCENES[scene](), (0.2, 0.5, 0.9)
    rgb, alpha = render(gaussians.to(on(device, gpu_device)), K, POSE, WIDTH, HEIGHT, background=background)
    expected = oracle_rasterize(gaussians, K, POSE, WIDTH, HEIGHT, background=background)
    # float32 sums of up to a few hundred contributions per pixel against float64
    np.testing.assert_allclose(rgb.cpu().numpy(), expected["rgb"], rtol=0, atol=3e-5)
    np.testing.assert_allclose(alpha.cpu().numpy(), expected["alpha"], rtol=0, atol=3e-5)
    assert 0.2 < float(alpha.mean()) < 0.999  # neither empty nor saturated
    cpu_rgb, cpu_alpha = render(gaussians, K, POSE, WIDTH, HEIGHT, background=background)
    torch.testing.assert_close(rgb.cpu(), cpu_rgb, rtol=0, atol=1e-5)
    torch.testing.assert_close(alpha.cpu(), cpu_alpha, rtol=0, atol=1e-5)


def near_tie_queries(rng, map_rows: np.ndarray, count: int) -> tuple[np.ndarray, np.ndarray]:
    """The map plus twins of its first ``count // 3`` rows (2e-2 apart), and ``count`` queries: a third noisy
    copies of map rows, a third 0.6 : 0.4 blends of a row and its twin (scores 4e-5 apart: float32 orders
    them, a bfloat16 score cannot), a third random."""
    third, dim = count // 3, map_rows.shape[1]
    twins = map_rows[:third] + 2e-2 * unit_rows(rng, third, dim)
    map_rows = np.concatenate([map_rows, twins / np.linalg.norm(twins, axis=1, keepdims=True)])
    copies = map_rows[rng.integers(0, len(map_rows), third)] + 0.3 * unit_rows(rng, third, dim)
    share = np.where(rng.uniform(size=(third, 1)) < 0.5, 0.6, 0.4)
    blends = share * map_rows[:third] + (1 - share) * map_rows[-third:]
    query = np.concatenate([copies, blends, unit_rows(rng, count - 2 * third, dim)])
    return (query / np.linalg.norm(query, axis=1, keepdims=True)).astype(np.float32), map_rows.astype(np.float32)


@pytest.mark.parametrize("prefilter", ["bfloat16", "float32"])
@pytest.mark.parametrize("mutual", [False, True])
@pytest.mark.parametrize("device", DEVICES)
def test_bfloat16_matching_gives_the_brute_force_winners(prefilter, mutual, device, gpu_device):
    """bfloat16 screening (and the float32 one that "auto" picks on CUDA) against the brute force."""
    rng = np.random.default_rng(34)
    query, map_rows = near_tie_queries(rng, unit_rows(rng, 20_000, 128), 1500)
    device = on(device, gpu_device)
    prepared = prepare_map(torch.from_numpy(map_rows).to(device), prefilter=prefilter)
    low = prepared.low
    screened_in_bfloat16 = low is not None and low.dtype == torch.bfloat16 and low.device.type == device.type
    assert screened_in_bfloat16 == (prefilter == "bfloat16")
    matches = match_descriptors(torch.from_numpy(query).to(device), prepared, threshold=0.2, mutual=mutual)
    assert matches.map_idx.device.type == device.type
    expected = brute_force(query, map_rows, 0.2, mutual)
    assert len(expected[0]) > 500
    check(type(matches)(*(t.cpu() for t in (matches.query_idx, matches.map_idx, matches.scores))), expected)
