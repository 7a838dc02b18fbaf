"""The bad-input table (issue 10): one row per broken input, through the stage entry points.

Every row breaks one thing in a fresh copy of the user's files, runs the entry point in-process
(the same `stage_main` / `main` the command line runs) and asserts: exit code 2, exactly one
line on stderr that names the file and the field, no traceback, and no output left behind.
"""

from __future__ import annotations

import json
import os
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import pytest
import yaml

from conftest import default_params_dict, deep_update
from tracklmm.cli import stage_main

SMALL_USER_WORLD = {"scenes": {"train": 2, "val": 1, "test": 1, "base": 0}, "samples_per_scene": 6, "image_width": 320,
                    "image_height": 180, "objects_per_scene": {"min": 4, "max": 6}}
TABLES = Path("nuscenes") / "v1.0-synthetic"


@pytest.fixture(scope="module")
def user_world(tmp_path_factory):
    """A small synthetic world written in the nuScenes + DriveLM formats: the user's data to break."""
    from tracklmm.config import parse_params
    from tracklmm.data.prepare import run_prepare

    root = tmp_path_factory.mktemp("user_world")
    params = parse_params(deep_update(default_params_dict(), {"prepare": {"out_dir": str(root / "w"), "synthetic": SMALL_USER_WORLD}}))
    run_prepare(params, progress=False)
    return root / "w"


@dataclass
class Case:
    """What a row has to work with: the copied files, the params to run with, the output to watch."""

    root: Path  # the copy of the user's data
    tmp: Path
    params: dict
    out: Path  # must not exist afterwards

    def table(self, name: str) -> Path:
        return self.root / TABLES / f"{name}.json"

    def edit_json(self, path: Path, edit: Callable) -> Path:
        data = json.loads(path.read_text())
        edit(data)  # in place
        path.write_text(json.dumps(data))
        return path

    @property
    def drivelm(self) -> Path:
        return self.root / "drivelm" / "drivelm_nus.json"

    def first_frame(self, data: dict) -> dict:
        scene = next(iter(data))
        return next(iter(data[scene]["key_frames"].values()))


# ------------------------------------------------------------------------------ prepare (real mode)
def _prepare_case(user_world: Path, tmp: Path) -> Case:
    root = tmp / "user"
    shutil.copytree(user_world, root)
    out = tmp / "prepared"
    real = {"version": "v1.0-synthetic", "dataroot": str(root / "nuscenes"), "drivelm_train": str(root / "drivelm" / "drivelm_nus.json"),
            "val_scenes": ["synth-0001"]}
    return Case(root, tmp, {"prepare": {"source": "nuscenes", "out_dir": str(out), "nuscenes": real},
                            "evaluation": {"split": "val"}, "annotation": {"splits": ["train"]}}, out)


def _lidar_sample_data(c: Case) -> str:
    """Drop one key frame's LIDAR_TOP sample_data record; returns the sample token."""
    sensors = {s["token"]: s["channel"] for s in json.loads(c.table("sensor").read_text())}
    calibrated = {r["token"]: sensors[r["sensor_token"]] for r in json.loads(c.table("calibrated_sensor").read_text())}
    records = json.loads(c.table("sample_data").read_text())
    victim = next(r for r in records if r["is_key_frame"] and calibrated[r["calibrated_sensor_token"]] == "LIDAR_TOP")
    for record in records:  # the chain closes over the gap: only the key frame's lidar is missing
        if record["token"] == victim["prev"]:
            record["next"] = victim["next"]
        if record["token"] == victim["next"]:
            record["prev"] = victim["prev"]
    c.table("sample_data").write_text(json.dumps([r for r in records if r is not victim]))
    return victim["sample_token"]


def _image(c: Case, camera: str = "CAM_FRONT") -> Path:
    frame = c.first_frame(json.loads(c.drivelm.read_text()))
    return c.drivelm.parent / frame["image_paths"][camera]


def _set_image_path(c: Case, value: str) -> None:
    c.edit_json(c.drivelm, lambda d: c.first_frame(d)["image_paths"].__setitem__("CAM_FRONT", value))


def _add_to_question(c: Case, text: str) -> None:
    c.edit_json(c.drivelm, lambda d: c.first_frame(d)["QA"]["perception"][0].__setitem__(
        "Q", c.first_frame(d)["QA"]["perception"][0]["Q"] + text))


def _write_small_jpeg(path: Path, size=(100, 100)) -> None:
    from PIL import Image

    path.unlink()
    Image.new("RGB", size).save(path, format="JPEG")


PREPARE_ROWS = {
    "table_truncated": (lambda c: c.table("scene").write_text(c.table("scene").read_text()[:60]), "scene.json", None),
    "table_not_json": (lambda c: c.table("sample").write_bytes(b"\x00\x01 not json"), "sample.json", None),
    "table_missing": (lambda c: c.table("sample_annotation").unlink(), "sample_annotation.json", None),
    "record_missing_field": (lambda c: c.edit_json(c.table("ego_pose"), lambda r: r[3].pop("translation")), "ego_pose.json",
                             "translation"),
    "broken_next_chain": (lambda c: c.edit_json(c.table("sample"), lambda r: r[2].__setitem__("next", "f" * 32)), "sample.json",
                          "next"),
    "broken_prev_chain": (lambda c: c.edit_json(c.table("sample"), lambda r: r[4].__setitem__("prev", "e" * 32)), "sample.json",
                          "prev"),
    "sample_without_lidar": (_lidar_sample_data, "sample_data.json", "LIDAR_TOP"),
    "missing_image": (lambda c: _image(c, "CAM_BACK").unlink(), "drivelm_nus.json", "image_paths.CAM_BACK"),
    "image_not_an_image": (lambda c: _image(c).write_text("<html>not a jpeg</html>"), "CAM_FRONT", "image"),
    "image_wrong_size": (lambda c: _write_small_jpeg(_image(c)), "CAM_FRONT", "size"),
    "drivelm_not_json": (lambda c: c.drivelm.write_text('{"scene": '), "drivelm_nus.json", None),
    "drivelm_wrong_nesting": (lambda c: c.edit_json(c.drivelm, lambda d: d.update({k: {"frames": v["key_frames"]} for k, v in d.items()})),
                              "drivelm_nus.json", "key_frames"),
    "ctag_unknown_camera": (lambda c: _add_to_question(c, " <c9,CAM_TOP,10.0,10.0>"), "drivelm_nus.json", "QA.perception"),
    "ctag_outside_image": (lambda c: _add_to_question(c, " <c9,CAM_FRONT,1700.0,10.0>"), "drivelm_nus.json", "QA.perception"),
    "image_path_escapes_root": (lambda c: _set_image_path(c, "../../../../etc/passwd"), "drivelm_nus.json", "image_paths.CAM_FRONT"),
    "image_path_absolute": (lambda c: _set_image_path(c, "/etc/passwd"), "drivelm_nus.json", "image_paths.CAM_FRONT"),
    "image_symlink_out_of_root": (lambda c: (_image(c).unlink(), _image(c).symlink_to("/etc/hostname")), "drivelm_nus.json",
                                  "image_paths.CAM_FRONT"),
    "held_out_scene_unknown": (lambda c: c.params["prepare"]["nuscenes"].__setitem__("val_scenes", ["scene-9999"]), None,
                               "prepare.nuscenes.val_scenes"),
    "drivelm_empty": (lambda c: c.drivelm.write_text("{}"), "drivelm_nus.json", None),
    "params_unknown_key": (lambda c: c.params["prepare"].__setitem__("colour", "red"), "params.yaml", "prepare.colour"),
    "params_wrong_type": (lambda c: c.params.__setitem__("seed", "zero"), "params.yaml", "seed"),
}


def _run(stage: str, run, case: Case, capsys) -> tuple[int, str]:
    path = case.tmp / "params.yaml"
    path.write_text(yaml.safe_dump(deep_update(default_params_dict(), case.params)))
    code = stage_main(stage, run, argv=["--params", str(path)])
    return code, capsys.readouterr().err


def _assert_one_clear_line(code: int, err: str, file: str | None, field: str | None, out: Path) -> None:
    lines = err.strip().splitlines()
    assert code == 2, err
    assert len(lines) == 1 and "Traceback" not in err, err
    assert file is None or file in lines[0], lines[0]
    assert field is None or field in lines[0], lines[0]
    assert not out.exists(), f"{out} left behind"


@pytest.mark.parametrize("row", sorted(PREPARE_ROWS))
def test_prepare_bad_input(row, user_world, tmp_path, capsys):
    from tracklmm.data.prepare import run_prepare

    breakage, file, field = PREPARE_ROWS[row]
    case = _prepare_case(user_world, tmp_path)
    breakage(case)
    code, err = _run("prepare", lambda params, args: run_prepare(params, progress=False), case, capsys)
    _assert_one_clear_line(code, err, file, field, case.out)


# ------------------------------------------------------------------------------- tracking stage
def _tracking_case(micro_params, tmp: Path, source: str) -> tuple[Case, Path]:
    cfg = micro_params.tracking
    data = json.loads((Path(cfg.out_dir) / source).read_text())
    path = tmp / source
    path.write_text(json.dumps(data))
    out = tmp / "tracking"
    key = "detections" if source == "detections.json" else "external_tracks"
    params = {"tracking": {"index": cfg.index, "drivelm_dir": cfg.drivelm_dir, "annotation": cfg.annotation, "out_dir": str(out),
                           "metrics": str(tmp / "tracking.json"), key: str(path)}, "mlflow": {"enabled": False}}
    return Case(tmp, tmp, params, out), path


def _first_box(results: dict) -> tuple[str, dict]:
    token = next(t for t, boxes in results.items() if boxes)
    return token, results[token][0]


TRACKING_ROWS = {
    "detections_not_json": ("detections.json", lambda p: p.write_text("[1, 2"), None),
    "detections_nan": ("detections.json", lambda p: _edit_box(p, "translation", [1.0, float("nan"), 0.0]), "translation"),
    "detections_infinite_velocity": ("detections.json", lambda p: _edit_box(p, "velocity", [float("inf"), 0.0]), "velocity"),
    "detections_unknown_class": ("detections.json", lambda p: _edit_box(p, "detection_name", "tram"), "detection_name"),
    "detections_over_500_boxes": ("detections.json", lambda p: _edit_results(p, lambda r, t: r.__setitem__(t, r[t] * 501)), "results."),
    "detections_missing_sample": ("detections.json", lambda p: _edit_results(p, lambda r, t: r.pop(t)), "results."),
    "tracks_nan_score": ("tracks.json", lambda p: _edit_box(p, "tracking_score", float("nan")), "tracking_score"),
    "tracks_unknown_class": ("tracks.json", lambda p: _edit_box(p, "tracking_name", "tram"), "tracking_name"),
}


def _edit_results(path: Path, edit) -> None:
    data = json.loads(path.read_text())
    token, _ = _first_box(data["results"])
    edit(data["results"], token)
    path.write_text(json.dumps(data))


def _edit_box(path: Path, key: str, value) -> None:
    _edit_results(path, lambda results, token: results[token][0].__setitem__(key, value))


@pytest.mark.parametrize("row", sorted(TRACKING_ROWS))
def test_tracking_bad_input(row, micro_params, micro_pipeline, tmp_path, capsys):
    from tracklmm.tracking.run import run_tracking

    source, breakage, field = TRACKING_ROWS[row]
    case, path = _tracking_case(micro_params, tmp_path, source)
    breakage(path)
    code, err = _run("tracking", lambda params, args: run_tracking(params, progress=False), case, capsys)
    _assert_one_clear_line(code, err, path.name, field, case.out)
    assert not (tmp_path / "tracking.json").exists()


# -------------------------------------------------------------------------- evaluation command
def _questions() -> dict:
    from test_evaluation import qa, questions_file

    return questions_file({"f": [qa("What is the moving status of object <c1,CAM_FRONT,100.0,100.0>? Please select the correct "
                                    "answer from the following options: A. Going ahead. B. Stopped.", "A", 0),
                                 qa("What are the important objects?", "There is a car.", 2)]})


EVALUATION_ROWS = {
    "predictions_missing_id": (lambda q, p: p.write_text(json.dumps([{"id": "scene_f_0", "answer": "A"}])), "p.json", "scene_f_1"),
    "predictions_duplicate_id": (lambda q, p: p.write_text(json.dumps([{"id": "scene_f_0", "answer": "A"}] * 2 + [
        {"id": "scene_f_1", "answer": "x"}])), "p.json", "scene_f_0"),
    "predictions_not_json": (lambda q, p: p.write_text("[{"), "p.json", None),
    "questions_wrong_nesting": (lambda q, p: q.write_text(json.dumps({"scene": {"frames": {}}})), "q.json", "key_frames"),
}


@pytest.mark.parametrize("row", sorted(EVALUATION_ROWS))
def test_evaluation_command_bad_input(row, tmp_path, capsys):
    from tracklmm.evaluation.__main__ import main

    questions, predictions, out = tmp_path / "q.json", tmp_path / "p.json", tmp_path / "m.json"
    questions.write_text(json.dumps(_questions()))
    predictions.write_text(json.dumps([{"id": "scene_f_0", "answer": "A"}, {"id": "scene_f_1", "answer": "A car."}]))
    breakage, file, field = EVALUATION_ROWS[row]
    breakage(questions, predictions)
    code = main(["--predictions", str(predictions), "--questions", str(questions), "--out", str(out)])
    _assert_one_clear_line(code, capsys.readouterr().err, file, field, out)


# ------------------------------------------------------------------------ checkpoints (evaluation stage)
def _drop_tensor(tensors, name):
    tensors.pop(name)


def _reshape_tensor(tensors, name):
    import torch

    tensors[name] = torch.zeros(3, 3)


CHECKPOINT_ROWS = {"checkpoint_missing_key": (_drop_tensor, "declared but absent"), "checkpoint_wrong_shape": (_reshape_tensor, "wrong shape"),
                   "checkpoint_pickle_payload": (None, "pickle")}


@pytest.mark.parametrize("row", sorted(CHECKPOINT_ROWS))
def test_evaluation_stage_bad_checkpoint(row, micro_params, micro_pipeline, tmp_path, capsys):
    import torch
    from safetensors.torch import load_file, save_file

    from tracklmm.evaluation.run import run_evaluation
    from tracklmm.model.checkpoint import model_tensors, save_checkpoint
    from tracklmm.model.config import load_preset
    from tracklmm.model.lmm import TrackLMM

    model = TrackLMM(load_preset("tiny").with_changes(variant="image"), with_clip=False)
    checkpoint = save_checkpoint(tmp_path / "models" / "image" / "checkpoint", model.cfg,
                                 model_tensors(model, [n for n, _ in model.named_parameters()]), phase="all")
    weights = checkpoint / "model.safetensors"
    edit, words = CHECKPOINT_ROWS[row]
    if edit is None:
        weights.unlink()
        torch.save({"payload": torch.zeros(1)}, weights)  # a pickle under the safetensors name
    else:
        tensors = load_file(str(weights))
        edit(tensors, sorted(tensors)[0])
        save_file(tensors, str(weights))
    out = tmp_path / "evaluation"
    case = Case(tmp_path, tmp_path, {
        "training": {"index": micro_params.training.index, "feature_cache": str(tmp_path / "cache"), "windows": micro_params.training.windows},
        "evaluation": {"questions_dir": micro_params.drivelm.out_dir, "models_dir": str(tmp_path / "models"), "out_dir": str(out),
                       "metrics_dir": str(tmp_path / "metrics"), "judge": "none"}, "mlflow": {"enabled": False}}, out)
    code, err = _run("evaluation", lambda params, args: run_evaluation(params, "image"), case, capsys)
    _assert_one_clear_line(code, err, "model.safetensors", None, out)
    assert words in err
    assert not (tmp_path / "metrics").exists()


def test_the_table_has_at_least_30_rows():
    rows = len(PREPARE_ROWS) + len(TRACKING_ROWS) + len(EVALUATION_ROWS) + len(CHECKPOINT_ROWS)
    assert rows >= 30, rows
    assert os.environ.get("MLFLOW_TRACKING_URI", "").startswith("sqlite:///")  # never the repository's store
