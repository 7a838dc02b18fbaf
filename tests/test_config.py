"""Typed params: the presets validate, bad params fail with the key named and nothing written."""

from __future__ import annotations

import subprocess
import sys

import pytest
import yaml
from conftest import REPO, deep_update, default_params_dict, write_params

from tracklmm.config import load_params, parse_params, read_yaml
from tracklmm.errors import InputError
from tracklmm.layout import user_files
from tracklmm.presets import applied, main, preset_values
from tracklmm.rehearsal.standins import SUBMISSION

REAL = REPO / "params" / "real-nuscenes.yaml"


def test_presets_validate():
    from tracklmm.config import check_consistency

    default = load_params(REPO / "params.yaml")
    assert default.prepare.source == "synthetic"
    real = applied(REAL, REPO / "params.yaml")
    with pytest.raises(InputError, match="evaluation.submission.team: empty: the challenge requires it"):
        check_consistency(parse_params(real))  # a submission names its team before any work
    real = parse_params(deep_update(real, {"evaluation": {"submission": SUBMISSION}}))
    check_consistency(real)
    assert real.prepare.source == "nuscenes" and real.prepare.nuscenes.version == "v1.0-trainval"
    assert real.training.model_overrides == {}  # a map in a preset replaces the default's whole


def _leaves(node: dict, prefix: str = "") -> dict:
    flat = {}
    for key, value in node.items():
        if isinstance(value, dict) and value:
            flat |= _leaves(value, f"{prefix}{key}.")
        else:
            flat[f"{prefix}{key}"] = value
    return flat


def _at(node: dict, dotted: str):
    for key in dotted.split("."):
        node = node[key]
    return node


def test_the_applied_preset_differs_from_the_default_only_where_it_says(tmp_path, capsys):
    """The documented command on a copy of params.yaml: the result validates; what changed is what
    the preset names, and every value it names changed (it holds only differences), and
    inputs.files, made from the paths; params.yaml's comments stay; a second run changes nothing."""
    target = tmp_path / "params.yaml"
    target.write_text((REPO / "params.yaml").read_text())
    assert main([str(REAL), "--params", str(target)]) == 0
    named = preset_values(read_yaml(REAL), source=str(REAL))
    assert f"{len(named) + 1} values set from" in capsys.readouterr().out
    named["inputs.files"] = user_files(parse_params(yaml.safe_load(target.read_text())))
    default, result = yaml.safe_load((REPO / "params.yaml").read_text()), yaml.safe_load(target.read_text())
    before, after = _leaves(default), _leaves(result)
    changed = {key for key in before.keys() | after.keys() if before.get(key) != after.get(key)}
    assert all(any(key == n or key.startswith(f"{n}.") for n in named) for key in changed), changed
    for key, value in named.items():
        assert _at(result, key) == value and _at(default, key) != value, key
    parse_params(yaml.safe_load(target.read_text()))
    text = target.read_text()
    assert "# This file is the embedded default" in text and "# tag on every training run" in text
    assert main([str(REAL), "--params", str(target)]) == 0 and "0 values set" in capsys.readouterr().out


@pytest.mark.parametrize(
    "preset, field",
    [
        ({"training": {"base": {"lr": 0.1}}}, "training.base.lr"),  # not a key
        ({"training": {"variants": ["image", "tracks2"]}}, "training.variants"),  # not a variant
        ({"training": ["image"]}, "training"),  # a section given as a list
    ],
)
def test_a_bad_preset_is_one_line_and_leaves_the_params(preset, field, tmp_path, capsys):
    target = tmp_path / "params.yaml"
    target.write_text((REPO / "params.yaml").read_text())
    bad = tmp_path / "preset.yaml"
    bad.write_text(yaml.safe_dump(preset))
    assert main([str(bad), "--params", str(target)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and field in err[0] and err[0].startswith("presets: error: "), err
    assert target.read_text() == (REPO / "params.yaml").read_text()


@pytest.mark.parametrize(
    "changes, key, words",
    [
        ({"prepare": {"synthetic": {"sceens": 3}}}, "prepare.synthetic.sceens", "unknown key"),
        ({"prepare": {"synthetic": {"samples_per_scene": "twenty"}}}, "prepare.synthetic.samples_per_scene", "integer"),
        ({"prepare": {"synthetic": {"samples_per_scene": 3}}}, "prepare.synthetic.samples_per_scene", "greater than"),
        ({"prepare": {"source": "kitti"}}, "prepare.source", "'synthetic' or 'nuscenes'"),
        (
            {"prepare": {"synthetic": {"objects_per_scene": {"min": 9, "max": 2}}}},
            "prepare.synthetic.objects_per_scene",
            "max (2) must be >= min (9)",
        ),
        ({"seed": 1.5}, "seed", "integer"),
    ],
)
def test_bad_params_name_the_key(changes, key, words):
    with pytest.raises(InputError) as err:
        parse_params(deep_update(default_params_dict(), changes), source="p.yaml")
    assert err.value.file == "p.yaml" and err.value.field == key
    assert words in err.value.message


def test_missing_key_is_named():
    raw = default_params_dict()
    del raw["prepare"]["synthetic"]["image_width"]
    with pytest.raises(InputError) as err:
        parse_params(raw)
    assert err.value.field == "prepare.synthetic.image_width" and "required" in err.value.message.lower()


def _run_stage(params_path):
    return subprocess.run(
        [sys.executable, str(REPO / "stages" / "prepare.py"), "--params", str(params_path)],
        capture_output=True,
        text=True,
        cwd=params_path.parent,
        timeout=300,
    )


def test_stage_bad_params_one_line_nonzero_nothing_written(tmp_path):
    out = tmp_path / "prepared"
    params = write_params(tmp_path / "bad.yaml", {"prepare": {"out_dir": str(out), "synthetic": {"colour": "red"}}})
    result = _run_stage(params)
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "prepare.synthetic.colour" in lines[0] and "bad.yaml" in lines[0]
    assert "Traceback" not in result.stderr
    assert not out.exists() and list(tmp_path.iterdir()) == [params]


def test_stage_missing_dataroot(tmp_path):
    out = tmp_path / "prepared"
    params = write_params(
        tmp_path / "real.yaml",
        {
            "annotation": {"splits": ["train"]},
            "evaluation": {"submission": SUBMISSION},
            "prepare": {
                "source": "nuscenes",
                "out_dir": str(out),
                "nuscenes": {"dataroot": str(tmp_path / "nowhere"), "drivelm_test": str(tmp_path / "test.json")},
            },
        },
    )
    result = _run_stage(params)
    assert result.returncode == 2
    assert "prepare.nuscenes.dataroot" in result.stderr and "nowhere" in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1
    assert not out.exists()


def test_stage_params_file_not_yaml(tmp_path):
    params = tmp_path / "broken.yaml"
    params.write_text("prepare: [unclosed\n")
    result = _run_stage(params)
    assert result.returncode == 2 and "broken.yaml" in result.stderr and "not valid YAML" in result.stderr


@pytest.mark.parametrize("preset", [None, REAL], ids=["default", "real-nuscenes"])
def test_every_path_is_written_once(preset):
    """A path is one key: a stage's output, a cache or the user's file (layout.py's tables); what a
    stage reads of an earlier stage's output is derived from the producer's key (layout.Upstream),
    never a second key that could disagree with it."""
    from tracklmm.layout import all_outputs, caches, inputs

    raw = applied(preset, REPO / "params.yaml") if preset else yaml.safe_load((REPO / "params.yaml").read_text())
    params = parse_params(raw)
    owned = {output.key.split(" ")[0] for _, output in all_outputs(params)}
    owned |= {key for key, _ in caches(params)}
    real = parse_params(applied(REAL, REPO / "params.yaml"))  # every user file a key can name, nuScenes' included
    owned |= {read.key for read in inputs(real)}
    paths = {key: value for key, value in _leaves(raw).items() if isinstance(value, str) and "/" in value}
    paths.pop("evaluation.judge_url")  # a URL, not a path
    # inputs.files repeats the user's paths for DVC (dvc.yaml's foreach reads only a list of its own);
    # it is derived from them, and every stage dvc repro runs checks that it still is
    assert raw["inputs"]["files"] == user_files(params)
    paths = {key: value for key, value in paths.items() if not key.startswith("inputs.files.")}
    assert set(paths) <= owned, sorted(set(paths) - owned)
    assert len(set(paths.values())) == len(paths), paths
