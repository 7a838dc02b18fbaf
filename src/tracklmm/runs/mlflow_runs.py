"""One MLflow run per stage execution, tagged with where its data and code came from."""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import subprocess
import warnings
from pathlib import Path

from tracklmm.env import repo_root
from tracklmm.errors import InputError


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
        return (
            subprocess.run(
                ["git", "rev-parse", "HEAD"], cwd=repo_root(), capture_output=True, text=True, timeout=10
            ).stdout.strip()
            or "unknown"
        )
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def artifact_root(tracking_uri: str) -> str | None:
    """Artifacts beside a sqlite store, absolute: MLflow's default ("./mlruns" under the current
    directory) would scatter them into the temporary copies `dvc exp run --queue` works in."""
    if tracking_uri.startswith("sqlite:///"):
        return (Path(tracking_uri.removeprefix("sqlite:///")).parent / "artifacts").resolve().as_uri()
    return None


# MLflow 3's UI opens an experiment on its runs only when it is marked as model training; unmarked,
# it shows the GenAI tracing page.
EXPERIMENT_KIND, MODEL_TRAINING = "mlflow.experimentKind", "custom_model_development"


def use_experiment(name: str) -> None:
    """Point MLflow at the configured store and experiment, creating it with our artifact root."""
    # mlflow (~1.3 s to import) only where a run is logged or read
    import mlflow

    uri = os.environ["MLFLOW_TRACKING_URI"]
    mlflow.set_tracking_uri(uri)
    try:
        with warnings.catch_warnings():  # MLflow's own store setup trips a SQLAlchemy deprecation notice
            warnings.simplefilter("ignore", DeprecationWarning)
            if mlflow.get_experiment_by_name(name) is None:
                mlflow.create_experiment(
                    name, artifact_location=artifact_root(uri), tags={EXPERIMENT_KIND: MODEL_TRAINING}
                )
            experiment = mlflow.set_experiment(name)
            if experiment.tags.get(EXPERIMENT_KIND) != MODEL_TRAINING:  # a store made before the tag
                mlflow.set_experiment_tag(EXPERIMENT_KIND, MODEL_TRAINING)
    except Exception as err:  # MlflowException, sqlalchemy's OperationalError, OSError: unreachable or locked
        first = (str(err).strip().splitlines() or [type(err).__name__])[0][:200]
        raise InputError(
            f"the MLflow store cannot be opened (unreachable or locked): {first}", file=uri, field="MLFLOW_TRACKING_URI"
        ) from None


def data_digest(index_path) -> str:
    """The prepared data a run saw: index.json's digest (it records every table's sha256), so
    tables of runs compare only runs on the same world."""

    path = Path(index_path)
    return hashlib.sha256(path.read_bytes()).hexdigest()[:16] if path.is_file() else "none"


def params_hash(stage_params: dict) -> str:
    return hashlib.sha256(json.dumps(stage_params, sort_keys=True, default=str).encode()).hexdigest()[:16]


def log_stage_run(
    stage: str,
    *,
    experiment: str,
    params: dict,
    metrics: dict[str, float],
    tags: dict[str, str],
    artifacts: list[Path] = (),
) -> str:
    """Log a finished stage as one run; returns its run id."""
    # mlflow (~1.3 s to import) only where a run is logged or read
    import mlflow

    use_experiment(experiment)
    with mlflow.start_run(run_name=stage) as run:
        mlflow.set_tags({"stage": stage, "git_commit": git_commit(), "params_hash": params_hash(params), **tags})
        mlflow.log_params({k: str(v)[:500] for k, v in flatten(stage, params).items()})
        mlflow.log_metrics({k: float(v) for k, v in metrics.items()})
        for path in artifacts:
            mlflow.log_artifact(str(path))
        return run.info.run_id


@contextlib.contextmanager
def start_stage_run(params, stage: str, stage_params: dict, tags: dict[str, str]):
    """An active MLflow run for a training stage (None with ``mlflow.enabled: false``); fails fast
    if the store cannot be opened."""
    if not params.mlflow.enabled:
        yield None
        return
    # mlflow (~1.3 s to import) only where a run is logged or read
    import mlflow

    use_experiment(params.mlflow.experiment)
    name = f"{stage}-{tags.get('variant', '')}".rstrip("-")
    with mlflow.start_run(run_name=name) as run:
        mlflow.set_tags(
            {
                "stage": stage,
                "git_commit": git_commit(),
                "seed": str(params.seed),
                "ablation": params.mlflow.ablation,
                "params_hash": params_hash(stage_params),
                "data_digest": data_digest(params.training.index),
                **tags,
                **({"dvc_experiment": os.environ["DVC_EXP_NAME"]} if os.environ.get("DVC_EXP_NAME") else {}),
            }
        )
        mlflow.log_params({k: str(v)[:500] for k, v in flatten(stage, stage_params).items()})
        yield run
