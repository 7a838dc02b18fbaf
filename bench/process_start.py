"""CPU seconds a process spends importing the model stack and exiting: what every stage, `ask`
and each Ray Train worker pays at its start. Medians of fresh interpreters; prints one JSON line.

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
{stack}
print(time.process_time(), len(sys.modules))
"""


def one_run() -> dict:
    before = os.times()
    done = subprocess.run(
        [sys.executable, "-c", PROGRAM.format(stack=STACK)],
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
    results = [one_run() for _ in range(args.repeats)]
    print(
        json.dumps(
            {
                "repeats": args.repeats,
                "stack": STACK,
                "imports_cpu_s": round(statistics.median(r["imports"] for r in results), 2),
                "exit_cpu_s": round(statistics.median(r["total"] - r["imports"] for r in results), 2),
                "total_cpu_s": round(statistics.median(r["total"] for r in results), 2),
                "modules": results[0]["modules"],
            }
        )
    )


if __name__ == "__main__":
    main()
