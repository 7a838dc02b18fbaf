"""Ray worker set-up hooks: a module of its own, importing nothing heavy, because every worker
process of the local Ray (idle prestarted ones and the Train controller included) imports it at
start; in the launcher it pulled torch and the train loop into each of them."""

from __future__ import annotations

import logging


def quiet_local_workers() -> None:
    """Train's placement-group cleaner asks the state API (served by the dashboard, which a local
    run does without: ~1 GB of RSS) whether the controller still lives, fails, and logs a warning
    every second of every fit (~140 lines a stage). A local Ray ends with its driver, so the
    cleaner has nothing to clean: mute it."""
    logging.getLogger("ray.train.v2._internal.execution.controller.placement_group_cleaner").setLevel(logging.ERROR)
