"""Torch's thread count on a CPU that other processes share.

torch runs one OpenMP thread per core and every parallel operation waits for the slowest of them; when another
process holds a core, the thread on that core gets a fraction of it and the whole operation waits
(docs/THROUGHPUT.md, "Thread policy", has the numbers). ``apply_thread_policy`` gives torch as many
threads as there are cores that other processes leave free among the ones this process may use: measured from
``/proc/stat`` over ``SAMPLE_SECONDS`` when a command starts, then again at the steps of its loops over views
and queries (``progress.on_step``), at most every ``RESAMPLE_SECONDS``, so that a process starting or ending
beside a long build changes the count. ``OMP_NUM_THREADS`` in the environment, or a count asked for, wins.

What counts as taken: the cores' busy time since the last check, less this process's own (``/proc/self/stat``,
all its threads). Time of processes with a lower priority than this one (a higher nice value) counts as free:
the scheduler gives the core to this process first. Clock ticks of both files are the kernel's USER_HZ.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

from .. import logger
from ..progress import on_step, remove_step_hook

SAMPLE_SECONDS = 0.2
"""How long the cores are sampled when a command starts."""
RESAMPLE_SECONDS = 2.0
"""Least time between two checks during a command (a check reads two small files)."""
IDLE_SHARE = 0.5
"""A free share of cores rounds up to a thread from this share on."""
NICE, IDLE, IOWAIT = 1, 3, 4
"""Columns of a ``cpuN`` line of /proc/stat (user, nice, system, idle, iowait, irq, softirq, steal)."""


def _core_times(cores: set[int]) -> dict[int, tuple[int, int, int]]:
    """(idle, niced, total) clock ticks of each core in ``cores`` since boot, from /proc/stat (idle includes
    iowait; niced: user time of processes with a nice value above 0)."""
    times = {}
    for line in Path("/proc/stat").read_text().splitlines():
        name, *fields = line.split()
        if name.startswith("cpu") and name[3:].isdigit() and int(name[3:]) in cores:
            ticks = [int(field) for field in fields[:8]]
            times[int(name[3:])] = (ticks[IDLE] + ticks[IOWAIT], ticks[NICE], sum(ticks))
    return times


def _own_ticks() -> int:
    """Clock ticks this process has run, user and system, all its threads (fields 14 and 15 of /proc/self/stat)."""
    fields = Path("/proc/self/stat").read_text().rsplit(")", 1)[1].split()
    return int(fields[11]) + int(fields[12])


def free_cores(before: dict, after: dict, own_ticks: int, niced_is_free: bool = True) -> float:
    """Cores (a sum of shares, 0 to ``len(after)``) that other processes left free between two ``_core_times``
    readings, given the ``own_ticks`` this process ran in between; ``niced_is_free``: count niced time as free
    (for a process that is not niced itself)."""
    elapsed = taken = 0
    for core, (idle_after, niced_after, total_after) in after.items():
        idle_before, niced_before, total_before = before.get(core, (idle_after, niced_after, total_after))
        total = total_after - total_before
        free = (idle_after - idle_before) + (niced_after - niced_before if niced_is_free else 0)
        elapsed += total
        taken += total - free
    if elapsed <= 0:
        return float(len(after))
    per_core = elapsed / len(after)
    return len(after) - max(0.0, taken - own_ticks) / per_core


def idle_cores(cores: set[int], seconds: float = SAMPLE_SECONDS) -> float:
    """The cores of ``cores`` that other processes leave free, sampled over ``seconds`` (``free_cores``)."""
    before, own = _core_times(cores), _own_ticks()
    time.sleep(seconds)
    return free_cores(before, _core_times(cores), _own_ticks() - own, _niced_is_free())


def policy_threads(cores: int, idle: float) -> int:
    """Threads for ``cores`` usable cores of which ``idle`` (a sum of free shares) are free: the free cores
    rounded at ``IDLE_SHARE``, at least 1, at most ``cores``."""
    return max(1, min(cores, int(idle + IDLE_SHARE)))


class ThreadPolicy:
    """Keeps torch's threads at ``policy_threads`` of the free cores: ``check()`` measures them since the last
    check, when at least ``interval`` seconds have passed (else it does nothing)."""

    def __init__(self, cores: set[int], most: int, interval: float = RESAMPLE_SECONDS, clock=time.monotonic):
        self.cores, self.most, self.interval, self.clock = cores, most, interval, clock
        self.niced_is_free = _niced_is_free()
        self._mark()

    def _mark(self) -> None:
        self.time, self.core_times, self.own = self.clock(), _core_times(self.cores), _own_ticks()

    def check(self) -> int:
        """Re-measure (if due), set torch's thread count and return it."""
        import torch

        if self.clock() - self.time >= self.interval:
            before, own = self.core_times, self.own
            self._mark()
            idle = free_cores(before, self.core_times, self.own - own, self.niced_is_free)
            threads = policy_threads(self.most, idle)
            if threads != torch.get_num_threads():
                torch.set_num_threads(threads)
                logger.debug("torch threads: %d (%.1f of %d cores free)", threads, idle, len(self.cores))
        return torch.get_num_threads()


_active: list[ThreadPolicy] = []
_most: list[int] = []
"""The policy in force (at most one), and torch's thread count before the first policy changed it."""


def apply_thread_policy(threads: int | None = None) -> int:
    """Set torch's thread count to ``threads`` when given, else by the module's rule (unless ``OMP_NUM_THREADS``
    is set) and keep it there during the command's loops; return the count set now."""
    import torch

    stop_thread_policy()
    if threads:
        torch.set_num_threads(threads)
        return threads
    if os.environ.get("OMP_NUM_THREADS"):
        return torch.get_num_threads()
    cores = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else set(range(os.cpu_count() or 1))
    _most[:] = _most or [torch.get_num_threads()]
    most = min(len(cores), _most[0])
    try:
        idle = idle_cores(cores)
        policy = ThreadPolicy(cores, most)
    except (OSError, ValueError, IndexError):  # no /proc (not Linux): keep torch's default
        return torch.get_num_threads()
    threads = policy_threads(most, idle)
    torch.set_num_threads(threads)
    logger.debug("torch threads: %d (%.1f of %d cores free)", threads, idle, len(cores))
    _active.append(policy)
    on_step(policy.check)
    return threads


def stop_thread_policy() -> None:
    """End the checks during loops (the thread count stays as it is): at the end of a command."""
    for policy in _active:
        remove_step_hook(policy.check)
    _active.clear()


def _niced_is_free() -> bool:
    """Whether niced time is another process's that yields to this one: this process is not niced itself."""
    return os.getpriority(os.PRIO_PROCESS, 0) <= 0
