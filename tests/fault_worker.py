"""A training worker that dies once (test-only): the production loop carries no fault hook.

``crash_once(after_steps, mark)`` wraps ``train_worker``: each rank exits hard at its first
checkpoint report at or after that step, as a killed process would, and leaves a file beside
``mark`` so that it dies only once (Ray Train's restarted workers, which resume from the last
checkpoint it registered, and later runs go on). ``hold_at``: the workers that come after the
crash stop at that step's report and wait there, so that a test kills the stage at a known step
(on an idle machine the run was three steps past the registered one by the time a poll saw it).
Pickled by value, so Ray's worker processes need not import the tests. Run as a script, it is
the base stage with such workers:
``python tests/fault_worker.py --params P --crash-after N --crash-mark PATH [--hold-at M]``."""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

import ray.cloudpickle

from tracklmm.training.loop import train_worker

ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])


class _DiesOnce:
    def __init__(self, session, after_steps: int, mark: str, hold_at: int | None):
        self._session, self._after_steps, self._hold_at = session, after_steps, hold_at
        self._mark = Path(f"{mark}.rank{session.get_context().get_world_rank()}")

    def __getattr__(self, name):
        return getattr(self._session, name)

    def report(self, metrics, checkpoint=None):
        self._session.report(metrics, checkpoint=checkpoint)
        if not self._mark.exists():
            if metrics["step"] >= self._after_steps:
                self._mark.touch()
                os._exit(1)
        elif metrics["step"] == self._hold_at:
            while True:  # until the stage is killed
                time.sleep(1)


def crash_once(after_steps: int, mark: str | Path, hold_at: int | None = None):
    def worker(config: dict) -> None:
        import ray.train

        train_worker(config, session=_DiesOnce(ray.train, after_steps, str(mark), hold_at))

    return worker


def _arguments(parser) -> None:
    parser.add_argument("--crash-after", type=int, required=True, help="the optimiser step the workers die after")
    parser.add_argument("--crash-mark", required=True, help="where the workers note that they died")
    parser.add_argument("--hold-at", type=int, help="the step the workers after the crash wait at")


if __name__ == "__main__":
    from fault_worker import crash_once as importable  # this module by name: Ray pickles it by value

    from tracklmm.cli import stage_main
    from tracklmm.training.stages import run_base

    raise SystemExit(
        stage_main(
            "base",
            lambda params, args: run_base(params, worker=importable(args.crash_after, args.crash_mark, args.hold_at)),
            add_arguments=_arguments,
        )
    )
