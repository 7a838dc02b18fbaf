"""Which params keys a stage reads (tests only): every field of a params section read while the
stage runs in this process, by its dotted key, so a test can hold them against dvc.yaml.

Reads that decide no output are left out, by the module that makes them: the layout's overlap
checks read every stage's paths, the consistency checks every knob, the MLflow helpers the run's
tags and the registered bundle's settings (MLflow's store, not a DVC output)."""

from __future__ import annotations

import sys
from contextlib import contextmanager

from tracklmm.config import Section

READS: dict[str, set[str]] = {}
NOT_INPUTS = (
    "tracklmm.layout",
    "tracklmm.config",
    "tracklmm.outputs",
    "tracklmm.runs.mlflow_runs",
    "tracklmm.runs.registry",
)


@contextmanager
def recording(stage: str, params):
    keys: dict[int, str] = {}

    def walk(section: Section, prefix: str) -> None:
        keys[id(section)] = prefix
        for name in type(section).model_fields:
            value = section.__dict__.get(name)
            if isinstance(value, Section):
                walk(value, f"{prefix}{name}.")

    walk(params, "")
    reads = READS.setdefault(stage, set())
    plain = Section.__getattribute__

    def spy(self, name):
        value = plain(self, name)
        prefix = keys.get(id(self))
        if prefix is not None and name in type(self).model_fields and not isinstance(value, Section):
            if not sys._getframe(1).f_globals.get("__name__", "").startswith(NOT_INPUTS):
                reads.add(prefix + name)
        return value

    Section.__getattribute__ = spy
    try:
        yield reads
    finally:
        del Section.__getattribute__
