"""`dvc repro` in a clean copy of the repository: stages run, rerun only on change, status clean."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml
from conftest import PIPELINE_DIR, REPO, processes_with, write_params

sys.path.insert(0, str(REPO / "tools"))
import data_manifest  # tools/ is no package

# The world the whole pipeline runs on: the one whose data-stage bytes the manifest holds.
MANIFEST = json.loads(data_manifest.MANIFEST.read_text())
SMALL = MANIFEST["world"]


def make_clone(tmp: Path, world: dict | None = SMALL):
    """A git repository holding this checkout's files (a fresh clone's view), with ``world`` as the
    synthetic world (None: params.yaml as it is); returns (root, run) where run(*cmd) runs a
    command there with a clean environment."""
    files = subprocess.run(
        ["git", "ls-files", "-co", "--exclude-standard"], cwd=REPO, capture_output=True, text=True, check=True
    ).stdout.split()
    root = tmp / "clone"
    for name in files:
        if (REPO / name).is_file():
            (root / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(REPO / name, root / name)
    if world is not None:
        write_params(root / "params.yaml", {"prepare": {"synthetic": world}})
    run = runner(root, tmp)
    assert run("git", "init", "-q").returncode == 0
    assert run("git", "add", "-A").returncode == 0 and run("git", "commit", "-qm", "x").returncode == 0
    return root, run


def runner(root: Path, home: Path):
    """run(*cmd) in ``root`` with a fresh shell's environment (``home`` as HOME, the clone's own
    MLflow store; the suite's thread count passes through, conftest)."""
    env = {
        "PATH": f"{Path(sys.executable).parent}:/usr/bin:/bin",
        "HOME": str(home),
        "TRACKLMM_TEST_MARK": str(root),  # what the commands start carries it: none may outlive them
        "DVC_NO_ANALYTICS": "1",
        "MLFLOW_TRACKING_URI": f"sqlite:///{root}/mlruns/mlflow.db",
        "GIT_AUTHOR_NAME": "t",
        "GIT_AUTHOR_EMAIL": "t@t",
        "GIT_COMMITTER_NAME": "t",
        "GIT_COMMITTER_EMAIL": "t@t",
    }
    if "OMP_NUM_THREADS" in os.environ:
        env["OMP_NUM_THREADS"] = os.environ["OMP_NUM_THREADS"]

    def run(*cmd, **popen):
        """In its own session: a background run (``popen`` given) can be stopped whole, and a
        foreground one that outlives 600 s is killed with its stages and fails with its output."""
        process = subprocess.Popen(
            cmd,
            cwd=root,
            env=env,
            start_new_session=True,
            **(popen or {"stdout": subprocess.PIPE, "stderr": subprocess.PIPE, "text": True}),
        )
        if popen:
            return process
        try:
            stdout, stderr = process.communicate(timeout=600)
        except subprocess.TimeoutExpired:
            os.killpg(process.pid, signal.SIGKILL)
            stdout, stderr = process.communicate()
            pytest.fail(f"{' '.join(cmd)} still running after 600 s:\n{stdout[-3000:]}\n{stderr[-3000:]}")
        return subprocess.CompletedProcess(cmd, process.returncode, stdout, stderr)

    return run


def _ran_in_order(output: str) -> list[str]:
    return [line.split("'")[1] for line in output.splitlines() if line.startswith("Running stage")]


def _ran(output: str) -> set[str]:
    return set(_ran_in_order(output))


TINY_TRAINING = {"epochs": 1, "batch_size": 8, "checkpoint_every": 100, "max_length": 160}
# The matrix comes from params. tracks (the paper's method) alone runs every stage of dvc.yaml; the
# image variant is the same stages' code with another model (the rehearsal runs it end to end), and
# each variant more is a fit, a Ray session and an evaluation (~60 CPU s).
VARIANTS = ("tracks",)
# The models it trains are the suite's (conftest's ``trained_params``): two workers (DDP, both ranks
# resumed in test_cluster), six steps of 16 examples, base checkpointed every two steps.
EXAMPLES, WORKERS, BASE_CHECKPOINT_EVERY = 96, 2, 2


class WholePipeline:
    """`dvc repro` of every stage in its own clone under ``tmp``, started in the background once the
    tests are collected (conftest: by this process, or by the xdist controller, whose workers find
    ``tmp`` in the environment): it spends most of its time starting processes, so it overlaps the
    rest of the suite; its test runs last and checks what it made. Its exit status lands in a file,
    so the test can wait for it from another process."""

    def __init__(self, tmp: Path):
        self.tmp, self.root = tmp, tmp / "clone"
        self.log, self.status = tmp / "repro.log", tmp / "repro.status"
        self.process: subprocess.Popen | None = None

    @classmethod
    def start(cls, tmp: Path) -> WholePipeline:
        pipeline = cls(tmp)
        root, run = make_clone(tmp)
        params = yaml.safe_load((root / "params.yaml").read_text())
        training = params["training"]
        training.update(max_examples=EXAMPLES, runs_dir=str(root / "runs" / "ray"))
        training["ray"].update(num_workers=WORKERS, cpus_per_worker=1)
        training["base"].update(TINY_TRAINING, checkpoint_every=BASE_CHECKPOINT_EVERY, vocab_size=500)
        training["pretraining"].update(TINY_TRAINING)
        training["finetuning"].update(TINY_TRAINING)
        params["evaluation"]["max_new_tokens"] = 8
        training["variants"] = list(VARIANTS)
        (root / "params.yaml").write_text(yaml.safe_dump(params))
        log, status = pipeline.log, pipeline.status
        script = f"dvc repro > {log} 2>&1; echo $? > {status}.part && mv {status}.part {status}"
        pipeline.process = run("sh", "-c", script, stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT)
        return pipeline

    @property
    def params(self) -> dict:
        return yaml.safe_load((self.root / "params.yaml").read_text())

    def run(self, *cmd):
        return runner(self.root, self.tmp)(*cmd)

    def wait(self, timeout: float) -> tuple[int, str]:
        deadline = time.monotonic() + timeout
        while not self.status.is_file():
            if time.monotonic() > deadline:
                pytest.fail(f"dvc repro still running after {timeout:.0f} s:\n{self.log.read_text()[-3000:]}")
            time.sleep(0.5)
        return int(self.status.read_text()), self.log.read_text()

    def wait_past(self, stage: str, timeout: float) -> None:
        """Until ``stage`` has run: a later stage started, or the repro ended well (dvc runs the
        stages one after another); a failed repro fails the caller with its log."""
        deadline = time.monotonic() + timeout
        while True:
            ran = _ran_in_order(self.log.read_text()) if self.log.is_file() else []
            if stage in ran[:-1]:
                return
            if self.status.is_file():
                code, output = self.wait(0)
                if code == 0 and stage in ran:
                    return
                pytest.fail(f"the whole pipeline's dvc repro failed before {stage} ran:\n{output[-3000:]}")
            if time.monotonic() > deadline:
                pytest.fail(f"{stage} not done after {timeout:.0f} s:\n{self.log.read_text()[-3000:]}")
            time.sleep(0.5)

    def stop(self) -> None:
        """By the process that started it, at the end of the session."""
        if self.process is not None and self.process.poll() is None:
            os.killpg(self.process.pid, signal.SIGKILL)
            self.process.wait()
        shutil.rmtree(self.tmp, ignore_errors=True)


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_whole_pipeline_end_to_end():
    """`dvc repro` of every stage on the small world: report, outputs, MLflow runs and champions,
    the data stages' files byte for byte as the committed manifest holds them, a clean `dvc status`;
    pushed to the default remote and pulled into another clone, whose status is clean and whose
    repro runs nothing; then a knob of annotation reruns annotation and what reads it (tracking),
    not prepare or drivelm."""
    pipeline = WholePipeline(Path(os.environ[PIPELINE_DIR]))
    root, run, params = pipeline.root, pipeline.run, pipeline.params
    returncode, output = pipeline.wait(timeout=850)
    assert returncode == 0, output[-6000:]
    deadline = time.monotonic() + 30  # Ray's daemons, Train's controller and workers end with their stage
    while (left := processes_with(str(root))) and time.monotonic() < deadline:
        time.sleep(0.5)
    assert not left, left
    expected = {"base", "pretraining", "report"} | {f"{s}@{v}" for s in ("finetuning", "evaluation") for v in VARIANTS}
    assert expected <= _ran(output)
    report = (root / "reports" / "results.md").read_text()
    assert "synthetic world" in report and "stand-in" in report
    assert "| Ours (tracks) |" in report and "DriveLM (image)" not in report and "video" not in report
    assert (root / "reports" / "results.png").stat().st_size > 1000
    for variant in VARIANTS:
        assert (root / "models" / "finetuned" / variant / "checkpoint" / "model.safetensors").is_file()
        assert (root / "data" / "evaluation" / variant / "predictions.json").is_file()
        scores = json.loads((root / "metrics" / "evaluation" / f"{variant}.json").read_text())
        assert scores["synthetic_world"] and 0.0 <= scores["final"]["score"] <= 1.0
    # The same bytes on every machine: each data-stage file as tools/data_manifest.py recorded it.
    found = data_manifest.file_digests(root, data_manifest.data_outs(params))
    differing = data_manifest.differences(MANIFEST["files"], found)
    assert not differing, "data-stage outputs not as in tests/data/data_manifest.json:\n" + "\n".join(differing[:40])
    for path in (
        "models/base/checkpoint",
        "models/base/tokenizer",
        "models/pretrained/checkpoint",
        "metrics/training/base_loss.csv",
        "metrics/report.json",
    ):
        assert (root / path).exists(), path

    status = run("dvc", "status")
    assert status.returncode == 0 and "up to date" in status.stdout.lower(), status.stdout
    metrics = run("dvc", "metrics", "show", "--json")
    assert metrics.returncode == 0 and "report.json" in metrics.stdout
    # one val scene of 7 frames, four weaving look-alike lane users in it: a sanity bar (test_tracking
    # holds the tracker to AMOTA > 0.8 on the micro world)
    assert json.loads((root / "metrics" / "tracking.json").read_text())["amota"] > 0.3
    assert json.loads((root / "data" / "prepared" / "index.json").read_text())["counts"]["scenes"] == 5
    assert json.loads((root / "metrics" / "annotation_stats.json").read_text())["samples"] > 0

    from mlflow.tracking import MlflowClient

    client = MlflowClient(tracking_uri=f"sqlite:///{root}/mlruns/mlflow.db")
    experiment = client.get_experiment_by_name(params["mlflow"]["experiment"])
    runs = client.search_runs([experiment.experiment_id], max_results=100)
    stages = {(r.data.tags.get("stage"), r.data.tags.get("variant")) for r in runs}
    assert {("base", "image"), ("pretraining", "tracks"), ("tracking", None)} <= stages
    assert {("finetuning", v) for v in VARIANTS} <= stages
    promoted = run("python", "-m", "tracklmm.promote")  # the champion alias: an explicit step after the repro
    assert promoted.returncode == 0, promoted.stderr
    for variant in VARIANTS:
        champion = client.get_model_version_by_alias(f"tracklmm-{variant}", "champion")
        assert float(champion.tags["final_score"]) >= 0.0

    # Another clone gets every output from the DVC remote (the default: a folder beside the checkout)
    # instead of rerunning: its status is clean, its metrics are the run's, and a repro runs nothing.
    pushed = run("dvc", "push")
    assert pushed.returncode == 0, pushed.stderr
    assert run("git", "add", "-A").returncode == 0 and run("git", "commit", "-qm", "repro").returncode == 0
    other = pipeline.tmp / "other"
    assert run("git", "clone", "-q", str(root), str(other)).returncode == 0
    run_other = runner(other, pipeline.tmp)
    pulled = run_other("dvc", "pull")
    assert pulled.returncode == 0, pulled.stderr
    assert "up to date" in run_other("dvc", "status").stdout.lower()
    assert json.loads(run_other("dvc", "metrics", "show", "--json").stdout) == json.loads(metrics.stdout)
    again = run_other("dvc", "repro")
    assert again.returncode == 0 and _ran(again.stdout) == set(), again.stdout
    changed = yaml.safe_load((root / "params.yaml").read_text())
    changed["annotation"]["horizon_s"] = 1.0
    (root / "params.yaml").write_text(yaml.safe_dump(changed))
    rerun = run("dvc", "repro", "tracking")
    assert rerun.returncode == 0 and _ran(rerun.stdout) == {"annotation", "tracking"}, rerun.stdout
    status = run("dvc", "status", "tracking")
    assert "up to date" in status.stdout.lower(), status.stdout
