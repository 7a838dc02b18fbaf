"""Shared fixtures: a micro synthetic world generated once per session, params helpers."""

from __future__ import annotations

import copy
import json
from pathlib import Path

import pytest
import yaml

from tracklmm import env

env.configure()

REPO = Path(__file__).resolve().parents[1]

MICRO_WORLD = {
    # Six scenes, one of each ego scenario (seed 0 cycles them in order), short but with a full window.
    "scenes": {"train": 3, "val": 2, "test": 1},
    "samples_per_scene": 12,
    "objects_per_scene": {"min": 8, "max": 12},
}


def deep_update(base: dict, changes: dict) -> dict:
    out = copy.deepcopy(base)
    for key, value in changes.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = deep_update(out[key], value)
        else:
            out[key] = value
    return out


def default_params_dict() -> dict:
    return yaml.safe_load((REPO / "params.yaml").read_text())


def write_params(path: Path, changes: dict) -> Path:
    path.write_text(yaml.safe_dump(deep_update(default_params_dict(), changes)))
    return path


@pytest.fixture(scope="session")
def micro_world(tmp_path_factory) -> Path:
    """The prepare stage's output for a micro world; returns its directory (index.json inside)."""
    from tracklmm.config import parse_params
    from tracklmm.data.prepare import run_prepare

    out = tmp_path_factory.mktemp("micro") / "prepared"
    params = parse_params(deep_update(default_params_dict(), {"prepare": {"out_dir": str(out), "synthetic": MICRO_WORLD}}))
    run_prepare(params, progress=False)
    return out


@pytest.fixture(scope="session")
def micro_index(micro_world) -> dict:
    return json.loads((micro_world / "index.json").read_text())


@pytest.fixture(scope="session")
def micro_truth(micro_world) -> dict:
    return json.loads((micro_world / "truth.json").read_text())


@pytest.fixture(scope="session")
def micro_nusc(micro_world, micro_index):
    from tracklmm.data.nuscenes_db import open_nuscenes

    return open_nuscenes(micro_world / micro_index["dataroot"], micro_index["version"])
