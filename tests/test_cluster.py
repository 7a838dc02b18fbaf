"""`ray job submit` of a training stage to a Ray head on 127.0.0.1 (the README's "Scaling out"),
resuming a local run of it that was killed with kill -9."""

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
from pathlib import Path

import psutil
import pytest
import torch
import yaml
from conftest import KILLED_THEN_RESUMED, REPO, free_port
from fault_worker import attempts, registered_step
from safetensors.torch import load_file

from tracklmm.env import LOCAL_RAY_TRAIN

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
        # A head on this machine alone, like a local session: no preemptible node, no metrics
        # dashboard, and its raylet waits for its agents as long (the suite loads the cores).
        self.env |= LOCAL_RAY_TRAIN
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


class KilledThenResumed:
    """The cluster test's runs, in the background: started by the micro models' fixture once its
    base is trained (conftest), so that they overlap the fixture's other fits and the tests after
    it instead of ending the suite alone. A local base stage (two workers, DDP) is killed with
    kill -9 as a whole (driver, its Ray, its workers) once its workers have checkpointed step
    ``held_at`` (where they wait); then a head comes up and the same stage runs on it as a Ray job.
    Its own runs and MLflow store; the fixture's CLIP cache, whose base images are all in it by
    now (computed apart, the tokens of an image may differ in the last bit)."""

    def __init__(self, micro_params, root: Path):
        self.root, self.out, self.metrics = root, root / "base", root / "metrics"
        self.held_at = micro_params.training.base.checkpoint_every
        self.store = f"sqlite:///{root / 'mlflow.db'}"
        self.local_log, self.mark = root / "local.log", root / "held"
        raw = micro_params.model_dump(mode="json")
        raw["training"]["base"].update(out_dir=str(self.out))
        raw["training"].update(metrics_dir=str(self.metrics), runs_dir=str(root / "ray"))
        raw["mlflow"].update(enabled=False)  # a killed run would stay RUNNING in the store
        self.local = root / "local.yaml"
        self.local.write_text(yaml.safe_dump(raw))
        raw["mlflow"].update(enabled=True, ablation="cluster-test")
        raw["training"]["ray"]["address"] = "auto"  # neither is part of the run's name: the job resumes it
        self.on_head = root / "params.yaml"
        self.on_head.write_text(yaml.safe_dump(raw))
        self.env = dict(os.environ)  # read here: the fixture's first fit adds to it meanwhile
        self.failure: str | None = None
        self.killed_with = self.out_after_kill = self.job = self.head = self._local = None
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        try:
            self._kill_the_local_run()
            self._submit_the_job()
        except Exception as err:  # the test reports it
            self.failure = f"{type(err).__name__}: {err}"

    def _kill_the_local_run(self) -> None:
        holding = [sys.executable, str(REPO / "tests" / "fault_worker.py"), "--params", str(self.local)]
        holding += ["--mark", str(self.mark), "--hold-at", str(self.held_at)]
        # unbuffered: its log survives the kill
        env = {**self.env, "PYTHONUNBUFFERED": "1", "MLFLOW_TRACKING_URI": self.store}
        with open(self.local_log, "w") as log:
            self._local = subprocess.Popen(
                holding, cwd=self.root, env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True
            )
        deadline = time.monotonic() + 400
        while time.monotonic() < deadline and _registered_step(self.root / "ray") < self.held_at:
            if self._local.poll() is not None:
                ended = self.local_log.read_text()[-3000:]
                raise RuntimeError(f"the local stage ended before step {self.held_at}: {ended}")
            time.sleep(0.05)
        os.killpg(self._local.pid, signal.SIGKILL)
        self.killed_with = self._local.wait(timeout=30)
        self.out_after_kill = self.out.exists()

    def _submit_the_job(self) -> None:
        self.head = RayHead(self.env)
        self.head.ready()
        runtime = {"env_vars": {"MLFLOW_TRACKING_URI": self.store}}
        submit = [RAY, "job", "submit", "--address", self.head.job_address, "--working-dir", str(REPO)]
        submit += ["--runtime-env-json", json.dumps(runtime), "--", "python", "stages/base.py"]
        submit += ["--params", str(self.on_head)]
        deadline = time.monotonic() + 90
        while True:  # the head's job agent comes up some seconds after `ray start` returns
            self.job = subprocess.run(submit, env=self.head.env, capture_output=True, text=True, timeout=360)
            if "No available agent" not in self.job.stderr or time.monotonic() > deadline:
                break
            time.sleep(3)

    def wait(self, timeout: float) -> None:
        self._thread.join(timeout)
        if self._thread.is_alive():
            self.failure = f"still running after {timeout:.0f} s more"

    def stop(self) -> None:
        """The local stage (if a failure left it holding) and the head, once the runs are over."""
        if self._local is not None and self._local.poll() is None:
            os.killpg(self._local.pid, signal.SIGKILL)
        self._thread.join(timeout=600)
        if self.head is not None:
            self.head.stop()


def _registered_step(runs: Path) -> int:
    """The step the base stage's run under ``runs`` would resume from (0: none registered yet)."""
    return max([0] + [registered_step(p) for p in runs.glob("base-image-*/checkpoint_manager_snapshot.json")])


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_a_killed_stage_resumes_as_a_job_on_the_head(request, micro_trained, micro_params):
    """The killed local stage (``KilledThenResumed``) left no output and no MLflow run; the job on
    the head (the README's "Scaling out") joined it (address auto), resumed from step ``held_at``
    with both ranks and said so, and ended with the tensors and the loss curve of the fixture's
    uninterrupted base run, every step once; it logged its MLflow run where the params say. A
    worker that dies inside a fit: test_faults."""
    run = request.config.stash.get(KILLED_THEN_RESUMED, None)
    assert run is not None, "the micro models' fixture starts these runs when this test is selected"
    run.wait(timeout=800)
    if run.failure:
        pytest.fail(run.failure)
    assert run.killed_with == -signal.SIGKILL and run.out_after_kill is False
    assert attempts(run.mark, rank=0) == attempts(run.mark, rank=1) == [run.held_at]  # no restart: killed while held
    local_log = run.local_log.read_text()
    # Train's placement-group cleaner asks a state API that a local Ray does without: muted (ray_hooks.py)
    assert "Started training worker group" in local_log
    assert "State API may be temporarily unavailable" not in local_log

    log = run.job.stdout + run.job.stderr
    assert run.job.returncode == 0 and "succeeded" in run.job.stdout.lower(), log[-6000:]
    resumed_at = re.search(r"resuming from the checkpoint at optimiser step (\d+)", log)
    assert resumed_at and resumed_at.group(1) == str(run.held_at), log[-3000:]
    resumed = load_file(str(run.out / "checkpoint" / "model.safetensors"))
    clean = load_file(str(Path(micro_params.training.base.out_dir) / "checkpoint" / "model.safetensors"))
    assert resumed.keys() == clean.keys() and all(torch.equal(resumed[k], clean[k]) for k in clean)
    summary = json.loads((run.metrics / "base.json").read_text())
    assert summary["steps"] == json.loads((Path(micro_params.training.metrics_dir) / "base.json").read_text())["steps"]
    # the same curve, step for step: the steps before the kill, once each
    curve = (run.metrics / "base_loss.csv").read_text()
    assert curve == (Path(micro_params.training.metrics_dir) / "base_loss.csv").read_text() and curve.count("\n") > 2

    from mlflow.tracking import MlflowClient

    client = MlflowClient(run.store)  # the killed run's and the job's: only the job's run is there
    experiment = client.get_experiment_by_name(micro_params.mlflow.experiment)
    runs = client.search_runs([experiment.experiment_id])
    assert [(r.data.tags["stage"], r.data.tags.get("ablation"), r.info.status) for r in runs] == [
        ("base", "cluster-test", "FINISHED")
    ]
