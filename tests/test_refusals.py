"""Refused in one line, before any work, with nothing replaced: a user's file at an output path
whatever it looks like, an output inside an input, another writer's output, a store that takes no
writes, and the inputs that once ended in a traceback or a long wait (damaged weight and cache
files, YAML the loader chokes on, a judge with no key, an unreachable tracking server, images that
would decode into gigabytes)."""

from __future__ import annotations

import json
import os
import shutil
import socket
import struct
import subprocess
from pathlib import Path

import pytest
import torch
import yaml
from conftest import REPO, check_params, deep_update, png_header, write_params
from test_outputs import STAGE_OUTPUTS, _stage_params, digest, leftovers, one_line

from tracklmm.cli import stage_main
from tracklmm.config import parse_params
from tracklmm.errors import InputError
from tracklmm.layout import stage_outputs

# ------------------------------------------------------------------ ownership by record, end to end
USERS_FILES = {  # a file output -> what a user's file there may look like (once taken for ours)
    ("annotation", "out"): b'[{"id": "scene_0_0", "question": "Q", "answer": "my prediction"}]',
    ("annotation", "stats"): b'{"synthetic_world": false, "mine": true}',
    ("tracking", "metrics"): b'{"synthetic_world": true, "amota": 0.9}',
    ("report", "plot"): b"\x89PNG\r\n\x1a\n" + bytes(64),
    ("report", "summary"): b'{"synthetic_world": true, "variants": {}}',
    ("report", "markdown"): b"<!-- written by the tracklmm report stage; every run replaces this file -->\nmine",
    ("pretraining", "loss"): b"step,loss,lr\n1,0.5,0.001\n",
}


@pytest.mark.parametrize("stage, name", sorted(USERS_FILES), ids=["-".join(k) for k in sorted(USERS_FILES)])
def test_a_users_file_at_an_output_is_refused_whatever_it_starts_with(stage, name, trained_params, tmp_path, capsys):
    options, variant, _ = STAGE_OUTPUTS[stage]
    params_path = _stage_params(trained_params, tmp_path, stage)
    output = stage_outputs(parse_params(yaml.safe_load(params_path.read_text())), stage, variant)[name]
    output.path.parent.mkdir(parents=True, exist_ok=True)
    output.path.write_bytes(USERS_FILES[stage, name])
    before = digest(tmp_path / "o")
    code = stage_main(stage, options=lambda args: options, argv=["--params", str(params_path)])
    line = one_line(code, capsys.readouterr().err)
    assert line.startswith(f"{stage}: error: {output.path}: {output.key}: ") and "no record of it" in line
    assert digest(tmp_path / "o") == before and leftovers(output.path.parent) == []


def test_a_users_file_put_inside_our_output_directory_stops_the_next_run(
    micro_params, micro_pipeline, tmp_path, capsys
):
    params_path = _stage_params(micro_params, tmp_path, "drivelm")
    assert stage_main("drivelm", argv=["--params", str(params_path)]) == 0
    notes = tmp_path / "o" / "drivelm" / "my_notes.txt"
    notes.write_text("mine")
    before = digest(tmp_path / "o")
    line = one_line(stage_main("drivelm", argv=["--params", str(params_path)]), capsys.readouterr().err)
    assert line.startswith(f"drivelm: error: {notes}: drivelm.out_dir: not written by drivelm")
    assert digest(tmp_path / "o") == before


def test_an_output_inside_the_users_input_is_refused_also_through_dotdot_and_a_link(tmp_path, capsys):
    data = tmp_path / "datasets"
    (data / "nuscenes").mkdir(parents=True)
    (data / "drivelm").mkdir()
    (tmp_path / "link").symlink_to(data / "nuscenes")
    real = {
        "source": "nuscenes",
        "nuscenes": {
            "dataroot": str(data / "nuscenes"),
            "drivelm_train": str(data / "drivelm" / "train.json"),
            "drivelm_test": None,
            "val_scenes": ["scene-0001"],
        },
    }
    for inside in (
        data / "nuscenes" / "qa.json",
        data / "drivelm" / ".." / "nuscenes" / "v1.0-trainval" / "qa.json",
        tmp_path / "link" / "qa.json",
    ):
        params = write_params(
            tmp_path / "p.yaml",
            {"prepare": real, "annotation": {"out": str(inside), "splits": ["train"]}, "evaluation": {"split": "val"}},
        )
        line = one_line(check_params("annotation", params), capsys.readouterr().err)
        assert "annotation.out" in line and "lies inside prepare.nuscenes.dataroot" in line, line


def test_the_evaluation_command_never_replaces_another_writers_output(tmp_path, capsys):
    """metrics/evaluation/tracks.json is the evaluation@tracks stage's (dvc.lock says so)."""
    from test_bad_input import _questions

    from tracklmm.evaluation.__main__ import main

    target = REPO / "metrics" / "evaluation" / "tracks.json"
    before = target.read_bytes()
    questions, predictions = tmp_path / "q.json", tmp_path / "p.json"
    questions.write_text(json.dumps(_questions()))
    predictions.write_text(json.dumps([{"id": "scene_f_0", "answer": "A"}, {"id": "scene_f_1", "answer": "A car."}]))
    code = main(["--predictions", str(predictions), "--questions", str(questions), "--out", str(target)])
    line = one_line(code, capsys.readouterr().err)
    assert line.startswith(f"evaluation: error: {target}: --out: ") and target.read_bytes() == before


@pytest.mark.skipif(os.geteuid() != 0 or not shutil.which("chattr"), reason="chattr +i needs root and chattr")
def test_a_read_only_mlflow_store_stops_the_stage_before_its_outputs_are_touched(
    micro_params, micro_pipeline, tmp_path, monkeypatch, capsys
):

    raw = deep_update(
        json.loads(micro_params.model_dump_json()),
        {"tracking": {"out_dir": str(tmp_path / "tracking"), "metrics": str(tmp_path / "tracking.json")}},
    )
    params = tmp_path / "p.yaml"
    params.write_text(yaml.safe_dump(raw))
    store = tmp_path / "store" / "mlflow.db"
    store.parent.mkdir()
    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{store}")

    assert stage_main("tracking", options=lambda a: {"progress": False}, argv=["--params", str(params)]) == 0
    capsys.readouterr()
    before = digest(tmp_path / "tracking"), digest(tmp_path / "tracking.json")
    params.write_text(yaml.safe_dump(deep_update(raw, {"tracking": {"tracker": {"max_age": 1}}})))
    subprocess.run(["chattr", "+i", str(store)], check=True)
    try:
        code = stage_main("tracking", options=lambda a: {"progress": False}, argv=["--params", str(params)])
    finally:
        subprocess.run(["chattr", "-i", str(store)], check=True)
    line = one_line(code, capsys.readouterr().err)
    assert "MLFLOW_TRACKING_URI" in line and "read-only" in line, line
    assert (digest(tmp_path / "tracking"), digest(tmp_path / "tracking.json")) == before


@pytest.mark.slow
def test_a_tracking_server_that_does_not_answer_is_one_line_within_its_bounded_retries(tmp_path, monkeypatch, capsys):
    """A server that accepts the connection and never replies: MLflow's own defaults retry for
    minutes; the stage's first contact is bounded (1 retry, 5 s each)."""
    silent = socket.socket()
    silent.bind(("127.0.0.1", 0))
    silent.listen(16)
    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"http://127.0.0.1:{silent.getsockname()[1]}")

    from tracklmm.runs.mlflow_runs import use_experiment

    try:
        with pytest.raises(InputError, match="cannot be opened for writing") as err:
            use_experiment("tracklmm")
    finally:
        silent.close()
    assert err.value.field == "MLFLOW_TRACKING_URI" and "MLFLOW_HTTP_REQUEST_TIMEOUT" not in os.environ


# -------------------------------------------------------------------------- params that choke YAML
PARAMS_TEXT = (REPO / "params.yaml").read_text()


@pytest.mark.parametrize(
    "case, text, words",
    [
        ("nested_100000_deep", PARAMS_TEXT + "\nextra: " + "[" * 100_000 + "]" * 100_000, "nested too deeply"),
        ("seed_of_5000_digits", PARAMS_TEXT.replace("seed: 0", "seed: " + "7" * 5000, 1), "4300 digits"),
        ("a_100_MB_file", PARAMS_TEXT + "#" * (100 << 20), "a params file is a few KB"),
    ],
)
def test_params_the_yaml_loader_chokes_on_are_one_line(case, text, words, tmp_path, capsys):
    path = tmp_path / "params.yaml"
    path.write_text(text)
    line = one_line(check_params("prepare", path), capsys.readouterr().err)
    assert line.startswith(f"prepare: error: {path}: ") and words in line


def test_yaml_merge_keys_are_yaml(tmp_path, capsys):
    text = PARAMS_TEXT.replace("  ablation: default", "  <<: {ablation: merged}  #", 1)
    path = tmp_path / "params.yaml"
    path.write_text(text)
    from tracklmm.config import load_params

    assert load_params(path).mlflow.ablation == "merged"
    doubled = tmp_path / "doubled.yaml"
    doubled.write_text(PARAMS_TEXT.replace("seed: 0", "seed: 0\nseed: 1", 1))
    with pytest.raises(InputError, match="duplicate key 'seed'"):
        load_params(doubled)


# ------------------------------------------------------------------------- the judge and its key
def test_a_scored_split_with_the_openai_judge_and_no_key_is_refused_at_params_load(tmp_path, monkeypatch, capsys):
    monkeypatch.delenv("TRACKLMM_NO_SUCH_KEY", raising=False)
    judged = {"evaluation": {"judge": "openai", "judge_key_env": "TRACKLMM_NO_SUCH_KEY", "split": "val"}}
    path = write_params(tmp_path / "p.yaml", judged)
    line = one_line(check_params("prepare", path), capsys.readouterr().err)
    assert "evaluation.judge_key_env" in line and "$TRACKLMM_NO_SUCH_KEY, which is not set" in line
    keyless = write_params(tmp_path / "q.yaml", deep_update(judged, {"evaluation": {"judge_key_env": None}}))
    assert check_params("prepare", keyless) == 0  # a local endpoint
    monkeypatch.setenv("TRACKLMM_NO_SUCH_KEY", "sk-test")
    assert check_params("prepare", path) == 0


def test_the_evaluation_command_with_the_openai_judge_and_no_key_fails_at_once(tmp_path, monkeypatch, capsys):
    from test_bad_input import _questions

    from tracklmm.evaluation.__main__ import main

    monkeypatch.delenv("OPENAI_API_KEY", raising=False)
    questions, predictions = tmp_path / "q.json", tmp_path / "p.json"
    questions.write_text(json.dumps(_questions()))
    predictions.write_text(json.dumps([{"id": "scene_f_0", "answer": "A"}, {"id": "scene_f_1", "answer": "A car."}]))
    argv = ["--predictions", str(predictions), "--questions", str(questions), "--out", str(tmp_path / "m.json")]
    line = one_line(main([*argv, "--judge", "openai", "--judge-url", "http://127.0.0.1:9"]), capsys.readouterr().err)
    assert "--judge-key-env" in line and "$OPENAI_API_KEY, which is not set" in line
    assert not (tmp_path / "m.json").exists()


# ------------------------------------------------------------------------ damaged files of weights
def _safetensors_header(path: Path, header: bytes, declared: int | None = None) -> Path:
    path.write_bytes(struct.pack("<Q", len(header) if declared is None else declared) + header)
    return path


def test_damaged_safetensors_files_are_one_error_naming_the_file(tmp_path):
    from safetensors.torch import save_file

    from tracklmm.model.tensorfiles import load_safetensors

    whole = tmp_path / "whole.safetensors"
    save_file({"w": torch.ones(64, 64)}, str(whole))
    cases = {
        "truncated": lambda p: p.write_bytes(whole.read_bytes()[: whole.stat().st_size // 2]),
        "huge_header": lambda p: _safetensors_header(p, b"{}", declared=1 << 40),
        "header_not_json": lambda p: _safetensors_header(p, b"not json at all"),
        "empty": lambda p: p.write_bytes(b""),
    }
    for case, make in cases.items():
        path = tmp_path / f"{case}.safetensors"
        make(path)
        with pytest.raises(InputError) as err:
            load_safetensors(path)
        assert err.value.file == str(path) and "not a readable safetensors file" in err.value.message, case


def test_a_damaged_clip_cache_entry_names_its_file_and_the_way_out(tmp_path):
    from safetensors.torch import save_file

    from tracklmm.model.clip_encoder import read_cache_entry

    entry = tmp_path / "0123.safetensors"
    save_file({"tokens": torch.ones(5, 8)}, str(entry))
    assert read_cache_entry(entry).shape == (5, 8)
    entry.write_bytes(entry.read_bytes()[:40])
    with pytest.raises(InputError, match="delete it and the next run computes it again") as err:
        read_cache_entry(entry)
    assert err.value.file == str(entry) and err.value.field == "training.feature_cache"
    save_file({"tokens": torch.full((5, 8), float("nan"))}, str(entry))
    with pytest.raises(InputError, match="no finite 2-D 'tokens'"):
        read_cache_entry(entry)


def test_a_corrupt_tokenizer_is_one_error_naming_its_directory(tmp_path):
    from tracklmm.model.tokenizer import load_tokenizer, train_bpe

    train_bpe(["the car ahead is stopped"] * 20, 300, tmp_path / "tok")
    tokenizer_json = tmp_path / "tok" / "tokenizer.json"
    tokenizer_json.write_text(tokenizer_json.read_text()[:200])
    with pytest.raises(InputError, match="cannot load a tokenizer") as err:
        load_tokenizer(tmp_path / "tok")
    assert err.value.file == str(tmp_path / "tok")


# --------------------------------------------------------------------------------- images
def test_an_image_that_would_decode_into_gigabytes_is_refused_even_after_the_devkit_lifted_pillows_limit(tmp_path):
    from nuscenes.nuscenes import NuScenes  # noqa: F401  (imports the devkit's map code, which lifts the limit)
    from PIL import Image

    from tracklmm.images import PIXEL_LIMIT, open_image

    assert Image.MAX_IMAGE_PIXELS is None or Image.MAX_IMAGE_PIXELS > PIXEL_LIMIT  # what the devkit does
    bomb = tmp_path / "bomb.png"
    bomb.write_bytes(png_header(30000, 30000))
    with pytest.raises(InputError, match="30000x30000 pixels, more than 89,478,485") as err:
        with open_image(bomb):
            raise AssertionError("never decoded")
    assert err.value.file == str(bomb)
    with open_image(_small_png(tmp_path / "fine.png")) as image:
        assert image.size == (16, 9)


def _small_png(path: Path) -> Path:
    from PIL import Image

    Image.new("RGB", (16, 9)).save(path)
    return path
