"""How busy the host was during a run, and with what (tests only: figure 6's suite record).

The suite is CPU-bound on 2 cores, so its wall time is about its processes' CPU seconds over the
cores, plus whatever else the host spent meanwhile (its kernel threads, interrupts, a hypervisor's
steal). Two snapshots of /proc (Linux) tell them apart: the host's busy time from /proc/stat and
the kernel threads' own CPU from their /proc/<pid>/stat (flag PF_KTHREAD). Deltas, not totals: a
kernel thread's counters run from the host's boot."""

from __future__ import annotations

import os
import time
from collections import defaultdict
from pathlib import Path

PF_KTHREAD = 0x00200000
CLOCK_TICKS = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100


def snapshot() -> dict | None:
    """The host's CPU counters now; None where there is no /proc/stat."""
    try:
        fields = Path("/proc/stat").read_text().splitlines()[0].split()[1:]
    except OSError:
        return None
    user, nice, system, idle, iowait, irq, softirq, steal = (int(value) for value in fields[:8])
    return {
        "time": time.monotonic(),
        "processes": user + nice + system,  # kernel threads' time is in system: taken out below
        "interrupts": irq + softirq,
        "steal": steal,
        "kernel_threads": _kernel_threads(),
    }


def _kernel_threads() -> dict[int, tuple[str, int]]:
    """pid -> (name, user + system clock ticks) of every kernel thread."""
    threads = {}
    for proc in Path("/proc").iterdir():
        if not proc.name.isdigit():
            continue
        try:
            stat = (proc / "stat").read_text()
        except OSError:  # exited since the listing
            continue
        name, rest = stat.split("(", 1)[1].rsplit(")", 1)
        fields = rest.split()  # fields[0] is the state, the 3rd field of the file
        if int(fields[6]) & PF_KTHREAD:
            threads[int(proc.name)] = (name, int(fields[11]) + int(fields[12]))
    return threads


def usage(before: dict | None, after: dict | None, busiest: int = 3) -> dict | None:
    """Core-seconds between two snapshots: the host's processes (the suite's and any other user
    process), its kernel (kernel threads, interrupts) and time stolen by the hypervisor; with the
    mean busy cores and the busiest kernel threads."""
    if before is None or after is None:
        return None
    wall = after["time"] - before["time"]
    threads: dict[str, float] = defaultdict(float)  # by name: kworkers come and go under the same names
    for pid, (name, ticks) in after["kernel_threads"].items():
        threads[name] += (ticks - before["kernel_threads"].get(pid, (name, 0))[1]) / CLOCK_TICKS
    kernel_threads = sum(threads.values())
    processes = (after["processes"] - before["processes"]) / CLOCK_TICKS - kernel_threads
    kernel = kernel_threads + (after["interrupts"] - before["interrupts"]) / CLOCK_TICKS
    top = sorted((item for item in threads.items() if item[1] > 0), key=lambda item: -item[1])[:busiest]
    return {
        "cores": os.cpu_count(),
        "busy_cores": round((processes + kernel) / wall, 2) if wall > 0 else None,
        "processes_core_s": round(processes, 1),
        "kernel_core_s": round(kernel, 1),
        "steal_core_s": round((after["steal"] - before["steal"]) / CLOCK_TICKS, 1),
        "busiest_kernel_threads": [f"{name} {seconds:.1f} s" for name, seconds in top],
    }
