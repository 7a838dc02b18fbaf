"""`ray job submit` of a training stage to a Ray head on 127.0.0.1 (the README's "Scaling out")."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest
import yaml
from conftest import REPO

RAY = str(Path(sys.executable).parent / "ray")


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def _stop_cluster(temp_dir: str) -> None:
    """Kill only this head's processes (`ray stop` would also kill the test session's own Ray)."""
    for proc in Path("/proc").iterdir():
        if not proc.name.isdigit():
            continue
        try:
            if temp_dir in (proc / "cmdline").read_bytes().decode(errors="replace"):
                os.kill(int(proc.name), signal.SIGKILL)
        except (OSError, ProcessLookupError):
            continue


@pytest.fixture(scope="module")
def head():
    temp_dir = tempfile.mkdtemp(prefix="rh", dir="/tmp")  # short: Ray's unix sockets live under it
    # Own ports throughout: the session's local Ray already holds the default agent port (52365).
    port, dashboard, agent = _free_port(), _free_port(), _free_port()
    # The head's job agent starts processes by name: the venv's bin must be on PATH (make test puts it there).
    env = {
        **os.environ,
        "RAY_USAGE_STATS_ENABLED": "0",
        "PATH": f"{Path(sys.executable).parent}:{os.environ.get('PATH', '')}",
    }
    env.pop("RAY_TMPDIR", None)  # this head has its own --temp-dir
    started = subprocess.run(
        [
            RAY,
            "start",
            "--head",
            "--node-ip-address",
            "127.0.0.1",
            "--port",
            str(port),
            "--dashboard-host",
            "127.0.0.1",
            "--dashboard-port",
            str(dashboard),
            "--dashboard-agent-listen-port",
            str(agent),
            "--num-cpus",
            "2",
            "--disable-usage-stats",
            "--temp-dir",
            temp_dir,
        ],
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    if started.returncode != 0:
        _stop_cluster(temp_dir)
        pytest.fail(f"ray start failed: {started.stdout[-1500:]} {started.stderr[-1500:]}")
    try:
        yield f"http://127.0.0.1:{dashboard}", env
    finally:
        _stop_cluster(temp_dir)


@pytest.mark.timeout(400)
def test_job_submit_runs_a_training_stage_on_the_head(head, micro_trained, micro_params, tmp_path):
    """The finetuning stage as a Ray job: it joins the head (address auto), trains, writes its
    checkpoint and its MLflow run where the params say."""
    address, env = head
    out = tmp_path / "finetuned"
    params = micro_params.model_dump(mode="json")
    params["training"]["ray"].update(address="auto", num_workers=1)  # DDP is tested in-session: one worker start less
    params["training"]["finetuning"]["out_dir"] = str(out)
    params["training"]["metrics_dir"] = str(tmp_path / "metrics")
    params["mlflow"]["ablation"] = "cluster-test"
    params_file = tmp_path / "params.yaml"
    params_file.write_text(yaml.safe_dump(params))
    runtime = {"env_vars": {"MLFLOW_TRACKING_URI": os.environ["MLFLOW_TRACKING_URI"]}}
    submit = [
        RAY,
        "job",
        "submit",
        "--address",
        address,
        "--working-dir",
        str(REPO),
        "--runtime-env-json",
        json.dumps(runtime),
        "--",
        "python",
        "stages/finetuning.py",
        "--params",
        str(params_file),
        "--variant",
        "image",
    ]
    deadline = time.monotonic() + 90
    while True:  # the head's job agent comes up some seconds after `ray start` returns
        job = subprocess.run(submit, env=env, capture_output=True, text=True, timeout=360)
        if "No available agent" not in job.stderr or time.monotonic() > deadline:
            break
        time.sleep(3)
    assert job.returncode == 0, job.stdout[-3000:] + job.stderr[-3000:]
    assert "succeeded" in job.stdout.lower()
    assert (out / "image" / "checkpoint" / "config.json").is_file()
    summary = json.loads((tmp_path / "metrics" / "finetuning-image.json").read_text())
    assert summary["steps"] >= 1 and summary["variant"] == "image"

    from mlflow.tracking import MlflowClient

    client = MlflowClient()
    experiment = client.get_experiment_by_name(micro_params.mlflow.experiment)
    runs = client.search_runs([experiment.experiment_id], "tags.ablation = 'cluster-test'")
    assert [r.data.tags["variant"] for r in runs] == ["image"]
