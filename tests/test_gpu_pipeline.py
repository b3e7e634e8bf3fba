"""Map building and localization on CUDA give the CPU's map and poses, on the demo scene.

The reference is the session's ``gsff demo`` run on the CPU (``demo_run``): its map folder and its results.
Marked ``gpu``; ``GSFF_GPU_TESTS_ON_CPU=1`` runs them with the CPU in CUDA's place (a check of the tests' logic:
two CPU runs must agree exactly).
"""

from __future__ import annotations

import numpy as np
import pytest
from gsff_plugin.adapters import read_results
from gsff_plugin.adapters.map_io import read_map
from gsff_plugin.eval.metrics import compute_errors

from gsff_plugin.config import RunSettings
from gsff_plugin.pipelines.build import build_map
from gsff_plugin.pipelines.localize import localize

pytestmark = pytest.mark.gpu


def test_cuda_build_gives_the_cpu_map(demo_run, gpu_device, tmp_path):
    out_dir, _ = demo_run
    scene = out_dir / "scene"
    build_map(scene / "sparse", scene / "images", scene / "gaussians.ply", tmp_path / "map",
              run=RunSettings(device=str(gpu_device)))
    cpu, gpu = read_map(out_dir / "map"), read_map(tmp_path / "map")
    assert gpu.config["device"] == gpu_device.type
    # The same selected Gaussians (split children: parent and position), in the same order.
    assert len(cpu) > 1000
    np.testing.assert_array_equal(gpu.parent_ids, cpu.parent_ids)
    np.testing.assert_allclose(gpu.xyz, cpu.xyz, rtol=0, atol=1e-5)  # metres; float32 split arithmetic
    cosines = (gpu.descriptors.astype(np.float64) * cpu.descriptors).sum(axis=1)
    assert cosines.min() > 0.999, f"{(cosines <= 0.999).sum()} descriptors differ, worst cosine {cosines.min()}"
    # The same tracks: views per point, argmax pixels (near-ties aside) and weights.
    a, b = gpu.observations, cpu.observations
    np.testing.assert_array_equal(a.offsets, b.offsets)
    np.testing.assert_array_equal(a.view_ids, b.view_ids)
    moved = np.any(a.pixels_xy != b.pixels_xy, axis=1)
    assert moved.mean() <= 1e-3, f"{moved.sum()} of {len(moved)} track pixels differ"
    np.testing.assert_allclose(a.weights, b.weights, rtol=0, atol=1e-5)


def test_cuda_localization_gives_the_cpu_poses(demo_run, gpu_device, tmp_path):
    out_dir, _ = demo_run
    scene = out_dir / "scene"
    results = tmp_path / "results.txt"
    localize(out_dir / "map", scene / "queries_with_intrinsics.txt", scene / "images", results,
             run=RunSettings(device=str(gpu_device)))
    cpu, gpu = read_results(out_dir / "results.txt"), read_results(results)
    assert len(cpu) >= 3 and set(gpu) == set(cpu)
    errors = compute_errors(cpu, gpu)
    assert errors.t_err.max() < 1e-3, f"camera centres up to {errors.t_err.max() * 1e3:.2f} mm apart"
    assert errors.r_err.max() < 0.01, f"rotations up to {errors.r_err.max():.4f} deg apart"
