"""Shared fixtures: a micro synthetic world generated once per session, params helpers."""

from __future__ import annotations

import copy
import json
import os
import shutil
import socket
import struct
import sys
import tempfile
import zlib
from pathlib import Path

import hypothesis
import pytest
import yaml

from tracklmm import env, pipeline

# Two xdist workers and the background pipeline share this machine's cores: one intra-op thread
# per process (Ray's training workers set their CPU share), else idle torch threads spin for a core.
os.environ.setdefault("OMP_NUM_THREADS", "1")
# Test runs never write into the repository's MLflow store.
os.environ["MLFLOW_TRACKING_URI"] = f"sqlite:///{tempfile.mkdtemp(prefix='tracklmm-mlflow-')}/mlflow.db"
env.configure()

# Property tests keep no example database in the checkout (each run draws afresh, seeded per test).
hypothesis.settings.register_profile("tracklmm", database=None)
hypothesis.settings.load_profile("tracklmm")

REPO = Path(__file__).resolve().parents[1]
WHOLE_PIPELINE = pytest.StashKey[object]()  # test_dvc.WholePipeline, in the process that started it
PIPELINE_DIR = "TRACKLMM_TEST_PIPELINE_DIR"  # the environment carries its place to xdist's workers

MICRO_WORLD = {
    # Six scenes, one of each ego scenario (seed 0 cycles them in order), short but with a full window.
    "scenes": {"train": 3, "val": 2, "test": 1, "base": 1},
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


def png_header(width: int, height: int) -> bytes:
    """A PNG whose header claims ``width`` x ``height``, with a few bytes of pixel data: what
    Pillow opens (lazily) before decoding anything."""

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(bytes(64))) + chunk(b"IEND", b"")


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing holds now (for the servers the tests start)."""
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def default_params_dict() -> dict:
    return yaml.safe_load((REPO / "params.yaml").read_text())


def write_params(path: Path, changes: dict) -> Path:
    path.write_text(yaml.safe_dump(deep_update(default_params_dict(), changes)))
    return path


def processes_with(marker: str) -> list[str]:
    """Live processes whose environment has TRACKLMM_TEST_MARK=marker (what a command started
    inherits it, Ray's daemons and workers included): "pid name" each."""
    import psutil

    found = []
    for process in psutil.process_iter(["pid", "name"]):
        try:
            if process.environ().get("TRACKLMM_TEST_MARK") == marker:
                found.append(f"{process.info['pid']} {process.info['name']}")
        except (psutil.NoSuchProcess, psutil.AccessDenied, psutil.ZombieProcess):
            continue
    return found


def check_params(stage: str, path: Path) -> int:
    """What a stage does before any work (load and check the params and where it would write),
    and nothing else: the exit code, the one line on stderr."""
    from tracklmm.cli import guarded
    from tracklmm.config import load_params
    from tracklmm.layout import check_layout

    return guarded(stage, lambda: check_layout(load_params(path), source=str(path)))


@pytest.fixture(scope="session")
def micro_params(tmp_path_factory):
    """Default params with the micro world, every output under one temporary directory."""
    from tracklmm.config import parse_params

    root = tmp_path_factory.mktemp("micro")
    return parse_params(
        deep_update(
            default_params_dict(),
            {
                "prepare": {"out_dir": str(root / "prepared"), "synthetic": MICRO_WORLD},
                "annotation": {
                    "out": str(root / "annotation" / "qa.json"),
                    "stats": str(root / "metrics" / "annotation_stats.json"),
                    "splits": ["train", "val", "test"],
                },
                "drivelm": {
                    "out_dir": str(root / "drivelm"),
                    "stats": str(root / "metrics" / "drivelm_stats.json"),
                },
                "tracking": {
                    "out_dir": str(root / "tracking"),
                    "metrics": str(root / "metrics" / "tracking.json"),
                },
                "training": {
                    "feature_cache": str(root / "clip_cache"),
                    "runs_dir": str(root / "ray"),
                    "max_examples": 96,
                    "metrics_dir": str(root / "metrics" / "training"),
                    "ray": {"num_workers": 2, "cpus_per_worker": 1},  # two workers: DDP and restarts (base)
                    "base": {
                        "out_dir": str(root / "models" / "base"),
                        "epochs": 1,
                        "batch_size": 8,
                        "checkpoint_every": 2,
                        "vocab_size": 600,
                        "max_length": 160,
                    },
                    "pretraining": {
                        "out_dir": str(root / "models" / "pretrained"),
                        "epochs": 1,
                        "batch_size": 8,
                        "checkpoint_every": 2,
                        "max_length": 160,
                    },
                    "finetuning": {
                        "out_dir": str(root / "models" / "finetuned"),
                        "epochs": 1,
                        "batch_size": 8,
                        "checkpoint_every": 2,
                        "max_length": 160,
                    },
                },
            },
        )
    )


@pytest.fixture(scope="session")
def micro_pipeline(micro_params, micro_world):
    """annotation, drivelm and tracking stages run on the micro world (their outputs in tmp)."""
    annotation = pipeline.call("annotation", micro_params, progress=False)
    drivelm = pipeline.call("drivelm", micro_params)
    tracking = pipeline.call("tracking", micro_params, progress=False)
    return {"annotation": annotation, "drivelm": drivelm, "tracking": tracking}


@pytest.fixture(scope="session")
def micro_world(micro_params) -> Path:
    """The prepare stage's output for a micro world; returns its directory (index.json inside)."""
    pipeline.call("prepare", micro_params, progress=False)
    return Path(micro_params.prepare.out_dir)


@pytest.fixture(scope="session")
def micro_simulations(micro_params, micro_world) -> dict:
    """scene token -> SceneSimulation, rebuilt from the seed: the ground truth behind the files."""
    import numpy as np

    from tracklmm.synthetic.simulation import SceneSimulation
    from tracklmm.synthetic.world import token

    seed, world = micro_params.seed, micro_params.prepare.synthetic
    sims = {}
    for index in range(world.scenes.train + world.scenes.val + world.scenes.test + world.scenes.base):
        rng = np.random.default_rng([seed, index])
        sims[token(seed, "scene", index)] = SceneSimulation.run(index, world, seed, rng)
    return sims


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


@pytest.fixture(scope="session")
def micro_trained(micro_params, micro_pipeline):
    """base (two workers, DDP, uninterrupted: test_cluster's killed and resumed run must
    end as it does), then pretraining and the tracks fine-tuning on Ray Train with one worker (the
    embedded default's layout; a worker start less each)."""
    import ray

    base = pipeline.call("base", micro_params)
    train = micro_params.training
    one_worker = micro_params.model_copy(
        update={"training": train.model_copy(update={"ray": train.ray.model_copy(update={"num_workers": 1})})}
    )
    pretrained = pipeline.call("pretraining", one_worker)
    tracks = pipeline.call("finetuning", one_worker, variant="tracks")
    yield {"base": base, "pretraining": pretrained, "tracks": tracks}
    ray.shutdown()


def _xdist_worker(config) -> bool:
    return hasattr(config, "workerinput")


def pytest_configure(config):
    """The whole pipeline's place, named by the process that may start it (pytest, or xdist's
    controller) before any worker starts: the workers inherit this environment."""
    if not _xdist_worker(config):
        os.environ[PIPELINE_DIR] = tempfile.mkdtemp(prefix="tracklmm-pipeline-")


# Tests that run last: the cluster test's two-worker fits can use both cores once the other xdist
# worker is done (the tests of its group before it run one process each); the whole pipeline's test
# waits for its `dvc repro`.
WHOLE_PIPELINE_TEST = "test_whole_pipeline_end_to_end"
CLUSTER_TEST = "test_a_killed_stage_resumes_as_a_job_on_the_head"
LAST = (CLUSTER_TEST, WHOLE_PIPELINE_TEST)
# xdist hands a worker one more unit of work (a group, or a test) each time a test of its ends with
# two or fewer of its tests left: tests of the cluster test's own group kept behind it, so that no
# other unit waits on that worker behind the group's longest test while the other worker runs dry.
KEPT_BEHIND = 2


# A test that needs one of these is slow (`make test-fast` leaves it out): the trained micro models
# (three fits), the rehearsal's route (conversion, two fits).
SLOW_FIXTURES = {"micro_trained", "route"}


def pytest_itemcollected(item):
    """As each test is collected (before ``-m`` selects): one that needs a slow fixture is slow."""
    if SLOW_FIXTURES & set(getattr(item, "fixturenames", ())):
        item.add_marker(pytest.mark.slow)


@pytest.hookimpl(trylast=True)  # after -k / -m deselection
def pytest_collection_modifyitems(session, config, items):
    """The tests that read the session's trained micro models run in one xdist worker (they are
    trained once, with their Ray session), and so do a module's tests that share a module-scoped
    fixture; ``LAST`` moves last. The whole pipeline's `dvc repro` starts now, in the background
    (by the xdist controller when there is one): the pipeline mostly waits on process starts, so
    it overlaps the rest of the suite."""
    for item in items:
        if "micro_trained" in item.fixturenames:
            item.add_marker(pytest.mark.xdist_group("micro_trained"))
        elif _uses_a_module_fixture(item):
            item.add_marker(pytest.mark.xdist_group(item.module.__name__))
    last = [item for name in LAST for item in items if item.originalname == name]
    items[:] = [item for item in items if item not in last] + last
    _keep_group_tests_behind(items, CLUSTER_TEST)
    if config.option.collectonly or not any(item.originalname == WHOLE_PIPELINE_TEST for item in items):
        return
    if not _xdist_worker(config):
        _start_pipeline(config)


def _keep_group_tests_behind(items, name: str) -> None:
    """The last ``KEPT_BEHIND`` tests of the named test's xdist group move right behind it."""
    named = next((item for item in items if item.originalname == name), None)
    group = named and named.get_closest_marker("xdist_group")
    if group is None:
        return
    kept = [item for item in items[: items.index(named)] if item.get_closest_marker("xdist_group") == group]
    for item in reversed(kept[-KEPT_BEHIND:]):
        items.remove(item)
        items.insert(items.index(named) + 1, item)


def _uses_a_module_fixture(item) -> bool:
    """A module's tests that share a module-scoped fixture run in one xdist worker: split, each
    worker would build it (the rehearsal's route, two fits, ran twice)."""
    info = getattr(item, "_fixtureinfo", None)
    return info is not None and any(
        definition.scope == "module" for definitions in info.name2fixturedefs.values() for definition in definitions
    )


@pytest.hookimpl(optionalhook=True)
def pytest_xdist_node_collection_finished(node, ids):
    """The xdist controller: a worker's collection holds the whole-pipeline test."""
    if not node.config.option.collectonly and any(n.endswith(f"::{WHOLE_PIPELINE_TEST}") for n in ids):
        _start_pipeline(node.config)


def _start_pipeline(config) -> None:
    if WHOLE_PIPELINE in config.stash:
        return
    from test_dvc import WholePipeline

    config.stash[WHOLE_PIPELINE] = WholePipeline.start(Path(os.environ[PIPELINE_DIR]))


def pytest_sessionfinish(session, exitstatus):
    """Stop this process's Ray, and the background pipeline if its test did not wait for it."""
    ray = sys.modules.get("ray")  # imported by the tests that ran Ray, if any
    if ray is not None and ray.is_initialized():
        ray.shutdown()  # now: an xdist worker (and its Ray) lives on, idle, until the last one is done
    if WHOLE_PIPELINE in session.config.stash:
        session.config.stash[WHOLE_PIPELINE].stop()
    elif not _xdist_worker(session.config):  # its place, named but not used
        shutil.rmtree(os.environ[PIPELINE_DIR], ignore_errors=True)
