"""Every entry point runs offline, without telemetry, with its caches inside the repository."""

from __future__ import annotations

import os
import subprocess
import sys

from conftest import REPO


def test_configure_sets_offline_quiet_and_local_caches():
    code = (
        "import os; from tracklmm import env; env.configure(); "
        "print('|'.join(os.environ[k] for k in ('HF_HUB_OFFLINE', 'DVC_NO_ANALYTICS', 'RAY_USAGE_STATS_ENABLED', "
        "'MLFLOW_DISABLE_TELEMETRY', 'HF_HOME', 'RAY_TMPDIR', 'MLFLOW_TRACKING_URI', 'MPLBACKEND')))"
    )
    clean = {
        k: v
        for k, v in os.environ.items()
        if k not in ("HF_HUB_OFFLINE", "DVC_NO_ANALYTICS", "HF_HOME", "RAY_TMPDIR", "MLFLOW_TRACKING_URI", "MPLBACKEND")
    }
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=clean, check=True
    ).stdout.strip()
    offline, dvc, ray, mlflow, hf_home, ray_tmp, tracking, backend = out.split("|")
    assert (offline, dvc, ray, mlflow, backend) == ("1", "1", "0", "true", "Agg")
    assert hf_home.startswith(str(REPO))
    assert len(ray_tmp) < 48 and "tracklmm-ray-" in ray_tmp  # unix socket paths under it stay < 107 bytes
    assert tracking == f"sqlite:///{REPO / 'mlruns' / 'mlflow.db'}"


def test_user_choice_wins():
    code = "import os; from tracklmm import env; env.configure(); print(os.environ['MLFLOW_TRACKING_URI'])"
    env = {**os.environ, "MLFLOW_TRACKING_URI": "sqlite:////elsewhere/m.db"}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True).stdout
    assert out.strip() == "sqlite:////elsewhere/m.db"


def test_dvc_analytics_off_in_repo_config():
    assert "analytics = false" in (REPO / ".dvc" / "config").read_text()


def test_the_experiment_is_marked_as_model_training(tmp_path, monkeypatch):
    """MLflow 3's UI opens a model-training experiment on its runs, not on the GenAI tracing page;
    a store made before the mark gets it on the next use."""
    import mlflow
    from mlflow.tracking import MlflowClient

    from tracklmm.runs.mlflow_runs import EXPERIMENT_KIND, MODEL_TRAINING, use_experiment

    uri = f"sqlite:///{tmp_path / 'm.db'}"
    monkeypatch.setenv("MLFLOW_TRACKING_URI", uri)
    use_experiment("fresh")
    client = MlflowClient(tracking_uri=uri)
    assert client.get_experiment_by_name("fresh").tags[EXPERIMENT_KIND] == MODEL_TRAINING
    mlflow.set_tracking_uri(uri)
    mlflow.create_experiment("older")
    assert EXPERIMENT_KIND not in client.get_experiment_by_name("older").tags
    use_experiment("older")
    assert client.get_experiment_by_name("older").tags[EXPERIMENT_KIND] == MODEL_TRAINING
