"""The notebooks run headless (nbclient, a real kernel) on the whole pipeline's trained model, evaluated here."""

from __future__ import annotations

import os

import nbformat
import pytest
import yaml
from conftest import REPO
from nbclient import NotebookClient

from tracklmm import pipeline


@pytest.fixture(scope="module")
def evaluated(trained_params, tmp_path_factory):
    """The tracks variant evaluated into a temp folder (its scores logged to its MLflow run)."""
    root = tmp_path_factory.mktemp("nb")
    evaluation = trained_params.evaluation.model_copy(
        update={
            "out_dir": str(root / "evaluation"),
            "metrics_dir": str(root / "metrics"),
            "split": "val",
            "max_new_tokens": 12,
            "judge": "none",
        }
    )
    params = trained_params.model_copy(update={"evaluation": evaluation})
    result = pipeline.call("evaluation", params, variant="tracks")
    shown = params.model_dump(mode="json")
    shown["training"]["variants"] = ["tracks", "image"]  # the image variant: trained by none, shown as such
    path = root / "params.yaml"
    path.write_text(yaml.safe_dump(shown))
    return path, result


def _execute(name: str, extra_env: dict) -> nbformat.NotebookNode:
    notebook = nbformat.read(REPO / "notebooks" / name, as_version=4)
    old = {key: os.environ.get(key) for key in extra_env}
    os.environ.update(extra_env)  # the kernel inherits this process's environment
    try:
        NotebookClient(
            notebook, timeout=300, kernel_name="python3", resources={"metadata": {"path": str(REPO)}}
        ).execute()
    finally:
        for key, value in old.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value
    return notebook


def _outputs(notebook, kind: str) -> list:
    return [
        out
        for cell in notebook.cells
        if cell.cell_type == "code"
        for out in cell.outputs
        if kind in out.get("data", {}) or out.get("output_type") == kind
    ]


@pytest.mark.timeout(400)
def test_compare_ablations_reads_mlflow(evaluated, trained_params):
    _, result = evaluated
    notebook = _execute("compare_ablations.ipynb", {"TRACKLMM_EXPERIMENT": trained_params.mlflow.experiment})
    tables = [out["data"]["text/markdown"] for out in _outputs(notebook, "text/markdown")]
    assert tables, "no table shown"
    row = next(line for line in tables[0].splitlines() if "| tracks |" in line)
    assert f"{result['final']['score']:.3f}" in row  # the score the evaluation logged, read back from MLflow
    assert "synthetic" in row
    assert _outputs(notebook, "image/png"), "no plot"


@pytest.mark.timeout(400)
def test_inspect_tracks_draws_a_frame(evaluated):
    params_path, _ = evaluated
    notebook = _execute("inspect_tracks.ipynb", {"TRACKLMM_PARAMS": str(params_path)})
    assert len(_outputs(notebook, "image/png")) == 2  # cameras, bird's-eye view
    printed = "".join(out.get("text", "") for out in _outputs(notebook, "stream"))
    assert "Q: " in printed and "GT: " in printed
    answer_line = next(line for line in printed.splitlines() if line.strip().startswith("tracks:"))
    assert "not evaluated" not in answer_line
    assert "not evaluated yet" in next(line for line in printed.splitlines() if line.strip().startswith("image:"))
