"""One MLflow run per stage execution, tagged with where its data and code came from."""

from __future__ import annotations

import contextlib
import os
import subprocess
import warnings
from pathlib import Path

from tracklmm.env import REPO_ROOT


def flatten(prefix: str, value) -> dict[str, object]:
    """Nested params -> {"a.b.c": value}, lists as strings (MLflow params are flat strings)."""
    if isinstance(value, dict):
        out = {}
        for key, item in value.items():
            out.update(flatten(f"{prefix}.{key}" if prefix else str(key), item))
        return out
    return {prefix: value if not isinstance(value, (list, tuple)) else str(list(value))}


def git_commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "HEAD"], cwd=REPO_ROOT, capture_output=True, text=True,
                              timeout=10).stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def log_stage_run(stage: str, *, experiment: str, params: dict, metrics: dict[str, float], tags: dict[str, str],
                  artifacts: list[Path] = ()) -> str:
    """Log a finished stage as one run; returns its run id."""
    import mlflow

    mlflow.set_tracking_uri(os.environ["MLFLOW_TRACKING_URI"])
    with warnings.catch_warnings():  # MLflow's own store setup trips a SQLAlchemy deprecation notice
        warnings.simplefilter("ignore", DeprecationWarning)
        mlflow.set_experiment(experiment)
    with mlflow.start_run(run_name=stage) as run:
        mlflow.set_tags({"stage": stage, "git_commit": git_commit(), **tags})
        mlflow.log_params({k: str(v)[:500] for k, v in flatten(stage, params).items()})
        mlflow.log_metrics({k: float(v) for k, v in metrics.items()})
        for path in artifacts:
            mlflow.log_artifact(str(path))
        return run.info.run_id


@contextlib.contextmanager
def start_stage_run(params, stage: str, stage_params: dict, tags: dict[str, str]):
    """An active MLflow run for a training stage; fails fast if the store cannot be opened."""
    import mlflow

    mlflow.set_tracking_uri(os.environ["MLFLOW_TRACKING_URI"])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        mlflow.set_experiment(params.mlflow.experiment)
    name = f"{stage}-{tags.get('variant', '')}".rstrip("-")
    with mlflow.start_run(run_name=name) as run:
        mlflow.set_tags({"stage": stage, "git_commit": git_commit(), "seed": str(params.seed), **tags,
                         **({"dvc_experiment": os.environ["DVC_EXP_NAME"]} if os.environ.get("DVC_EXP_NAME") else {})})
        mlflow.log_params({k: str(v)[:500] for k, v in flatten(stage, stage_params).items()})
        yield run
