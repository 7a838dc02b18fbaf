"""`dvc repro` in a clean copy of the repository: stages run, rerun only on change, status clean."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from conftest import REPO, write_params

SMALL = {"scenes": {"train": 2, "val": 1, "test": 1}, "samples_per_scene": 7, "image_width": 480,
         "image_height": 270, "objects_per_scene": {"min": 4, "max": 6}}


@pytest.fixture(scope="module")
def clone(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("dvc")
    files = subprocess.run(["git", "ls-files", "-co", "--exclude-standard"], cwd=REPO, capture_output=True, text=True,
                           check=True).stdout.split()
    root = tmp / "clone"
    for name in files:
        if (REPO / name).is_file():
            (root / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(REPO / name, root / name)
    write_params(root / "params.yaml", {"prepare": {"synthetic": SMALL}})
    env = {"PATH": f"{Path(sys.executable).parent}:/usr/bin:/bin", "HOME": str(tmp), "DVC_NO_ANALYTICS": "1",
           "GIT_AUTHOR_NAME": "t", "GIT_AUTHOR_EMAIL": "t@t", "GIT_COMMITTER_NAME": "t", "GIT_COMMITTER_EMAIL": "t@t"}

    def run(*cmd):
        return subprocess.run(cmd, cwd=root, env=env, capture_output=True, text=True, timeout=600)

    assert run("git", "init", "-q").returncode == 0
    assert run("git", "add", "-A").returncode == 0 and run("git", "commit", "-qm", "x").returncode == 0
    return root, run


def _ran(output: str) -> set[str]:
    return {line.split("'")[1] for line in output.splitlines() if line.startswith("Running stage")}


@pytest.mark.slow
def test_repro_runs_reruns_only_what_changed(clone):
    """A knob of annotation reruns annotation and what reads it (tracking), not prepare or drivelm."""
    root, run = clone
    first = run("dvc", "repro", "tracking")
    assert first.returncode == 0, first.stdout + first.stderr
    assert _ran(first.stdout) == {"prepare", "annotation", "drivelm", "tracking"}
    assert json.loads((root / "metrics" / "tracking.json").read_text())["amota"] > 0.5
    assert (root / "data" / "drivelm" / "val_questions.json").is_file()
    index = json.loads((root / "data" / "prepared" / "index.json").read_text())
    assert index["counts"]["scenes"] == 4
    assert json.loads((root / "metrics" / "annotation_stats.json").read_text())["samples"] > 0

    second = run("dvc", "repro", "tracking")
    assert second.returncode == 0 and _ran(second.stdout) == set(), second.stdout

    params = yaml.safe_load((root / "params.yaml").read_text())
    params["annotation"]["horizon_s"] = 1.0
    (root / "params.yaml").write_text(yaml.safe_dump(params))
    third = run("dvc", "repro", "tracking")
    assert third.returncode == 0 and _ran(third.stdout) == {"annotation", "tracking"}, third.stdout
    status = run("dvc", "status", "tracking")
    assert "up to date" in status.stdout.lower(), status.stdout
