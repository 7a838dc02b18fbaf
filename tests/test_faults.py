"""Faults survived and nothing let in (issue 10): full disk, an unreachable MLflow store, training
out of restarts, a local Ray that does not come up in time, a rate-limited judge, a malicious
pickle, servers on 127.0.0.1, API keys kept out of the run store. (A stage stopped mid-fit, then
resumed as a job: test_cluster.py; judge timeouts / 500s / garbage and its cache:
test_evaluation.py.)"""

from __future__ import annotations

import json
import os
import re
import resource
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest
import yaml
from conftest import REPO, deep_update, default_params_dict, processes_with
from fault_worker import attempts
from test_evaluation import FakeChat, fake_endpoint  # noqa: F401  (the fixture)

from tracklmm import docs, pipeline
from tracklmm.cli import stage_main
from tracklmm.outputs import TAG


def _limit_file_size():
    """A disk that fills at 8 KB: writes beyond it fail with EFBIG (SIGXFSZ ignored, as a full disk gives ENOSPC)."""
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    resource.setrlimit(resource.RLIMIT_FSIZE, (8192, 8192))


def test_full_disk_is_one_line_and_leaves_nothing(tmp_path):
    out = tmp_path / "prepared"
    params = tmp_path / "params.yaml"
    params.write_text(
        yaml.safe_dump(
            deep_update(
                default_params_dict(),
                {
                    "annotation": {"splits": ["train"]},
                    "prepare": {
                        "out_dir": str(out),
                        "synthetic": {
                            "scenes": {"train": 1, "val": 1, "test": 1, "base": 0},
                            "samples_per_scene": 6,
                            "image_width": 320,
                            "image_height": 180,
                        },
                    },
                },
            )
        )
    )
    done = subprocess.run(
        [sys.executable, str(REPO / "stages" / "prepare.py"), "--params", str(params)],
        capture_output=True,
        text=True,
        cwd=tmp_path,
        timeout=300,
        preexec_fn=_limit_file_size,
    )
    lines = done.stderr.strip().splitlines()
    assert done.returncode == 1 and len(lines) == 1 and "Traceback" not in done.stderr, done.stderr
    assert lines[0].startswith(f"prepare: failed: cannot write {out}") and "File too large" in lines[0]  # named
    assert TAG not in lines[0]  # by the output's own path, never its staged sibling
    assert sorted(p.name for p in tmp_path.iterdir()) == ["params.yaml"]  # no output, no staged temp dir


def _params_file(tmp_path: Path, micro_params, **changes) -> Path:
    path = tmp_path / "params.yaml"
    path.write_text(yaml.safe_dump(deep_update(json.loads(micro_params.model_dump_json()), changes)))
    return path


def test_unreachable_mlflow_store_fails_before_training(micro_params, micro_pipeline, tmp_path, monkeypatch, capsys):
    (tmp_path / "a_file").write_text("not a directory")
    store = f"sqlite:///{tmp_path}/a_file/mlflow.db"  # no database can live there
    monkeypatch.setenv("MLFLOW_TRACKING_URI", store)
    base_out = tmp_path / "base"
    params = _params_file(
        tmp_path, micro_params, training={"base": {"out_dir": str(base_out)}, "feature_cache": str(tmp_path / "cache")}
    )
    code = stage_main("base", argv=["--params", str(params)])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and store in err[0] and "MLflow" in err[0], err
    assert not base_out.exists() and not (tmp_path / "cache").exists()  # failed before any CLIP or training work


@pytest.mark.slow
def test_a_dead_worker_is_restarted_then_out_of_restarts_the_stage_fails_clearly(
    micro_params, micro_pipeline, tmp_path
):
    """``max_failures: 1``: the worker dies at its step-2 report, Ray Train restarts it and it
    resumes there (its first report is step 4, not 2 again); it dies at step 4 too, and the stage
    fails with one line that names the checkpoint kept, step 4's, and writes no output; no process
    it started outlives it. Interrupted, then resumed with two ranks as a job on a head: test_cluster."""
    runs, mark = tmp_path / "ray", tmp_path / "died"
    params = _params_file(
        tmp_path,
        micro_params,
        mlflow={"enabled": False},
        training={
            "runs_dir": str(runs),
            "ray": {"max_failures": 1, "num_workers": 1},
            "base": {"out_dir": str(tmp_path / "base"), "checkpoint_every": 2},
        },
    )
    command = [sys.executable, str(REPO / "tests" / "fault_worker.py"), "--params", str(params), "--mark", str(mark)]
    code, err, left = _run_marked(command + ["--crash-after", "2", "4"])
    ours = [line for line in err.strip().splitlines() if line.startswith("base: ")]  # the rest is Ray's log
    assert code == 1 and len(ours) == 1 and "max_failures=1" in ours[0], err[-3000:]
    assert attempts(mark, rank=0) == [2, 4]
    kept = re.search(r"last checkpoint kept at (\S+?)[;)]", ours[0])
    assert kept and (Path(kept.group(1)) / "trainable.safetensors").is_file()
    assert json.loads((Path(kept.group(1)) / "state.json").read_text())["step"] == 4
    assert not (tmp_path / "base").exists()
    assert not left  # a failed stage ends its Ray session too


def _run_marked(command: list[str]) -> tuple[int, str, list[str]]:
    """Run a stage command whose processes carry a fresh environment marker; (exit code, stderr,
    the marked processes still alive 30 s after it ended)."""
    import uuid

    marker = uuid.uuid4().hex
    ray_tmp = tempfile.mkdtemp(prefix="tlr-")  # Ray's unix socket paths must stay under 108 bytes
    env = {**os.environ, "TRACKLMM_TEST_MARK": marker, "RAY_TMPDIR": ray_tmp}
    process = subprocess.Popen(command, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    _, err = process.communicate(timeout=600)
    deadline = time.time() + 30
    while (left := processes_with(marker)) and time.time() < deadline:
        time.sleep(0.5)
    shutil.rmtree(ray_tmp, ignore_errors=True)
    return process.returncode, err, left


def test_a_local_ray_that_does_not_come_up_in_time_is_one_line():
    """Ray's own start-up raises a bare Exception after its fixed 30 s wait for the raylet (seen on
    2 loaded cores): the stage says so in one line; any other error stays as it was."""
    import inspect

    from ray._private import node

    from tracklmm.errors import StageFailure
    from tracklmm.training.launcher import LOCAL_START_TIMED_OUT, local_start_failure

    assert LOCAL_START_TIMED_OUT in inspect.getsource(node.Node.__init__)  # Ray still says it this way
    failure = local_start_failure(Exception(f"The current node {LOCAL_START_TIMED_OUT}. This could happen ..."))
    assert isinstance(failure, StageFailure) and "rerun the stage" in failure.render()
    assert "\n" not in failure.render() and local_start_failure(ConnectionError("refused")) is None


def test_judge_retries_a_rate_limit(fake_endpoint, tmp_path, monkeypatch):  # noqa: F811
    from tracklmm.evaluation.judges import OpenAIJudge

    monkeypatch.setenv("FAKE_KEY", "sk-test")
    FakeChat.limited = {"busy"}
    judge = OpenAIJudge(
        base_url=fake_endpoint,
        model="m",
        api_key_env="FAKE_KEY",
        cache=tmp_path / "c.sqlite",
        timeout_s=2,
        retries=2,
        backoff_s=0.01,
        concurrency=1,
    )
    assert judge.score_many([("busy", "truth")]) == [88.0]
    assert FakeChat.calls["busy"] == 2  # one 429, then the answer


class _Planted:
    def __reduce__(self):
        return (os.system, (f"touch {os.environ['PLANTED_MARK']}",))


def test_malicious_pickle_is_refused(tmp_path, monkeypatch):
    import pickle

    import torch

    from tracklmm.errors import InputError
    from tracklmm.model.sources import read_adapter

    mark = tmp_path / "pwned"
    monkeypatch.setenv("PLANTED_MARK", str(mark))
    path = tmp_path / "BIAS-7B.pth"
    torch.save({"config": {}, "model": {"x": torch.zeros(1)}, "payload": _Planted()}, path, pickle_module=pickle)
    with pytest.raises(InputError, match="pickled code is never loaded"):
        read_adapter(path)
    assert not mark.exists()


def test_servers_bind_localhost_only():
    """Every server we start or document: MLflow UI / serve, Ray head and dashboard, test servers."""
    texts = {
        p: p.read_text()
        for p in [
            REPO / "Makefile",
            *docs.pages(REPO),
            *REPO.glob("src/tracklmm/**/*.py"),
            *REPO.glob("tests/*.py"),
            *REPO.glob("notebooks/*.ipynb"),
        ]
    }
    everywhere = ".".join("0" * 4)  # spelled out so that this file does not match itself
    offenders = [str(p) for p, text in texts.items() if everywhere in text]
    assert not offenders
    for path, text in texts.items():
        for match in re.finditer(r"(?:mlflow (?:ui|server|models serve)|ray start) [^\n]*?--?[a-z][^\n]*", text):
            assert "127.0.0.1" in match.group(0), f"{path}: {match.group(0)}"
    launcher = (REPO / "src" / "tracklmm" / "training" / "launcher.py").read_text()
    assert "include_dashboard=False" in launcher  # the local Ray starts no dashboard at all


def test_api_key_never_reaches_the_run_store(trained_params, fake_endpoint, tmp_path, monkeypatch):  # noqa: F811
    import mlflow

    secret = "sk-fake-4f1c9e0d-never-store-me"
    monkeypatch.setenv("TRACKLMM_TEST_KEY", secret)
    params = trained_params.model_copy(
        update={
            "evaluation": trained_params.evaluation.model_copy(
                update={
                    "out_dir": str(tmp_path / "eval"),
                    "metrics_dir": str(tmp_path / "metrics"),
                    "judge": "openai",
                    "judge_url": fake_endpoint,
                    "judge_key_env": "TRACKLMM_TEST_KEY",
                    "max_new_tokens": 8,
                    "judge_cache": str(tmp_path / "judge.sqlite"),
                }
            )
        }
    )
    result = pipeline.call("evaluation", params, variant="tracks")
    assert result["judge"]["backend"] == "openai" and FakeChat.calls  # the endpoint was really asked
    store = Path(mlflow.get_tracking_uri().removeprefix("sqlite:///")).parent
    places = [p for p in [*store.rglob("*"), *(tmp_path).rglob("*")] if p.is_file()]
    assert places and not [str(p) for p in places if secret.encode() in p.read_bytes()]
