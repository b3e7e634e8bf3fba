"""Peak GPU memory of one 3M-Gaussian view and of a 300-view aggregation stays under the documented bounds.

Measured with ``torch.cuda.max_memory_allocated`` above the level before the call (the scene's own tensors are
not counted). Marked ``gpu``; under ``GSFF_GPU_TESTS_ON_CPU=1`` the peak resident memory of the process (Linux
VmHWM) stands in, which also counts the heap's slack (the aggregation's bound is looser there).
"""

from __future__ import annotations

import pytest
import torch

from gsff_plugin.build.aggregate import aggregate_hits, aggregation_peak_bytes
from gsff_plugin.memory import reset_peak, resident_kib
from gsff_plugin.raster import view_max_weights
from gsff_plugin.synthetic.hits import random_view_hits
from gsff_plugin.synthetic.room import room_view, surface_scene

pytestmark = pytest.mark.gpu

MiB = 2**20


def fake_hits(num_gaussians: int, num_views: int, hits_per_view: int):
    return random_view_hits(num_gaussians, range(num_views), hits_per_view, torch.Generator().manual_seed(0))


def view_bound(num_gaussians: int, pairs: int) -> int:
    """Bytes one view may add: per Gaussian the projection (41 B), its sort keys, boxes and best key (about
    120 B more), per kept block pair the expanded ids, block keys and their sort (48 B), plus 64 MiB for the
    compositing step (``budget`` elements) and small tables."""
    return 160 * num_gaussians + 48 * pairs + 64 * MiB


def aggregation_bound(num_gaussians: int, entries: int, hits_per_view: int, device: torch.device) -> int:
    """docs/METHOD.md's peak ``24 E + 48 N + 40 h`` bytes, plus 25 % on CUDA (allocated bytes: tensors only).
    The CPU stand-in's resident set also holds the heap's fragmentation (measured 1.4-1.6 times the model at
    150k hits a view): twice the model there."""
    factor = 1.25 if device.type == "cuda" else 2.0
    return int(factor * aggregation_peak_bytes(num_gaussians, entries, hits_per_view)) + 16 * MiB


def peak_bytes(device: torch.device, run):
    """``(result of run(), peak bytes added while it ran)``: CUDA max allocated, or the process's VmHWM."""
    if device.type == "cuda":
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()
        before = torch.cuda.memory_allocated()
        result = run()
        torch.cuda.synchronize()
        return result, torch.cuda.max_memory_allocated() - before
    reset_peak()  # the high-water mark to the current resident set
    before = resident_kib("VmRSS")
    result = run()
    return result, (resident_kib("VmHWM") - before) * 1024


@pytest.fixture(scope="module")
def room(gpu_device):
    """The rasterizer benchmark's room scene (``synthetic.room``) with 3M Gaussians, on the device."""
    return surface_scene(3_000_000, seed=5).to(gpu_device)


@pytest.mark.parametrize("size", [(640, 480), (1024, 768)])
def test_one_3m_gaussian_view_stays_under_its_bound(room, gpu_device, size):
    width, height, gaussians = *size, room
    K, pose = room_view(0, width, height)
    view_max_weights(gaussians, *room_view(0, 64, 48), 64, 48)  # warm-up (kernels, allocator)
    hits, peak = peak_bytes(gpu_device, lambda: view_max_weights(gaussians, K, pose, width, height))
    assert len(hits) > 100_000  # a real view: most of the room is seen
    bound = view_bound(len(gaussians), hits.stats["pairs"])
    print(f"3M Gaussians at {width}x{height} ({hits.stats['backend']}): peak {peak / MiB:.0f} MiB, "
          f"bound {bound / MiB:.0f} MiB, {hits.stats['pairs']:,} block pairs")
    assert peak <= bound


def test_300_view_aggregation_stays_under_its_bound(gpu_device):
    num_gaussians, num_views, hits_per_view = 3_000_000, 300, 150_000
    aggregate_hits(1000, fake_hits(1000, 3, 100), device=gpu_device)  # warm-up
    sets, peak = peak_bytes(gpu_device, lambda: aggregate_hits(
        num_gaussians, fake_hits(num_gaussians, num_views, hits_per_view), device=gpu_device))
    assert sets.view_ids.device.type == gpu_device.type
    assert sets.num_entries == num_views * hits_per_view
    bound = aggregation_bound(num_gaussians, sets.num_entries, hits_per_view, gpu_device)
    print(f"aggregation of {num_views} views: peak {peak / MiB:.0f} MiB, bound {bound / MiB:.0f} MiB")
    assert peak <= bound
