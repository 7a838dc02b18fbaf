"""Typed params: the presets validate, bad params fail with the key named and nothing written."""

from __future__ import annotations

import subprocess
import sys

import pytest
import yaml
from conftest import REPO, deep_update, default_params_dict, write_params

from tracklmm.config import load_params, parse_params
from tracklmm.errors import InputError
from tracklmm.rehearsal.standins import SUBMISSION


def test_presets_validate():
    default = load_params(REPO / "params.yaml")
    assert default.prepare.source == "synthetic"
    with pytest.raises(InputError, match="evaluation.submission.team: empty: the challenge requires it"):
        load_params(REPO / "params" / "real-nuscenes.yaml")  # a submission names its team before any work
    from tracklmm.config import check_consistency

    raw = deep_update(
        yaml.safe_load((REPO / "params" / "real-nuscenes.yaml").read_text()), {"evaluation": {"submission": SUBMISSION}}
    )
    real = parse_params(raw)
    check_consistency(real)
    assert real.prepare.source == "nuscenes" and real.prepare.nuscenes.version == "v1.0-trainval"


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
