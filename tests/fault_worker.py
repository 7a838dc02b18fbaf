"""Training workers that die or wait on cue (test-only): the production loop carries no fault hook.

``faulty(mark, crash_after=(), hold_at=None)`` wraps ``train_worker``. Each rank exits hard, as a
killed process would, at its first checkpoint report at or after each step of ``crash_after`` in
turn, once Ray Train has registered that checkpoint (a restart resumes from the last registered
one, and the controller takes a report in a poll later: a worker that died at once was restarted
from the one before). A file beside ``mark`` counts the rank's deaths, so the restarted workers go
on to the next step, and lists the first step each of its attempts reported, so a test can tell a
resumed attempt from one that started over.
``hold_at``: once every crash is behind it, the worker stops at that step's report and waits
there, so that a test kills the stage at a known step (on an idle machine a run was three steps
past the registered one by the time a poll saw it). Pickled by value, so Ray's worker processes
need not import the tests. Run as a script, it is the base stage with such workers:
``python tests/fault_worker.py --params P --mark PATH [--crash-after N ...] [--hold-at M]``."""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

import ray.cloudpickle

from tracklmm.training.loop import train_worker

ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])


def registered_step(snapshot: Path) -> int:
    """The optimiser step of the newest checkpoint Ray Train has registered, from its checkpoint
    manager's snapshot file (0: none yet); a restart or rerun resumes from it, not from the newest
    checkpoint folder on disk."""
    try:
        latest = json.loads(snapshot.read_text()).get("latest_checkpoint_result") or {}
    except (OSError, ValueError):  # not written yet, or being written
        return 0
    return int(latest.get("metrics", {}).get("step", 0))


def _rank_file(mark: str | Path, rank: int) -> Path:
    return Path(f"{mark}.rank{rank}")


def _rank_state(mark: str | Path, rank: int) -> dict:
    """What ``rank``'s workers recorded so far (nothing yet: no deaths, no attempts)."""
    path = _rank_file(mark, rank)
    return json.loads(path.read_text()) if path.exists() else {"deaths": 0, "first_steps": []}


def attempts(mark: str | Path, rank: int) -> list[int]:
    """The first step each attempt of ``rank`` reported (one entry per attempt that reported)."""
    return _rank_state(mark, rank)["first_steps"]


class _Faulty:
    def __init__(self, session, mark: str, crash_after: tuple[int, ...], hold_at: int | None):
        self._session, self._crash_after, self._hold_at = session, crash_after, hold_at
        rank = session.get_context().get_world_rank()
        self._mark, self._state = _rank_file(mark, rank), _rank_state(mark, rank)
        self._reported = False

    def __getattr__(self, name):
        return getattr(self._session, name)

    def report(self, metrics, checkpoint=None):
        self._session.report(metrics, checkpoint=checkpoint)
        step, deaths = metrics["step"], self._state["deaths"]
        if not self._reported:
            self._reported = True
            self._state["first_steps"].append(step)
            self._save()
        if deaths < len(self._crash_after) and step >= self._crash_after[deaths]:
            self._state["deaths"] = deaths + 1
            self._save()
            self._wait_until_registered(step)
            os._exit(1)
        if deaths == len(self._crash_after) and step == self._hold_at:
            while True:  # until the stage is killed
                time.sleep(1)

    def _wait_until_registered(self, step: int, timeout_s: float = 120) -> None:
        snapshot = Path(self._session.get_context().get_storage().checkpoint_manager_snapshot_path)
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and registered_step(snapshot) < step:
            time.sleep(0.05)

    def _save(self) -> None:
        partial = self._mark.with_name(self._mark.name + ".part")
        partial.write_text(json.dumps(self._state))
        partial.replace(self._mark)


def faulty(mark: str | Path, crash_after: tuple[int, ...] = (), hold_at: int | None = None):
    def worker(run) -> None:
        import ray.train

        train_worker(run, session=_Faulty(ray.train, str(mark), tuple(crash_after), hold_at))

    return worker


def _arguments(parser) -> None:
    parser.add_argument("--mark", required=True, help="where each worker counts its deaths and attempts")
    parser.add_argument("--crash-after", type=int, nargs="*", default=[], help="the steps the workers die after")
    parser.add_argument("--hold-at", type=int, help="the step the workers wait at once every crash is behind them")


if __name__ == "__main__":
    from fault_worker import faulty as importable  # this module by name: Ray pickles it by value

    from tracklmm.cli import stage_main

    raise SystemExit(
        stage_main(
            "base",
            add_arguments=_arguments,
            options=lambda args: {"worker": importable(args.mark, args.crash_after, args.hold_at)},
        )
    )
