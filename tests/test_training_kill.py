"""kill -9 of a whole training stage (driver, Ray and workers), then a rerun: it resumes from
the last checkpoint, says so, and ends with the tensors of an uninterrupted run."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
import yaml
from conftest import REPO
from safetensors.torch import load_file


@pytest.mark.slow
def test_kill_9_then_rerun_resumes(micro_params, micro_pipeline, tmp_path):
    reference = Path(micro_params.training.base.out_dir) / "checkpoint" / "model.safetensors"
    if not reference.is_file():  # test_training's uninterrupted-equivalent base run provides it when run first
        from tracklmm.training.stages import run_base

        run_base(micro_params)
    raw = micro_params.model_dump()
    raw["training"]["base"]["out_dir"] = str(tmp_path / "base")
    raw["mlflow"]["enabled"] = False  # resuming is the point here; the MLflow runs are test_training's
    params = tmp_path / "params.yaml"
    params.write_text(yaml.safe_dump(raw))
    runs = Path(micro_params.training.runs_dir)
    command = [sys.executable, str(REPO / "stages" / "base.py"), "--params", str(params)]

    first = subprocess.Popen(
        command, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, start_new_session=True
    )
    deadline = time.time() + 240

    def registered_checkpoint() -> bool:
        """Ray Train resumes from what its manager snapshot lists, not from any checkpoint dir on disk."""
        for snapshot in runs.glob("base-image-*/checkpoint_manager_snapshot.json"):
            try:
                if "checkpoint_" in snapshot.read_text():
                    return True
            except OSError:
                pass
        return False

    while time.time() < deadline and not registered_checkpoint():
        assert first.poll() is None, "the stage ended before it wrote a checkpoint"
        time.sleep(0.05)
    os.killpg(first.pid, signal.SIGKILL)
    first.wait(timeout=30)
    assert first.returncode == -signal.SIGKILL and not (tmp_path / "base").exists()

    second = subprocess.run(command, cwd=tmp_path, capture_output=True, text=True, timeout=400)
    assert second.returncode == 0, second.stdout[-2000:] + second.stderr[-2000:]
    assert "resuming from the checkpoint at optimiser step" in second.stdout + second.stderr
    resumed = load_file(str(tmp_path / "base" / "checkpoint" / "model.safetensors"))
    clean = load_file(str(reference))
    assert resumed.keys() == clean.keys() and all(torch.equal(resumed[k], clean[k]) for k in clean)
