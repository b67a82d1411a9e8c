"""deploy/host_cpu.py: the machine's idle and steal time from /proc/stat."""

from __future__ import annotations

import pytest

from deploy.host_cpu import StealWindow, steal_share, system_cpu


def test_steal_share_is_a_percentage_of_all_cpus_time() -> None:
    assert steal_share(0.8, 2.0, cpus=2) == pytest.approx(20.0)
    assert steal_share(0.0, 2.0, cpus=2) == 0.0
    assert steal_share(1.0, 0.0, cpus=2) is None  # no time passed: no share


def test_system_cpu_counts_up_and_a_window_reads_a_share() -> None:
    idle, steal, _psi = system_cpu()
    window = StealWindow.begin()
    idle_after, steal_after, _ = system_cpu()
    assert 0.0 <= idle <= idle_after and 0.0 <= steal <= steal_after
    share = window.share()
    assert share is not None and 0.0 <= share <= 100.0
