"""Thread policy (gsff_plugin.cli.threads): idle cores to torch threads, the environment's setting wins."""

import os

import torch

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
        torch.set_num_threads(before)


def test_idle_cores_reads_this_machines_cores():
    cores = os.sched_getaffinity(0)
    idle = threads.idle_cores(cores, seconds=0.05)
    assert 0.0 <= idle <= len(cores) + 1e-9
