"""Test session set-up and the expensive fixtures shared by several test modules.

OpenMP threads wait passively (set before torch loads, as the ``gsff`` command does). The demo's synthetic scene and the
demo run (scene -> SplitGS-Loc map -> localized queries) are made once per session, as are the Ray tests' small
scene and local Ray.
"""

from __future__ import annotations

import os

import pytest

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # the environment's own setting wins

GPU_TESTS_ON_CPU = os.environ.get("GSFF_GPU_TESTS_ON_CPU") == "1"
"""Run the ``gpu`` tests' bodies with the CPU standing in for CUDA: checks their logic on a machine without one."""


def pytest_collection_modifyitems(config, items):
    """Skip ``gpu``-marked tests where torch sees no CUDA device (unless ``GSFF_GPU_TESTS_ON_CPU=1``)."""
    import torch

    if torch.cuda.is_available() or GPU_TESTS_ON_CPU:
        return
    skip = pytest.mark.skip(reason="needs a CUDA device (GSFF_GPU_TESTS_ON_CPU=1 runs the body on the CPU)")
    for item in items:
        if "gpu" in item.keywords:
            item.add_marker(skip)


@pytest.fixture(scope="session")
def gpu_device():
    """The device the ``gpu`` tests check against the CPU: ``cuda``, or ``cpu`` under GSFF_GPU_TESTS_ON_CPU=1."""
    import torch

    return torch.device("cuda" if torch.cuda.is_available() else "cpu")


@pytest.fixture(scope="session")
def demo_scene():
    """The rendered scene of ``gsff demo`` (preset ``demo``, seed 0); read-only: tests must not modify it."""
    from gsff_plugin.pipelines.demo import DEMO_PRESET
    from gsff_plugin.synthetic import make_scene

    return make_scene(DEMO_PRESET, seed=0)


@pytest.fixture(scope="session")
def small_scene():
    """The tiny room, smaller still (6 training views and 2 queries at 160x120, 9000 Gaussians, seed 0): what the
    Ray tests build; read-only."""
    from gsff_plugin.synthetic import make_scene

    return make_scene("tiny", seed=0, num_train=6, num_query=2, size=(160, 120), num_gaussians=9000)


@pytest.fixture(scope="session")
def local_ray():
    """One local Ray for the whole session (2 CPUs, no dashboard). Ray's memory monitor is off: on a shared
    machine it kills these small workers for memory that other processes use (the tests retry nothing else)."""
    ray = pytest.importorskip("ray", reason="ray is not installed: pip install -e '.[distributed]'")
    os.environ.setdefault("RAY_memory_monitor_refresh_ms", "0")
    if not ray.is_initialized():
        ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield ray
    ray.shutdown()


@pytest.fixture(scope="session")
def demo_run(tmp_path_factory, demo_scene):
    """``gsff demo`` as the README runs it: ``(out_dir, summary)`` with out_dir/scene, out_dir/map, results."""
    from gsff_plugin.config import RunSettings
    from gsff_plugin.pipelines.demo import run_demo

    out_dir = tmp_path_factory.mktemp("demo")
    summary = run_demo(out_dir, run=RunSettings(device="cpu"), seed=0, scene=demo_scene)
    return out_dir, summary
