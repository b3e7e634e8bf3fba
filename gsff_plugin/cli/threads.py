"""Torch's thread count on a CPU that other processes share.

torch runs one OpenMP thread per core and every parallel operation waits for the slowest of them; when another
process holds a core, the thread on that core gets a fraction of it and the whole operation waits (measured: a
query 25 times slower with two threads beside one busy core). ``apply_thread_policy`` gives torch as many
threads as there are idle cores among the ones this process may use, measured once from ``/proc/stat`` over
``SAMPLE_SECONDS`` when a command starts, at least one; ``OMP_NUM_THREADS`` in the environment wins.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

from .. import logger

SAMPLE_SECONDS = 0.2
"""How long the cores' idle time is sampled."""
IDLE_SHARE = 0.5
"""A core counts as idle when it was idle this share of the sample or more (rounding the idle cores' sum)."""


def _core_times(cores: set[int]) -> dict[int, tuple[int, int]]:
    """(idle, total) clock ticks of each core in ``cores`` since boot, from /proc/stat (idle includes iowait)."""
    times = {}
    for line in Path("/proc/stat").read_text().splitlines():
        name, *fields = line.split()
        if name.startswith("cpu") and name[3:].isdigit() and int(name[3:]) in cores:
            ticks = [int(field) for field in fields[:8]]
            times[int(name[3:])] = (ticks[3] + ticks[4], sum(ticks))
    return times


def idle_cores(cores: set[int], seconds: float = SAMPLE_SECONDS) -> float:
    """Sum over ``cores`` of the share of ``seconds`` each was idle (0 = all busy, len(cores) = all idle)."""
    before = _core_times(cores)
    time.sleep(seconds)
    after = _core_times(cores)
    idle = 0.0
    for core, (idle_after, total_after) in after.items():
        idle_before, total_before = before.get(core, (idle_after, total_after))
        if total_after > total_before:
            idle += (idle_after - idle_before) / (total_after - total_before)
    return idle


def policy_threads(cores: int, idle: float) -> int:
    """Threads for ``cores`` usable cores of which ``idle`` (a sum of idle shares) are free: the idle cores
    rounded at ``IDLE_SHARE``, at least 1, at most ``cores``."""
    return max(1, min(cores, int(idle + IDLE_SHARE)))


def apply_thread_policy(threads: int | None = None) -> int:
    """Set torch's thread count to ``threads`` when given, else by the module's rule (unless ``OMP_NUM_THREADS``
    is set), and return it."""
    import torch

    if threads:
        torch.set_num_threads(threads)
        return threads
    if os.environ.get("OMP_NUM_THREADS"):
        return torch.get_num_threads()
    cores = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else set(range(os.cpu_count() or 1))
    try:
        idle = idle_cores(cores)
    except (OSError, ValueError):  # no /proc/stat (not Linux): keep torch's default
        return torch.get_num_threads()
    threads = policy_threads(min(len(cores), torch.get_num_threads()), idle)
    torch.set_num_threads(threads)
    logger.debug("torch threads: %d (%.1f of %d cores idle)", threads, idle, len(cores))
    return threads
