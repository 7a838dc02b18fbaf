"""Asking a trained model: `python -m tracklmm.ask` and the pyfunc model behind `mlflow models serve`."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path

import numpy as np
import pytest
import yaml
from conftest import REPO, free_port
from test_dvc import SMALL

from tracklmm.ask import Asker, ObservationAsker, load_for_asking, main
from tracklmm.data.ctag import format_ctag
from tracklmm.data.nuscenes_db import open_nuscenes
from tracklmm.inputs.observation import parse_observation
from tracklmm.layout import upstream
from tracklmm.observe import main as observe
from tracklmm.runs.registry import asker_settings, serving_settings
from tracklmm.tracking.keyobjects import project_to_camera


def _settings(params) -> dict:
    return asker_settings(upstream(params), params.training, params.tracking.key_objects)


@pytest.fixture(scope="module")
def params_file(trained_params, tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("ask") / "params.yaml"
    path.write_text(yaml.safe_dump(trained_params.model_dump(mode="json")))
    return path


@pytest.fixture(scope="module")
def tagged_question(trained_params):
    """A question whose c-tag names a real object: (scene name, frame number, question, instance token)."""
    prepared = Path(trained_params.prepare.out_dir)
    index = json.loads((prepared / "index.json").read_text())
    nusc = open_nuscenes(prepared / index["dataroot"], index["version"])
    scene = nusc.get("scene", nusc.sample[0]["scene_token"])
    token, frame = scene["first_sample_token"], 0
    for _ in range(6):  # a frame with history
        token, frame = nusc.get("sample", token)["next"], frame + 1
    sample = nusc.get("sample", token)
    camera = nusc.get("sample_data", sample["data"]["CAM_FRONT"])
    for ann_token in sample["anns"]:
        ann = nusc.get("sample_annotation", ann_token)
        if not ann["category_name"].startswith("vehicle."):
            continue
        uv, in_front = project_to_camera(nusc, token, "CAM_FRONT", np.array([ann["translation"]]))
        if in_front[0] and 0 < uv[0, 0] < camera["width"] and 0 < uv[0, 1] < camera["height"]:
            tag = format_ctag(1, "CAM_FRONT", float(uv[0, 0]), float(uv[0, 1]))
            return scene["name"], frame, f"What is the moving status of object {tag}?", ann["instance_token"]
    pytest.fail("the pipeline's world has no vehicle in front of the ego at frame 6 of its first scene")


def test_ask_puts_the_named_object_first(trained_params, params_file, tagged_question, capsys):
    scene, frame, question, instance = tagged_question
    checkpoint = Path(trained_params.training.finetuning.out_dir) / "tracks" / "checkpoint"
    code = main(
        [
            "--checkpoint",
            str(checkpoint),
            "--scene",
            scene,
            "--frame",
            str(frame),
            "--question",
            question,
            "--tracks",
            "gt",
            "--params",
            str(params_file),
        ]
    )
    out = capsys.readouterr().out.splitlines()
    assert code == 0  # out[0] is the answer (the tiny model's may be empty)
    assert out[1].startswith("tracks used (gt")
    assert out[2].split()[1] == instance  # slot 0: the object the c-tag names
    assert 2 <= len(out) - 2 <= trained_params.tracking.key_objects.max_objects


def test_ask_from_the_registry_matches_the_folder(trained_params, tagged_question):
    scene, frame, question, _ = tagged_question
    folder = Asker(
        *load_for_asking(str(Path(trained_params.training.finetuning.out_dir) / "tracks" / "checkpoint")),
        _settings(trained_params),
    )
    registry = Asker(*load_for_asking("models:/tracklmm-tracks@candidate"), _settings(trained_params))
    sample = folder.sample_token(scene, str(frame))
    assert folder.answer(sample, question) == registry.answer(sample, question)


def test_ask_bad_scene_is_one_line(trained_params, params_file, capsys):
    checkpoint = Path(trained_params.training.finetuning.out_dir) / "tracks" / "checkpoint"
    code = main(
        [
            "--checkpoint",
            str(checkpoint),
            "--scene",
            "no-such-scene",
            "--frame",
            "0",
            "--question",
            "Hi?",
            "--params",
            str(params_file),
        ]
    )
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1
    assert err[0].startswith("ask: error: ") and "scene.json" in err[0] and "no-such-scene" in err[0]


def test_ask_refuses_a_ctag_outside_its_image_and_a_question_that_is_no_text(
    trained_params, params_file, tagged_question, capsys
):
    scene, frame, _, _ = tagged_question
    checkpoint = str(Path(trained_params.training.finetuning.out_dir) / "tracks" / "checkpoint")
    argv = ["--checkpoint", checkpoint, "--scene", scene, "--frame", str(frame), "--params", str(params_file)]
    size = f"{SMALL['image_width']}x{SMALL['image_height']}"  # the pipeline's world
    for question, words in (
        ("What is <c1,CAM_FRONT,5000.0,5000.0> doing?", f"lies outside the {size} image"),
        ("Is it moving?\udcff", "--question: not UTF-8 text"),  # bytes the shell passed undecoded
    ):
        code = main([*argv, "--question", question])
        err = capsys.readouterr().err.strip().splitlines()
        assert code == 2 and len(err) == 1 and words in err[0], err


def _post(port: int, body: dict) -> tuple[int, dict]:
    request = urllib.request.Request(
        f"http://127.0.0.1:{port}/invocations",
        data=json.dumps(body).encode(),
        headers={"Content-Type": "application/json"},
    )
    try:
        with urllib.request.urlopen(request, timeout=60) as reply:
            return reply.status, json.loads(reply.read())
    except urllib.error.HTTPError as err:
        return err.code, json.loads(err.read())


def test_served_rows_are_checked_before_any_work():
    from tracklmm.serving.pyfunc_model import MAX_ROWS, check_rows

    good = {"scene": "scene-0001", "frame": 3, "question": "Is it moving?"}
    assert check_rows([good]) == [{**good, "tracks": "tracker"}]
    for rows, words in (
        ([], "no rows"),
        ([good] * (MAX_ROWS + 1), f"at most {MAX_ROWS}"),
        ([{**good, "frame": True}], "row 0: frame must be"),
        ([{**good, "colour": "red"}], "unknown column"),
        ([good, {**good, "question": " "}], "row 1: question must be"),
        (["a string"], "row 0: not a record"),
    ):
        with pytest.raises(Exception, match=words):
            check_rows(rows)


def _env_with_venv() -> dict:
    """The server execs `uvicorn` by name: the venv's bin must be on PATH (make test puts it there)."""
    return {**os.environ, "PATH": f"{Path(sys.executable).parent}:{os.environ.get('PATH', '')}"}


def _serve(model: str, port: int, *, env: dict | None = None, cwd: Path | None = None) -> subprocess.Popen:
    """`mlflow models serve` of ``model`` on 127.0.0.1:``port``, once it answers /ping."""
    server = subprocess.Popen(
        [
            str(Path(sys.executable).parent / "mlflow"),
            "models",
            "serve",
            "-m",
            model,
            "--env-manager",
            "local",
            "-h",
            "127.0.0.1",
            "-p",
            str(port),
        ],
        env=env or _env_with_venv(),
        cwd=cwd,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        start_new_session=True,
    )
    deadline = time.time() + 180
    while True:
        try:
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/ping", timeout=2) as reply:
                if reply.status == 200:
                    return server
        except OSError:
            if server.poll() is not None or time.time() > deadline:
                os.killpg(server.pid, 15)
                pytest.fail(f"mlflow models serve did not come up: {server.stderr.read().decode()[-2000:]}")
            time.sleep(1)


def test_the_registered_model_answers_scene_frame_rows_like_ask(trained_params, tagged_question):
    """A row naming a scene and frame of the prepared data: the pyfunc model, as MLflow loads it to
    serve, answers as `ask` does. Served over HTTP, with its bad requests: the next test."""
    import mlflow
    import pandas as pd

    scene, frame, question, _ = tagged_question
    served = mlflow.pyfunc.load_model("models:/tracklmm-tracks@candidate").predict(
        pd.DataFrame([{"scene": scene, "frame": str(frame), "question": question}])
    )[0]
    asker = Asker(*load_for_asking("models:/tracklmm-tracks@candidate"), _settings(trained_params))
    expected = asker.answer(asker.sample_token(scene, str(frame)), question)
    assert served["answer"] == expected["answer"]
    assert json.loads(served["tracks"]) == expected["tracks"]


@pytest.mark.timeout(300)
def test_a_copy_of_the_registered_model_answers_an_observation_without_the_checkout(
    trained_params, tagged_question, tmp_path
):
    """The registered version copied to another folder, the checkout it was logged from gone (its
    paths point nowhere) and this checkout's code hidden from the server's processes (the model's
    own copy of the code serves): the logged input example and a request made of one frame's
    files (images, ego poses, detections) are answered, as ObservationAsker answers them here."""
    import mlflow

    scene, frame, question, _ = tagged_question
    copy = tmp_path / "model"
    shutil.copytree(mlflow.artifacts.download_artifacts("models:/tracklmm-tracks@candidate"), copy)
    assert (copy / "code" / "tracklmm" / "serving" / "pyfunc_model.py").is_file()
    assert (copy / "artifacts" / "bundle" / "checkpoint" / "model.safetensors").is_file()
    mlmodel = yaml.safe_load((copy / "MLmodel").read_text())
    config = mlmodel["flavors"]["python_function"]["config"]  # MLflow keeps model_config here
    gone = tmp_path / "moved-away"
    for key in ("index", "feature_cache", "tracks"):
        config[key] = str(gone / Path(config[key]).name)
    (copy / "MLmodel").write_text(yaml.safe_dump(mlmodel))
    assert {c["name"] for c in json.loads(mlmodel["signature"]["inputs"])} >= {"question", "observation"}
    hide = tmp_path / "site"  # imported by every Python the server starts, after the venv's paths
    hide.mkdir()
    (hide / "sitecustomize.py").write_text(
        f"import sys\nsys.path[:] = [p for p in sys.path if p != {str(REPO / 'src')!r}]\n"
    )
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()

    params = tmp_path / "params.yaml"
    params.write_text(yaml.safe_dump(trained_params.model_dump(mode="json")))
    request = tmp_path / "frame.json"
    assert observe(["--scene", scene, "--frame", str(frame), "--out", str(request), "--params", str(params)]) == 0
    rows = [{"question": question, "observation": request.read_text()}]

    port = free_port()
    server = _serve(str(copy), port, env=_env_with_venv() | {"PYTHONPATH": str(hide)}, cwd=elsewhere)
    try:
        status, example = _post(port, json.loads((copy / "serving_input_example.json").read_text()))
        assert status == 200 and isinstance(example["predictions"][0]["answer"], str), example
        status, reply = _post(port, {"dataframe_records": rows})
        assert status == 200, reply
        served = reply["predictions"][0]
        broken = json.loads(request.read_text())
        broken["frames"][-1]["images"]["CAM_FRONT"] = "not base64!"
        by_name = {"scene": scene, "frame": str(frame), "question": question}
        for bad, words in (  # bad requests: 400, the row and the field named, no stack trace
            ([by_name], "send {question, observation} rows"),  # the checkout it was logged from is gone
            ([{**rows[0], "observation": json.dumps(broken)}], "row 0: observation: frames[4].images.CAM_FRONT"),
            ([{"observation": rows[0]["observation"]}], "row 0: question is missing"),
            ([{**rows[0], "question": "x" * 7_600_000}], "row 0: question must be"),
            ([by_name] * 500, "500 rows: at most"),
            ([{**by_name, "tracks": "lidar"}], "row 0: tracks"),
            ([{**rows[0], "scene": scene}], "row 0: an observation row takes no scene"),
        ):
            status, refused = _post(port, {"dataframe_records": bad})
            assert status == 400 and words in refused["message"] and "stack_trace" not in refused, (status, refused)
    finally:
        os.killpg(server.pid, 15)
        server.wait(timeout=30)
    asker = ObservationAsker(
        *load_for_asking("models:/tracklmm-tracks@candidate"),
        serving_settings(upstream(trained_params), trained_params.training, trained_params.tracking),
    )
    expected = asker.answer(parse_observation(request.read_text(), asker.max_frames), question)
    assert served["answer"] == expected["answer"] and json.loads(served["tracks"]) == expected["tracks"]
    assert expected["tracks"] and len(expected["tracks"]) <= trained_params.tracking.key_objects.max_objects
    # slot 0 is the object the c-tag names, tracked from the frame's detections inside the model
    # as the tracking stage tracked the whole scene: the same place in the ego frame
    pipeline = Asker(*load_for_asking("models:/tracklmm-tracks@candidate"), _settings(trained_params))
    named = pipeline.answer(pipeline.sample_token(scene, str(frame)), question)["tracks"][0]
    assert np.hypot(expected["tracks"][0]["x"] - named["x"], expected["tracks"][0]["y"] - named["y"]) < 1.0
