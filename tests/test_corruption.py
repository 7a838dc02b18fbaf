"""Random corruptions of valid inputs (issue 19), one property per input kind: each seeded
corruption (a field dropped, a wrong type, a NaN, a duplicate, a dangling reference) ends in one
clean line naming the file (exit 2, no output) or in output identical to the valid file's.
Never a traceback, never a silent change."""

from __future__ import annotations

import copy
import json
import random
import shutil
from pathlib import Path

import pytest
import yaml
from conftest import deep_update, default_params_dict

from tracklmm import pipeline
from tracklmm.cli import guarded, stage_main

CASES = int(__import__("os").environ.get("TRACKLMM_CORRUPTION_CASES", "16"))
KINDS = ("drop", "wrong_type", "nan", "duplicate", "dangling")


def _outcome(code: int, err: str, file_name: str, out: Path, produced, expected) -> str:
    """'error' or 'same'; anything else fails the test with what happened."""
    lines = err.strip().splitlines()
    if code == 0:
        assert produced() == expected, "accepted, but the output changed"
        return "same"
    assert code == 2 and len(lines) == 1 and "Traceback" not in err, err[-3000:]
    assert file_name in lines[0], lines[0]
    assert not out.exists(), f"{out} left behind"
    return "error"


def _wrong_type(value):
    if isinstance(value, bool):
        return "yes"
    if isinstance(value, (int, float)):
        return str(value)
    if isinstance(value, str):
        return 12345
    if isinstance(value, list):
        return {"list": value}
    if isinstance(value, dict):
        return [value]
    return 1.5


def _leaves(tree, prefix=()):
    if isinstance(tree, dict):
        for key, value in tree.items():
            yield from _leaves(value, prefix + (key,))
    elif isinstance(tree, list) and tree and not all(isinstance(v, (int, float)) for v in tree):
        for n, value in enumerate(tree):
            yield from _leaves(value, prefix + (n,))
    else:
        yield prefix, tree


def _at(tree, path):
    for key in path[:-1]:
        tree = tree[key]
    return tree


# ------------------------------------------------------------------------------------- params
def _corrupt_params(seed, tmp_path, capsys) -> str:
    rng = random.Random(seed)
    raw = default_params_dict()
    kind = KINDS[seed % len(KINDS)]
    leaves = [p for p, v in _leaves(raw) if p and isinstance(p[-1], str)]
    path = rng.choice(leaves)
    text = None
    if kind == "drop":
        del _at(raw, path)[path[-1]]
    elif kind == "wrong_type":
        _at(raw, path)[path[-1]] = _wrong_type(_at(raw, path)[path[-1]])
    elif kind == "nan":
        numeric = [p for p, v in _leaves(raw) if isinstance(v, float)]
        path = rng.choice(numeric)
        _at(raw, path)[path[-1]] = float("nan")
    elif kind == "duplicate":
        text = yaml.safe_dump(raw, sort_keys=False)
        line = rng.choice([line for line in text.splitlines() if ":" in line and not line.endswith(":")])
        text = text.replace(line + "\n", line + "\n" + line + "\n", 1)
    else:  # a reference inside the params that leads nowhere: a model field, a variant, a split
        dangling = [
            ("training", "model_overrides", {"llm.hidden_sizes": 64}),
            ("training", "track_overrides", {"encoder.dim": 8}),
            ("training", "variants", ["image", "tracks_v2"]),
            ("annotation", "splits", ["train", "test", "base2"]),
        ]
        section, key, value = rng.choice(dangling)
        raw[section][key] = value
    params = tmp_path / "params.yaml"
    params.write_text(text if text is not None else yaml.safe_dump(raw))
    from tracklmm.config import load_params, parse_params
    from tracklmm.layout import check_layout

    code = guarded("prepare", lambda: check_layout(load_params(params), source=str(params)))

    expected = parse_params(default_params_dict()).model_dump()
    return _outcome(
        code,
        capsys.readouterr().err,
        "params.yaml",
        tmp_path / "prepared",
        lambda: load_params(params).model_dump(),
        expected,
    )


# --------------------------------------------------------------------------- nuScenes tables
@pytest.fixture(scope="module")
def world(tmp_path_factory):
    from test_bad_input import SMALL_USER_WORLD

    from tracklmm.config import parse_params

    root = tmp_path_factory.mktemp("world")
    pipeline.call(
        "prepare",
        parse_params(
            deep_update(default_params_dict(), {"prepare": {"out_dir": str(root / "w"), "synthetic": SMALL_USER_WORLD}})
        ),
        progress=False,
    )
    return root / "w"


def _real_prepare(world: Path, tmp: Path, capsys):
    """The user's copy of the world, and a function running prepare (real mode) on it."""
    user = tmp / "user"
    shutil.copytree(world, user)
    out = tmp / "prepared"
    params = tmp / "params.yaml"
    params.write_text(
        yaml.safe_dump(
            deep_update(
                default_params_dict(),
                {
                    "annotation": {"splits": ["train"]},
                    "evaluation": {"split": "val"},
                    "prepare": {
                        "source": "nuscenes",
                        "out_dir": str(out),
                        "nuscenes": {
                            "version": "v1.0-synthetic",
                            "dataroot": str(user / "nuscenes"),
                            "val_scenes": ["synth-0001"],
                            "drivelm_train": str(user / "drivelm" / "drivelm_nus.json"),
                        },
                    },
                },
            )
        )
    )

    def run() -> tuple[int, str]:
        code = stage_main("prepare", options=lambda a: {"progress": False}, argv=["--params", str(params)])
        return code, capsys.readouterr().err

    def index():
        data = json.loads((out / "index.json").read_text())
        data.pop("tables_checked")  # the tables' hash: it follows any byte
        return data

    return user, out, run, index


def _corrupt_nuscenes_tables(seed, world, tmp_path, capsys) -> str:
    from tracklmm.data.nuscenes_db import SCHEMA

    user, out, run, index = _real_prepare(world, tmp_path, capsys)
    assert run()[0] == 0
    expected = index()
    shutil.rmtree(out)
    rng = random.Random(seed)
    kind = KINDS[seed % len(KINDS)]
    table = rng.choice(sorted(SCHEMA))
    path = user / "nuscenes" / "v1.0-synthetic" / f"{table}.json"
    records = json.loads(path.read_text())
    record = rng.choice(records)
    field = rng.choice(sorted(record))
    text = None
    if kind == "drop":
        record.pop(field)
    elif kind == "wrong_type":
        record[field] = _wrong_type(record[field])
    elif kind == "nan":
        numeric = [k for k, v in record.items() if isinstance(v, list) and v and isinstance(v[0], (int, float))]
        if numeric:
            record[rng.choice(numeric)][0] = float("nan")
        else:
            record[field] = float("nan")
    elif kind == "duplicate":
        other = rng.choice(records)
        if other is record:
            text = json.dumps(records).replace('"token":', '"token": "x", "token":', 1)  # a key twice
        else:
            record["token"] = other["token"]
    else:
        refs = [k for k, spec in SCHEMA[table].items() if spec.startswith(("ref:", "ref?:", "refs:"))]
        if refs:
            name = rng.choice(refs)
            record[name] = ["f" * 32] if SCHEMA[table][name].startswith("refs") else "f" * 32
        else:
            record["token"] = "f" * 31  # nothing refers to it any more... unless something does: then dangling
    path.write_text(text if text is not None else json.dumps(records))
    code, err = run()
    return _outcome(code, err, f"{table}.json" if code else "", out, index, expected)


# ------------------------------------------------------------------------------ DriveLM files
def _corrupt_drivelm_file(seed, world, tmp_path, capsys) -> str:
    user, out, run, index = _real_prepare(world, tmp_path, capsys)
    assert run()[0] == 0
    expected = index()
    shutil.rmtree(out)
    path = user / "drivelm" / "drivelm_nus.json"
    data = json.loads(path.read_text())
    rng = random.Random(seed)
    kind = KINDS[seed % len(KINDS)]
    scene = rng.choice(sorted(data))
    frame = rng.choice(sorted(data[scene]["key_frames"]))
    content = data[scene]["key_frames"][frame]
    category = rng.choice([c for c, items in content["QA"].items() if items])
    qa = rng.choice(content["QA"][category])
    text = None
    if kind == "drop":
        target = rng.choice(
            [(qa, "Q"), (qa, "A"), (content, "image_paths"), (content, "QA"), (data[scene], "key_frames")]
            + [(info, "Visual_description") for info in content.get("key_object_infos", {}).values()]
        )
        target[0].pop(target[1])
    elif kind == "wrong_type":
        target = rng.choice([(qa, "Q"), (qa, "A"), (content["QA"], category), (content, "key_object_infos")])
        target[0][target[1]] = _wrong_type(target[0][target[1]])
    elif kind == "nan":
        infos = list(content.get("key_object_infos", {}).values())
        if infos:
            rng.choice(infos)["2d_bbox"] = [float("nan"), 0.0, 1.0, 1.0]
        else:
            qa["Q"] += " <c1,CAM_FRONT,nan,1.0>"
    elif kind == "duplicate":
        text = json.dumps(data).replace('{"key_frames"', '{"key_frames": {}, "key_frames"', 1)
    else:
        target = rng.choice(["scene", "frame", "image"])
        if target == "scene":
            data["f" * 32] = data.pop(scene)
        elif target == "frame":
            data[scene]["key_frames"]["e" * 32] = data[scene]["key_frames"].pop(frame)
        else:
            content["image_paths"]["CAM_BACK"] = "../nuscenes/samples/CAM_BACK/none.jpg"
    path.write_text(text if text is not None else json.dumps(data))
    code, err = run()
    return _outcome(code, err, "drivelm_nus.json", out, index, expected)


# ---------------------------------------------------------------------- detections and tracks
def _corrupt_results_file(seed, tracking, micro_params, micro_nusc, tmp_path) -> str:
    import numpy as np

    from tracklmm.errors import InputError
    from tracklmm.tracking.detections import load_results

    source = Path(micro_params.tracking.out_dir) / ("tracks.json" if tracking else "detections.json")
    data = json.loads(source.read_text())
    samples = sorted(data["results"])
    known = {s["token"] for s in micro_nusc.sample}
    valid = load_results(source, samples, tracking=tracking, known=known)
    rng = random.Random(seed)
    kind = KINDS[seed % len(KINDS)]
    token = rng.choice([t for t in samples if data["results"][t]])
    box = rng.choice(data["results"][token])
    field = rng.choice(sorted(box))
    text = None
    if kind == "drop":
        box.pop(field)
    elif kind == "wrong_type":
        box[field] = _wrong_type(box[field])
    elif kind == "nan":
        numeric = [k for k, v in box.items() if isinstance(v, list)]
        box[rng.choice(numeric)][0] = float("nan")
    elif kind == "duplicate":
        if tracking:
            data["results"][token].append(copy.deepcopy(box))  # one tracking id twice in a sample
        else:
            text = json.dumps(data).replace('"results": {', f'"results": {{"{token}": [], ', 1)  # a key twice
    else:
        box["sample_token"] = rng.choice([t for t in samples if t != token])
    path = tmp_path / source.name
    path.write_text(text if text is not None else json.dumps(data))
    try:
        loaded = load_results(path, samples, tracking=tracking, known=known)
    except InputError as err:
        assert err.file == str(path) and err.field, err
        return "error"
    same = all(
        np.array_equal(getattr(loaded[t], f), getattr(valid[t], f))
        for t in samples
        for f in ("translation", "size", "yaw", "velocity", "score")
    )
    assert same, f"accepted, but the boxes changed ({kind} {field})"
    return "same"


# ------------------------------------------------------------------ predictions and questions
def _corrupt_predictions(seed, tmp_path, capsys) -> str:
    from test_bad_input import _questions

    from tracklmm.evaluation.__main__ import main

    questions, predictions, out = tmp_path / "q.json", tmp_path / "p.json", tmp_path / "m.json"
    questions.write_text(json.dumps(_questions()))
    entries = [
        {"id": "scene_f_0", "question": "q0", "answer": "A"},
        {"id": "scene_f_1", "question": "q1", "answer": "A car."},
    ]
    predictions.write_text(json.dumps(entries))
    args = ["--predictions", str(predictions), "--questions", str(questions), "--out", str(out)]
    assert main(args) == 0
    expected = json.loads(out.read_text())
    out.unlink()
    capsys.readouterr()
    rng = random.Random(seed)
    kind = KINDS[seed % len(KINDS)]
    entry = rng.choice(entries)
    field = rng.choice(sorted(entry))
    text = None
    if kind == "drop":
        entry.pop(field)
    elif kind == "wrong_type":
        entry[field] = _wrong_type(entry[field])
    elif kind == "nan":
        entry[field] = float("nan")
    elif kind == "duplicate":
        entries.append(dict(entry))
    else:
        entry["id"] = "scene_g_9"
    predictions.write_text(text if text is not None else json.dumps(entries))
    code = main(args)
    return _outcome(code, capsys.readouterr().err, "p.json", out, lambda: json.loads(out.read_text()), expected)


def _seeds(corrupt, tmp_path: Path) -> list[str]:
    """``corrupt(seed, folder)`` for every seed, each in a folder of its own: each ends in one clean
    error or no change, and most end in an error (the checks are not vacuous: the rest change
    nothing a stage reads)."""
    outcomes = []
    for seed in range(CASES):
        (tmp_path / f"seed{seed}").mkdir()
        outcomes.append(corrupt(seed, tmp_path / f"seed{seed}"))
    assert outcomes.count("error") >= len(outcomes) // 2, outcomes
    return outcomes


def test_corrupted_params(tmp_path, capsys):
    _seeds(lambda seed, where: _corrupt_params(seed, where, capsys), tmp_path)


def test_corrupted_nuscenes_tables(world, tmp_path, capsys):
    _seeds(lambda seed, where: _corrupt_nuscenes_tables(seed, world, where, capsys), tmp_path)


def test_corrupted_drivelm_file(world, tmp_path, capsys):
    _seeds(lambda seed, where: _corrupt_drivelm_file(seed, world, where, capsys), tmp_path)


@pytest.mark.parametrize("tracking", [False, True], ids=["detections", "tracks"])
def test_corrupted_results_file(tracking, micro_params, micro_pipeline, micro_nusc, tmp_path):
    _seeds(lambda seed, where: _corrupt_results_file(seed, tracking, micro_params, micro_nusc, where), tmp_path)


def test_corrupted_predictions(tmp_path, capsys):
    _seeds(lambda seed, where: _corrupt_predictions(seed, where, capsys), tmp_path)
