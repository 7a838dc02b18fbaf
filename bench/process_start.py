"""CPU seconds a process spends importing the model stack and exiting, under CPython's default
collector and under env.tune_gc (what stages, `ask`, the suite and a local Ray session's workers
run with): interleaved runs, medians. Prints one JSON line.

    python bench/process_start.py [--repeats 5]

The stack is what a Train worker imports: the train loop, the LMM (transformers), ray.train.torch
and MLflow. Each run is a fresh interpreter; its CPU is the child's rusage (user + system), its
imports the CPU it reads itself right after them, its exit the rest (atexit and teardown).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys

STACK = "import tracklmm.training.loop, tracklmm.model.lmm, ray.train.torch, mlflow"
PROGRAM = """
import sys, time
{setup}
{stack}
print(time.process_time(), len(sys.modules))
"""
SETUPS = {"default": "", "tuned": "from tracklmm import env; env.tune_gc()"}


def one_run(mode: str) -> dict:
    before = os.times()
    done = subprocess.run(
        [sys.executable, "-c", PROGRAM.format(setup=SETUPS[mode], stack=STACK)],
        capture_output=True,
        text=True,
        check=True,
        env={**os.environ, "OMP_NUM_THREADS": "1"},
    )
    after = os.times()
    total = (after.children_user - before.children_user) + (after.children_system - before.children_system)
    imports, modules = done.stdout.split()
    return {"total": total, "imports": float(imports), "modules": int(modules)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    runs: dict[str, list[dict]] = {mode: [] for mode in SETUPS}
    for _ in range(args.repeats):
        for mode in SETUPS:  # interleaved: a host's speed drifts within minutes
            runs[mode].append(one_run(mode))
    out: dict = {"repeats": args.repeats, "stack": STACK}
    for mode, results in runs.items():
        out[mode] = {
            "imports_cpu_s": round(statistics.median(r["imports"] for r in results), 2),
            "exit_cpu_s": round(statistics.median(r["total"] - r["imports"] for r in results), 2),
            "total_cpu_s": round(statistics.median(r["total"] for r in results), 2),
            "modules": results[0]["modules"],
        }
    out["saved_cpu_s"] = round(out["default"]["total_cpu_s"] - out["tuned"]["total_cpu_s"], 2)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
