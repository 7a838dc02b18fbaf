"""A stage logging to an MLflow tracking server, as a team runs one: `mlflow server` on 127.0.0.1
with a sqlite backend and its own artifact root, reached through MLFLOW_TRACKING_URI only."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest
import yaml
from conftest import REPO, free_port

from tracklmm.runs.mlflow_runs import data_digest


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    """A real `mlflow server` (one worker) in its own process group; yields its URI and folder."""
    root = tmp_path_factory.mktemp("mlflow-server")
    port = free_port()
    command = [
        *(sys.executable, "-m", "mlflow", "server", "--host", "127.0.0.1", "--port", str(port), "--workers", "1"),
        *("--backend-store-uri", f"sqlite:///{root / 'mlflow.db'}", "--artifacts-destination", str(root / "artifacts")),
    ]
    with open(root / "server.log", "wb") as log:
        process = subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    uri = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 90
        while True:
            try:
                with urllib.request.urlopen(f"{uri}/health", timeout=2) as answer:
                    if answer.status == 200:
                        break
            except OSError:
                pass
            assert process.poll() is None, (root / "server.log").read_text()[-2000:]
            assert time.monotonic() < deadline, "mlflow server did not answer /health in 90 s"
            time.sleep(0.5)
        yield uri, root
    finally:
        os.killpg(process.pid, signal.SIGTERM)
        process.wait(timeout=30)


def test_a_stage_logs_to_a_tracking_server_with_its_data_as_input(server, micro_params, micro_pipeline, tmp_path):
    from mlflow.tracking import MlflowClient

    uri, root = server
    params = micro_params.model_dump(mode="json")
    params["tracking"] |= {"out_dir": str(tmp_path / "tracking"), "metrics": str(tmp_path / "tracking.json")}
    (tmp_path / "params.yaml").write_text(yaml.safe_dump(params))
    store_before = sorted((REPO / "mlruns").rglob("*")) if (REPO / "mlruns").exists() else []
    done = subprocess.run(
        [sys.executable, "stages/tracking.py", "--params", str(tmp_path / "params.yaml")],
        cwd=REPO,
        env=os.environ | {"MLFLOW_TRACKING_URI": uri},
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr[-3000:]

    client = MlflowClient(tracking_uri=uri)
    experiment = client.get_experiment_by_name(micro_params.mlflow.experiment)
    assert experiment.tags["mlflow.experimentKind"] == "custom_model_development"  # the UI opens on its runs
    (run,) = client.search_runs([experiment.experiment_id], "tags.stage = 'tracking'")
    written = json.loads((tmp_path / "tracking.json").read_text())
    assert run.data.metrics["amota"] == written["amota"] and run.data.tags["data_source"] == "synthetic"

    (dataset_input,) = run.inputs.dataset_inputs
    index = Path(micro_params.prepare.out_dir) / "index.json"
    assert dataset_input.dataset.digest == data_digest(index) == run.data.tags["data_digest"]
    assert dataset_input.dataset.name == index.parent.name
    assert json.loads(dataset_input.dataset.source)["uri"] == str(index.parent.resolve())
    assert {tag.key: tag.value for tag in dataset_input.tags}["mlflow.data.context"] == "tracking"

    # The artifact went through the server into its own artifact root, and comes back the same.
    assert [item.path for item in client.list_artifacts(run.info.run_id)] == ["tracking.json"]
    fetched = client.download_artifacts(run.info.run_id, "tracking.json", str(tmp_path))
    assert Path(fetched).read_bytes() == (tmp_path / "tracking.json").read_bytes()
    assert list((root / "artifacts").rglob("tracking.json")), "the server's artifact root holds it"
    assert (sorted((REPO / "mlruns").rglob("*")) if (REPO / "mlruns").exists() else []) == store_before
