"""The suite's record of its host (figure 6): the host's processes apart from its kernel."""

from __future__ import annotations

import os
import time
from pathlib import Path

import pytest
from host_load import CLOCK_TICKS, snapshot, usage


def test_kernel_threads_are_taken_out_of_the_processes_time():
    tick = 1 / CLOCK_TICKS
    before = {"time": 0.0, "processes": 1000, "interrupts": 10, "steal": 0, "kernel_threads": {5: ("kdamond.0", 100)}}
    after = {
        "time": 10.0,
        "processes": 1000 + round(15 / tick),
        "interrupts": 10 + round(0.1 / tick),
        "steal": round(0.2 / tick),
        "kernel_threads": {5: ("kdamond.0", 100 + round(5 / tick)), 7: ("kworker/0:1", round(0.5 / tick))},
    }
    host = usage(before, after)
    assert host["processes_core_s"] == 9.5 and host["kernel_core_s"] == 5.6 and host["steal_core_s"] == 0.2
    assert host["busy_cores"] == 1.51
    assert host["busiest_kernel_threads"] == ["kdamond.0 5.0 s", "kworker/0:1 0.5 s"]
    assert usage(None, after) is None


@pytest.mark.skipif(not Path("/proc/stat").exists(), reason="no /proc: the record says nothing of the host")
def test_this_process_counts_as_a_process_and_kthreadd_as_a_kernel_thread():
    before = snapshot()
    spent = time.process_time()
    while time.process_time() - spent < 0.5:
        pass
    after = snapshot()
    host = usage(before, after)
    wall = after["time"] - before["time"]
    assert 0.45 <= host["processes_core_s"] <= os.cpu_count() * wall + 0.1
    assert 0 <= host["kernel_core_s"] <= os.cpu_count() * wall + 0.1
    assert os.getpid() not in after["kernel_threads"]
    kthreadd = Path("/proc/2/stat")  # the kernel's thread starter, where this /proc shows the host's
    assert (2 in after["kernel_threads"]) == (kthreadd.exists() and "(kthreadd)" in kthreadd.read_text())
