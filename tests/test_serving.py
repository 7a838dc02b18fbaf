"""Asking a trained model: `python -m tracklmm.ask` and the pyfunc model behind `mlflow models serve`."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path

import numpy as np
import pytest
import yaml
from conftest import free_port
from test_dvc import SMALL

from tracklmm.ask import Asker, load_for_asking, main
from tracklmm.data.ctag import format_ctag
from tracklmm.data.nuscenes_db import open_nuscenes
from tracklmm.layout import upstream
from tracklmm.runs.registry import asker_settings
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


@pytest.mark.timeout(240)
def test_mlflow_models_serve_answers_like_ask(trained_params, tagged_question):
    scene, frame, question, _ = tagged_question
    port = free_port()
    server = subprocess.Popen(
        [
            str(Path(sys.executable).parent / "mlflow"),
            "models",
            "serve",
            "-m",
            "models:/tracklmm-tracks@candidate",
            "--env-manager",
            "local",
            "-h",
            "127.0.0.1",
            "-p",
            str(port),
        ],
        env=_env_with_venv(),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        start_new_session=True,
    )
    try:
        deadline = time.time() + 180
        while True:
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{port}/ping", timeout=2) as reply:
                    if reply.status == 200:
                        break
            except OSError:
                if server.poll() is not None or time.time() > deadline:
                    pytest.fail(f"mlflow models serve did not come up: {server.stderr.read().decode()[-2000:]}")
                time.sleep(1)
        body = json.dumps({"dataframe_records": [{"scene": scene, "frame": str(frame), "question": question}]})
        request = urllib.request.Request(
            f"http://127.0.0.1:{port}/invocations", data=body.encode(), headers={"Content-Type": "application/json"}
        )
        with urllib.request.urlopen(request, timeout=60) as reply:
            served = json.loads(reply.read())["predictions"][0]
        for rows, words in (  # bad requests: 400, the row and the field named, no stack trace
            ([{"scene": scene, "frame": str(frame)}], "row 0: question is missing"),
            ([{"scene": scene, "frame": str(frame), "question": "x" * 7_600_000}], "row 0: question must be"),
            ([{"scene": scene, "frame": str(frame), "question": question}] * 500, "500 rows: at most"),
            ([{"scene": "no-such-scene", "frame": "0", "question": question}], "row 0: "),
            ([{"scene": scene, "frame": str(frame), "question": question, "tracks": "lidar"}], "row 0: tracks"),
        ):
            status, reply = _post(port, {"dataframe_records": rows})
            assert status == 400 and words in reply["message"] and "stack_trace" not in reply, (status, reply)
    finally:
        os.killpg(server.pid, 15)
        server.wait(timeout=30)
    asker = Asker(*load_for_asking("models:/tracklmm-tracks@candidate"), _settings(trained_params))
    expected = asker.answer(asker.sample_token(scene, str(frame)), question)
    assert served["answer"] == expected["answer"]
    assert json.loads(served["tracks"]) == expected["tracks"]
