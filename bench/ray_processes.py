"""Benchmark (not a test): CPU seconds of every process during one Ray Train fit, to show where
Ray Train's cost goes on 2 cores (the worker vs Ray's own actors and daemons).

    python bench/ray_processes.py --examples 1280    (after `dvc repro tracking`)

The fine-tuning training_rate.py times (`bench_run`), one 2-thread worker;
/proc is sampled every 0.5 s while the fit runs.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))

from tracklmm import env

env.configure()

from training_rate import bench_run  # noqa: E402

from tracklmm.training.launcher import fit, init_ray  # noqa: E402


def cpu_seconds() -> dict[int, tuple[str, str, float]]:
    """pid -> (command line, kernel name, user + system CPU seconds so far)."""
    out = {}
    for proc in Path("/proc").iterdir():
        if not proc.name.isdigit():
            continue
        try:
            stat = (proc / "stat").read_text()
            cmdline = (proc / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace").strip()
        except OSError:
            continue
        comm, fields = stat.split("(", 1)[1].rsplit(")", 1)
        fields = fields.split()
        out[int(proc.name)] = (cmdline[:70], comm, (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK"))
    return out


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--examples", type=int, default=1280)
    args = parser.parse_args()
    config, examples, *_ = bench_run(args.examples)
    init_ray(None, 2)
    before, last, done = cpu_seconds(), {}, threading.Event()

    def sample() -> None:  # a process that exits mid-fit keeps its last reading and command line
        while not done.is_set():
            for pid, (cmdline, comm, cpu) in cpu_seconds().items():
                last[pid] = (cmdline or last.get(pid, ("",))[0], comm, cpu)
            time.sleep(0.5)

    sampler = threading.Thread(target=sample)
    sampler.start()
    start = time.perf_counter()
    _, metrics, _ = fit(
        "ray-processes",
        dataclasses.replace(config, tag=f"probe-{time.time()}", cpus_per_worker=2),
        num_workers=1,
        use_gpu=False,
        cpus_per_worker=2,
        max_failures=0,
        runs_dir="runs/bench",
    )
    wall = time.perf_counter() - start
    done.set()
    sampler.join()
    # a kernel thread has no command line: its kernel name in brackets, as ps shows it
    used = sorted(
        (
            (cpu - before.get(pid, ("", "", 0.0))[2], cmdline or f"[{comm}]")
            for pid, (cmdline, comm, cpu) in last.items()
        ),
        reverse=True,
    )
    print(
        json.dumps(
            {
                "examples": len(examples),
                "fit_wall_s": round(wall, 1),
                "loop_s": round(len(examples) / metrics["samples_per_s"], 1),
                "cpu_s_by_process": [[round(cpu, 2), name] for cpu, name in used[:12] if cpu > 0.05],
            }
        )
    )


if __name__ == "__main__":
    main()
