"""A training worker that dies once (test-only): the production loop carries no fault hook.

``crash_once(after_steps)`` wraps ``train_worker``: on its first attempt (no checkpoint to resume
from) the worker exits hard at the first checkpoint report at or after that step, as a killed
process would; Ray Train restarts it from that checkpoint. Pickled by value, so Ray's worker
processes need not import the tests."""

from __future__ import annotations

import os
import sys

import ray.cloudpickle

from tracklmm.training.loop import train_worker

ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])


class _DiesOnce:
    def __init__(self, session, after_steps: int):
        self._session, self._after_steps = session, after_steps
        self._first_attempt = session.get_checkpoint() is None

    def __getattr__(self, name):
        return getattr(self._session, name)

    def report(self, metrics, checkpoint=None):
        self._session.report(metrics, checkpoint=checkpoint)
        if self._first_attempt and metrics["step"] >= self._after_steps:
            os._exit(1)


def crash_once(after_steps: int):
    def worker(config: dict) -> None:
        import ray.train

        train_worker(config, session=_DiesOnce(ray.train, after_steps))

    return worker
