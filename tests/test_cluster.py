"""`ray job submit` of a training stage to a Ray head on 127.0.0.1 (the README's "Scaling out"),
resuming a local run of it that was interrupted."""

from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from pathlib import Path

import psutil
import pytest
import torch
import yaml
from conftest import REPO, free_port, processes_with
from fault_worker import attempts, registered_step
from safetensors.torch import load_file

RAY = str(Path(sys.executable).parent / "ray")


class RayHead:
    """`ray start --head` on 127.0.0.1 with its own ports, temp dir and dashboard (the job API),
    started in a thread of its own so that it comes up beside the test's local run; ``ready()``
    waits for it and raises RuntimeError with Ray's output if it failed. ``env``: the head's
    environment, which its workers inherit. Ray 2.61 heads require an auth token
    (~/.ray/auth_token): made first where HOME has none."""

    def __init__(self, env: dict):
        self.temp_dir = tempfile.mkdtemp(prefix="rh", dir="/tmp")  # short: Ray's unix sockets live under it
        self.dashboard_port = free_port()
        # The head's job agent starts processes by name: the venv's bin must be on PATH.
        self.env = {**env, "RAY_USAGE_STATS_ENABLED": "0", "PATH": f"{Path(sys.executable).parent}:{env['PATH']}"}
        # Its raylet waits two minutes for its agents (Ray's default ~15 s runs out on 2 loaded cores).
        self.env["RAY_agent_register_timeout_ms"] = "120000"
        self.env.pop("RAY_TMPDIR", None)  # this head has its own --temp-dir
        self._failure: str | None = None
        self._starting = threading.Thread(target=self._start, daemon=True)
        self._starting.start()

    def _start(self) -> None:
        command = [RAY, "start", "--head", "--node-ip-address", "127.0.0.1", "--port", str(free_port())]
        command += ["--dashboard-host", "127.0.0.1", "--dashboard-port", str(self.dashboard_port)]
        # Own ports throughout: another Ray on this machine may hold the default agent port (52365).
        command += ["--dashboard-agent-listen-port", str(free_port()), "--num-cpus", "2"]
        command += ["--disable-usage-stats", "--temp-dir", self.temp_dir]
        token = subprocess.run([RAY, "get-auth-token", "--generate"], env=self.env, capture_output=True, timeout=60)
        if token.returncode != 0:
            self._failure = f"ray get-auth-token --generate failed: {token.stderr.decode()[-1500:]}"
            return
        started = subprocess.run(command, env=self.env, capture_output=True, text=True, timeout=120)
        if started.returncode != 0:
            self._failure = f"ray start failed: {started.stdout[-1500:]} {started.stderr[-1500:]}"

    def ready(self) -> None:
        self._starting.join()
        if self._failure:
            raise RuntimeError(self._failure)

    @property
    def job_address(self) -> str:
        """What `ray job submit --address` takes."""
        return f"http://127.0.0.1:{self.dashboard_port}"

    def stop(self) -> None:
        """Kill this head's processes and every process they started (`ray stop` would kill every Ray
        on the machine). The agents rename themselves (``ray::DashboardAgent``), so their command
        lines do not name the temp dir; an agent left behind spins a core for a minute. The whole
        tree is listed before any kill: an orphan's parent is no longer its head's."""
        self._starting.join()
        doomed = set()
        for proc in psutil.process_iter(["cmdline"]):
            if self.temp_dir in " ".join(proc.info["cmdline"] or []):
                with contextlib.suppress(psutil.NoSuchProcess):
                    doomed |= {proc, *proc.children(recursive=True)}
        for proc in doomed:
            with contextlib.suppress(psutil.NoSuchProcess):
                proc.kill()
        shutil.rmtree(self.temp_dir, ignore_errors=True)


@pytest.fixture(scope="module")
def head():
    """A head coming up: the test waits for it (``ready()``) where it first needs it."""
    head = RayHead(dict(os.environ))
    try:
        yield head
    finally:
        head.stop()


def _registered_step(runs: Path) -> int:
    """The step the base stage's run under ``runs`` would resume from (0: none registered yet)."""
    return max([0] + [registered_step(p) for p in runs.glob("base-image-*/checkpoint_manager_snapshot.json")])


@pytest.mark.slow
@pytest.mark.timeout(400)
def test_an_interrupted_stage_resumes_as_a_job_on_the_head(head, trained_params, tmp_path):
    """A local base stage (two workers, DDP) gets SIGTERM once its workers have checkpointed step 2
    (where they wait): it ends as any stage ends, its last line ``base: interrupted``, exit 143, no
    traceback and none of Ray's signal dump, no output, and no process it started (Ray's daemons,
    Train's controller and workers) outlives it. Then the same stage as a Ray job on the head (the
    README's "Scaling out"): it joins the head (address auto), resumes from step 2 with both ranks
    and says so, and ends with the tensors and the loss curve of the whole pipeline's
    uninterrupted base stage (the same params but for paths), every step once; it logs its MLflow
    run where the params say, and the interrupted run (MLflow off) logged none. (SIGINT takes the
    same way out: test_outputs checks it on prepare. A worker that dies inside a fit: test_faults.)"""
    out = tmp_path / "base"
    raw = trained_params.model_dump(mode="json")
    raw["training"]["base"].update(out_dir=str(out))
    raw["training"].update(metrics_dir=str(tmp_path / "metrics"), runs_dir=str(tmp_path / "ray"))
    raw["mlflow"].update(enabled=False)  # an interrupted run would stay RUNNING in the store
    local = tmp_path / "local.yaml"
    local.write_text(yaml.safe_dump(raw))
    raw["mlflow"].update(enabled=True, ablation="cluster-test")
    raw["training"]["ray"]["address"] = "auto"  # neither is part of the run's name: the job resumes it
    on_head = tmp_path / "params.yaml"
    on_head.write_text(yaml.safe_dump(raw))
    held_at = trained_params.training.base.checkpoint_every

    from mlflow.tracking import MlflowClient

    client = MlflowClient()
    experiment = client.get_experiment_by_name(trained_params.mlflow.experiment)
    logged = len(client.search_runs([experiment.experiment_id]))
    local_log, mark, marker = tmp_path / "local.log", tmp_path / "held", uuid.uuid4().hex
    holding = [sys.executable, str(REPO / "tests" / "fault_worker.py"), "--params", str(local)]
    holding += ["--mark", str(mark), "--hold-at", str(held_at)]
    with open(local_log, "w") as log:
        first = subprocess.Popen(
            holding,
            cwd=tmp_path,
            env={**os.environ, "PYTHONUNBUFFERED": "1", "TRACKLMM_TEST_MARK": marker},  # what it starts carries it
            stdout=log,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )
        try:
            deadline = time.monotonic() + 240
            while time.monotonic() < deadline and _registered_step(tmp_path / "ray") < held_at:
                assert first.poll() is None, f"the stage ended before step {held_at}: {local_log.read_text()[-3000:]}"
                time.sleep(0.05)
            first.send_signal(signal.SIGTERM)  # the stage's own process, as `kill` or a scheduler ends it
            first.wait(timeout=120)
        finally:
            if first.poll() is None:
                os.killpg(first.pid, signal.SIGKILL)
    deadline = time.monotonic() + 30
    while (left := processes_with(marker)) and time.monotonic() < deadline:
        time.sleep(0.5)
    text = local_log.read_text()
    # the stage's own lines: not Ray's actors' log, which it forwards prefixed (a controller stopped
    # mid-request logs its traceback there, Ray's business)
    ours = "\n".join(line for line in text.strip().splitlines() if not line.startswith("\x1b[36m("))
    assert first.returncode == 143 and ours.endswith("\nbase: interrupted"), text[-3000:]
    assert "Traceback" not in ours and "SIGTERM received" not in ours and "Gracefully aborting" not in ours
    assert not left and not out.exists()
    assert attempts(mark, rank=0) == attempts(mark, rank=1) == [held_at]  # no restart: stopped while held
    assert len(client.search_runs([experiment.experiment_id])) == logged
    assert "Started training worker group" in local_log.read_text()

    try:
        head.ready()
    except RuntimeError as err:
        pytest.fail(str(err))
    runtime = {"env_vars": {"MLFLOW_TRACKING_URI": os.environ["MLFLOW_TRACKING_URI"]}}
    submit = [RAY, "job", "submit", "--address", head.job_address, "--working-dir", str(REPO)]
    submit += ["--runtime-env-json", json.dumps(runtime), "--", "python", "stages/base.py", "--params", str(on_head)]
    deadline = time.monotonic() + 90
    while True:  # the head's job agent comes up some seconds after `ray start` returns
        job = subprocess.run(submit, env=head.env, capture_output=True, text=True, timeout=360)
        if "No available agent" not in job.stderr or time.monotonic() > deadline:
            break
        time.sleep(3)
    log = job.stdout + job.stderr
    assert job.returncode == 0 and "succeeded" in job.stdout.lower(), log[-6000:]
    resumed_at = re.search(r"resuming from the checkpoint at optimiser step (\d+)", log)
    assert resumed_at and resumed_at.group(1) == str(held_at), log[-3000:]
    resumed = load_file(str(out / "checkpoint" / "model.safetensors"))
    clean = load_file(str(Path(trained_params.training.base.out_dir) / "checkpoint" / "model.safetensors"))
    assert resumed.keys() == clean.keys() and all(torch.equal(resumed[k], clean[k]) for k in clean)
    summary = json.loads((tmp_path / "metrics" / "base.json").read_text())
    uninterrupted = json.loads((Path(trained_params.training.metrics_dir) / "base.json").read_text())
    assert summary["steps"] == uninterrupted["steps"]
    # the same curve, step for step: the steps before the kill, once each
    curve = (tmp_path / "metrics" / "base_loss.csv").read_text()
    assert curve == (Path(trained_params.training.metrics_dir) / "base_loss.csv").read_text() and curve.count("\n") > 2

    runs = client.search_runs([experiment.experiment_id], "tags.ablation = 'cluster-test'")
    assert [(r.data.tags["stage"], r.info.status) for r in runs] == [("base", "FINISHED")]
