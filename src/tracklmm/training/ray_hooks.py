"""Ray worker set-up hooks: a module of its own, importing nothing heavy, because every worker
process of the local Ray (idle prestarted ones and the Train controller included) imports it at
start; in the launcher it pulled torch and the train loop into each of them."""

from __future__ import annotations

import logging
import threading

# The thread in which Train's placement-group cleaner asks the state API about the controller.
CLEANER_MONITOR_THREAD = "PlacementGroupCleanerMonitor"


def quiet_local_workers() -> None:
    """Train's placement-group cleaner asks the state API (served by the dashboard, which a local
    run does without: ~1 GB of RSS) whether the controller still lives, fails, and logs a warning
    every second of every fit (~140 lines a stage); with a second local Ray on the machine (two
    stages at once) it cannot tell which to ask and its thread dies with a traceback in the
    stage's output. A local Ray ends with its driver, so the cleaner has nothing to clean: mute
    both."""
    logging.getLogger("ray.train.v2._internal.execution.controller.placement_group_cleaner").setLevel(logging.ERROR)
    threading.excepthook = _unless_the_cleaner_monitor(threading.excepthook)


def _unless_the_cleaner_monitor(previous):
    """``previous`` for every thread but the cleaner's monitor (called once per worker process)."""

    def hook(args: threading.ExceptHookArgs) -> None:
        if args.thread is None or args.thread.name != CLEANER_MONITOR_THREAD:
            previous(args)

    return hook
