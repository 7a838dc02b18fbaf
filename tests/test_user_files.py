"""The user's files as DVC deps (issue 40): ``inputs.files`` made from the paths the params name
and kept in step with them, one record stage per file, and an edited file reruns what reads it."""

from __future__ import annotations

import json

import pytest
import yaml
from conftest import REPO, check_params, write_params
from test_dvc import make_clone

from tracklmm import presets
from tracklmm.config import UserFile, UserInputs, parse_params
from tracklmm.errors import InputError
from tracklmm.layout import inputs
from tracklmm.userfiles import run_input

REAL = REPO / "params" / "real-nuscenes.yaml"


def test_the_real_preset_lists_every_file_it_reads():
    made = presets.applied(REAL, REPO / "params.yaml")
    files = made["inputs"]["files"]
    assert {name: entry["reader"] for name, entry in files.items()} == {
        "nuscenes_tables": "prepare",
        "drivelm_train": "prepare",
        "drivelm_test": "prepare",
        "detections": "tracking",
        "llm": "base",
        "adapter": "base",
        "clip": "base",
    }
    dataroot = made["prepare"]["nuscenes"]["dataroot"]
    assert files["nuscenes_tables"]["path"] == f"{dataroot}/{made['prepare']['nuscenes']['version']}"
    read = {str(r.path) for r in inputs(parse_params(made))}
    assert read - {entry["path"] for entry in files.values()} == {dataroot}  # hashed as its tables


def test_a_list_out_of_step_with_the_paths_is_refused_then_rewritten(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("DVC_STAGE", "tracking")  # as `dvc repro` runs the stage
    detections = tmp_path / "detections.json"
    detections.write_text('{"meta": {}, "results": {}}')
    path = tmp_path / "params.yaml"  # params.yaml as a user edits it, comments and all
    path.write_text((REPO / "params.yaml").read_text().replace("detections: simulated", f"detections: {detections}", 1))
    assert check_params("tracking", path) == 2
    (err,) = capsys.readouterr().err.strip().splitlines()
    assert "inputs.files" in err and "lacks 'detections'" in err and "python -m tracklmm.presets --inputs" in err

    assert presets.main(["--inputs", "--params", str(path)]) == 0
    assert check_params("tracking", path) == 0
    text = path.read_text()
    assert "# one table across variants" in text  # the file's comments kept
    listed = yaml.safe_load(text)["inputs"]["files"]
    assert listed == {"detections": {"path": str(detections), "reader": "tracking"}}

    moved = tmp_path / "elsewhere.json"
    moved.write_text("{}")
    path.write_text(text.replace(f"detections: {detections}", f"detections: {moved}", 1))
    assert check_params("tracking", path) == 2
    assert "but these params make it" in capsys.readouterr().err


def test_a_record_is_what_the_file_holds(tmp_path):
    weights = tmp_path / "llm"
    weights.mkdir()
    (weights / "config.json").write_text('{"dim": 8}')
    (weights / "model.safetensors").write_bytes(b"\x00" * 64)
    files = {"llm": UserFile(path=str(weights), reader="base")}
    settings = UserInputs(records_dir=str(tmp_path / "records"), files=files)
    first = run_input(settings, "llm")
    on_disk = json.loads((tmp_path / "records" / "base" / "llm.json").read_text())
    assert on_disk == first and first["kind"] == "directory" and first["files"] == 2 and first["bytes"] == 74
    (weights / "model.safetensors").write_bytes(b"\x01" + b"\x00" * 63)  # edited in place, same size
    assert run_input(settings, "llm")["sha256"] != first["sha256"]
    gone = settings.model_copy(update={"files": {"llm": UserFile(path=str(tmp_path / "no"), reader="base")}})
    with pytest.raises(InputError) as err:
        run_input(gone, "llm")
    assert err.value.field == "inputs.files.llm.path"


def test_an_edited_user_file_reruns_the_stage_that_reads_it(tmp_path):
    """In a copy of the checkout: the detections file's record stage runs, DVC sees the file edited
    in place (same size), the rerun record differs, and the tracking stage depends on it."""
    root, run = make_clone(tmp_path, world=None)
    detections = tmp_path / "detections.json"
    detections.write_text('{"meta": {}, "results": {"a": 1}}')
    write_params(root / "params.yaml", {"tracking": {"detections": str(detections)}})
    assert run("python", "-m", "tracklmm.presets", "--inputs").returncode == 0
    done = run("dvc", "repro", "input@detections")
    assert done.returncode == 0, done.stdout + done.stderr
    record = root / "data" / "inputs" / "tracking" / "detections.json"
    before = json.loads(record.read_text())
    assert "input@detections" not in json.loads(run("dvc", "status", "--json", "input@detections").stdout or "{}")

    detections.write_text('{"meta": {}, "results": {"b": 1}}')
    status = json.loads(run("dvc", "status", "--json", "input@detections").stdout)
    assert {"changed deps": {str(detections): "modified"}} in status["input@detections"]
    assert run("dvc", "repro", "input@detections").returncode == 0
    assert json.loads(record.read_text())["sha256"] != before["sha256"]
    dag = run("dvc", "dag", "--dot", "tracking").stdout
    assert '"input@detections" -> "tracking"' in dag, dag
