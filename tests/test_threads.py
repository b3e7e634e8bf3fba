"""Thread policy (gsff_plugin.cli.threads): free cores to torch threads, re-checked during loops; the environment's
setting wins."""

import os
import time

import pytest
import torch

from gsff_plugin import cli
from gsff_plugin import progress as progress_module
from gsff_plugin.cli import threads


def test_threads_are_the_idle_cores_rounded_at_half_at_least_one_at_most_the_cores():
    assert threads.policy_threads(2, 0.0) == 1
    assert threads.policy_threads(2, 0.4) == 1
    assert threads.policy_threads(2, 1.0) == 1
    assert threads.policy_threads(2, 1.5) == 2
    assert threads.policy_threads(2, 2.0) == 2
    assert threads.policy_threads(8, 5.2) == 5
    assert threads.policy_threads(1, 3.0) == 1


def test_policy_sets_torch_from_the_sampled_idle_cores(monkeypatch):
    before = torch.get_num_threads()
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    try:
        monkeypatch.setattr(threads, "idle_cores", lambda cores: 0.2)
        assert threads.apply_thread_policy() == 1 == torch.get_num_threads()
        monkeypatch.setenv("OMP_NUM_THREADS", "3")
        torch.set_num_threads(2)
        assert threads.apply_thread_policy() == 2 == torch.get_num_threads()
        assert threads.apply_thread_policy(1) == 1 == torch.get_num_threads()  # asked for: neither rule applies
    finally:
        threads.apply_thread_policy(before)


def test_idle_cores_reads_this_machines_cores():
    cores = os.sched_getaffinity(0)
    idle = threads.idle_cores(cores, seconds=0.05)
    assert 0.0 <= idle <= len(cores) + 1e-9


def test_free_cores_leaves_out_this_process_and_niced_processes():
    # two cores over 100 ticks each: core 0 fully busy, core 1 busy 30 ticks
    before = {0: (0, 0, 0), 1: (0, 0, 0)}
    after = {0: (0, 0, 100), 1: (70, 0, 100)}
    assert threads.free_cores(before, after, own_ticks=0) == pytest.approx(2 - 1.3)
    assert threads.free_cores(before, after, own_ticks=100) == pytest.approx(2 - 0.3)  # the busy core was ours
    assert threads.free_cores(before, after, own_ticks=200) == pytest.approx(2.0)  # never more than all
    niced = {0: (0, 100, 100), 1: (70, 0, 100)}  # core 0 busy with a niced process
    assert threads.free_cores(before, niced, own_ticks=0) == pytest.approx(2 - 0.3)
    assert threads.free_cores(before, niced, own_ticks=0, niced_is_free=False) == pytest.approx(2 - 1.3)
    assert threads.free_cores(after, after, own_ticks=0) == 2.0  # no time passed


def test_own_ticks_are_this_processs_cpu_time():
    start_ticks, start = threads._own_ticks(), time.process_time()
    while time.process_time() - start < 0.5:  # spin half a second of CPU time
        pass
    ticks = threads._own_ticks() - start_ticks
    hz = os.sysconf("SC_CLK_TCK")
    assert abs(ticks / hz - (time.process_time() - start)) < 0.05


class FakeMachine:
    """Two cores whose tick counters advance as told: ``run(seconds, others, own)`` busy cores."""

    def __init__(self):
        self.now, self.idle, self.total, self.own = 0.0, 0, 0, 0

    def run(self, seconds, others, own):
        ticks = int(seconds * 100)
        self.now += seconds
        self.total += ticks
        self.idle += int(ticks * (2 - others - own) / 2)
        self.own += int(ticks * own)

    def core_times(self, cores):
        return {core: (self.idle, 0, self.total) for core in cores}


def test_the_policy_follows_another_process_starting_and_ending(monkeypatch):
    machine = FakeMachine()
    monkeypatch.setattr(threads, "_core_times", machine.core_times)
    monkeypatch.setattr(threads, "_own_ticks", lambda: machine.own)
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        policy = threads.ThreadPolicy({0, 1}, most=2, interval=2.0, clock=lambda: machine.now)
        machine.run(3.0, others=0.0, own=2.0)  # alone: both cores are this process's
        assert policy.check() == 2
        machine.run(3.0, others=0.7, own=1.3)  # another process takes a core's share
        assert policy.check() == 1 == torch.get_num_threads()
        machine.run(1.0, others=0.0, own=1.0)  # gone, but checked again only after 2 s
        assert policy.check() == 1
        machine.run(1.5, others=0.0, own=1.0)
        assert policy.check() == 2 == torch.get_num_threads()
    finally:
        torch.set_num_threads(before)


def test_progress_runs_the_step_hooks_before_each_item():
    seen = []
    hook = progress_module.on_step(lambda: seen.append(len(items)))
    items = []
    try:
        for item in progress_module.progress(range(3), desc="probe"):
            items.append(item)
    finally:
        progress_module.remove_step_hook(hook)
    assert seen == [0, 1, 2] and items == [0, 1, 2]
    assert list(progress_module.progress(range(2), desc="probe")) == [0, 1]
    assert seen == [0, 1, 2]  # removed


def test_the_command_line_policy_checks_during_loops_and_only_once(monkeypatch):
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    monkeypatch.setattr(threads, "idle_cores", lambda cores: 2.0)
    before = torch.get_num_threads()
    try:
        threads.apply_thread_policy()
        threads.apply_thread_policy()
        assert len(threads._active) == 1 and progress_module._STEP_HOOKS.count(threads._active[0].check) == 1
        threads.apply_thread_policy(1)  # a count asked for: no policy during the loops
        assert threads._active == [] and torch.get_num_threads() == 1
        threads.apply_thread_policy()
        threads.stop_thread_policy()  # the end of a command
        assert threads._active == [] and progress_module._STEP_HOOKS == []
    finally:
        threads.apply_thread_policy(before)


def test_a_command_run_in_process_leaves_no_policy_behind(monkeypatch, tmp_path):
    seen = []
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    def stop():
        seen.append(list(threads._active))
        threads.stop_thread_policy()

    monkeypatch.setattr(cli, "stop_thread_policy", stop)
    before = torch.get_num_threads()
    try:
        missing = tmp_path / "missing"
        code = cli.main(["build", "--colmap", str(missing), "--images", str(missing), "--gaussians",
                         str(missing / "g.ply"), "--out", str(tmp_path / "map")])
        assert code == cli.EXIT_USER_ERROR
        assert len(seen) == 1 and len(seen[0]) == 1  # the command had a policy, and it ended with the command
        assert threads._active == [] and progress_module._STEP_HOOKS == []
    finally:
        threads.apply_thread_policy(before)
