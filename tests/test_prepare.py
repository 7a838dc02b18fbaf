"""The prepare stage: determinism, real-mode validation of user data, atomic outputs, DVC."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import REPO, deep_update, default_params_dict, write_params

from tracklmm import pipeline
from tracklmm.config import parse_params
from tracklmm.errors import InputError
from tracklmm.outputs import MARKER

SMALL = {
    "scenes": {"train": 1, "val": 1, "test": 1, "base": 0},
    "samples_per_scene": 6,
    "image_width": 320,
    "image_height": 180,
    "objects_per_scene": {"min": 4, "max": 6},
}


def _tree_digest(root: Path) -> str:
    """The world's bytes (the ownership marker, which records when it was written, left out)."""
    digest = hashlib.sha256()
    for path in sorted(p for p in root.rglob("*") if p.is_file() and p.name != MARKER):
        digest.update(str(path.relative_to(root)).encode())
        digest.update(path.read_bytes())
    return digest.hexdigest()


def _synthetic(out: Path, seed: int = 0, **world) -> dict:
    params = parse_params(
        deep_update(
            default_params_dict(),
            {"seed": seed, "prepare": {"out_dir": str(out), "synthetic": deep_update(SMALL, world)}},
        )
    )
    return pipeline.call("prepare", params, progress=False)


def _synthetic_in_subprocess(out: Path, seed: int, hash_seed: str) -> None:
    """A fresh interpreter per world, with its own PYTHONHASHSEED: set iteration order must not leak in."""
    params = write_params(
        out.parent / f"{out.name}.yaml",
        {
            "seed": seed,
            "annotation": {"splits": ["train"]},  # the SMALL world has no base scenes
            "prepare": {
                "out_dir": str(out),
                "synthetic": deep_update(default_params_dict()["prepare"]["synthetic"], SMALL),
            },
        },
    )
    env = {**os.environ, "PYTHONHASHSEED": hash_seed}
    subprocess.run(
        [sys.executable, str(REPO / "stages" / "prepare.py"), "--params", str(params)],
        env=env,
        check=True,
        capture_output=True,
        timeout=300,
    )


@pytest.mark.slow
def test_same_seed_same_bytes_other_seed_other_world(tmp_path):
    _synthetic_in_subprocess(tmp_path / "a", 3, "1")
    _synthetic_in_subprocess(tmp_path / "b", 3, "2")
    _synthetic_in_subprocess(tmp_path / "c", 4, "1")
    assert _tree_digest(tmp_path / "a") == _tree_digest(tmp_path / "b")
    assert _tree_digest(tmp_path / "a") != _tree_digest(tmp_path / "c")
    assert len(list((tmp_path / "a").rglob("*.jpg"))) == 3 * 6 * 6


def test_no_images_writes_metadata_only(tmp_path):
    params = parse_params(
        deep_update(default_params_dict(), {"prepare": {"out_dir": str(tmp_path / "p"), "synthetic": SMALL}})
    )
    index = pipeline.call("prepare", params, no_images=True, progress=False)
    assert not list((tmp_path / "p").rglob("*.jpg")) and index["counts"]["samples"] == 18


def _real_params(world: Path, index: dict, out: Path, **changes) -> object:
    real = {
        "version": index["version"],
        "dataroot": str(world / index["dataroot"]),
        "drivelm_train": str(world / index["drivelm"]["train"]),
        "val_scenes": ["synth-0003"],
    }
    return parse_params(
        deep_update(
            default_params_dict(),
            {"prepare": {"source": "nuscenes", "out_dir": str(out), "nuscenes": deep_update(real, changes)}},
        )
    )


@pytest.fixture()
def real_copy(micro_world, tmp_path):
    """A copy of the micro world posing as a user's nuScenes + DriveLM data, to break at will."""
    copy = tmp_path / "user_data"
    shutil.copytree(micro_world, copy)
    return copy, json.loads((copy / "index.json").read_text())


def test_real_mode_writes_the_same_index_shape(real_copy, micro_index, tmp_path):
    world, index = real_copy
    out = tmp_path / "prepared"
    written = pipeline.call("prepare", _real_params(world, index, out))
    on_disk = json.loads((out / "index.json").read_text())
    assert on_disk == written and set(on_disk) == set(micro_index)
    assert on_disk["source"] == "nuscenes" and not on_disk["synthetic"]
    assert on_disk["splits"]["val"]["scenes"] == ["synth-0003"]
    assert (
        "synth-0003" not in on_disk["splits"]["train"]["scenes"] and len(on_disk["splits"]["train"]["scenes"]) == 6
    )  # 7 DriveLM scenes (base included) - 1
    assert on_disk["splits"]["test"]["scenes"] == []
    assert Path(on_disk["dataroot"]).is_absolute()
    assert sorted(p.name for p in out.iterdir()) == [MARKER, "index.json"]  # the index and the stage's mark


def _break_table(world: Path, table: str, edit) -> Path:
    path = world / "nuscenes" / "v1.0-synthetic" / f"{table}.json"
    records = json.loads(path.read_text())
    edit(records)
    path.write_text(json.dumps(records))
    return path


@pytest.mark.parametrize(
    "breakage, expect_file, expect_field",
    [
        ("missing_table", "sample_annotation.json", None),
        ("record_without_field", "ego_pose.json", "translation"),
        ("truncated_table", "scene.json", None),
        ("missing_image", "drivelm_nus.json", "image_paths.CAM_BACK"),
        ("drivelm_wrong_nesting", "drivelm_nus.json", "key_frames"),
        ("ctag_unknown_camera", "drivelm_nus.json", "QA.perception"),
        ("ctag_outside_image", "drivelm_nus.json", "QA.perception"),
        ("image_path_escapes", "drivelm_nus.json", "image_paths.CAM_FRONT"),
        ("unknown_held_out_scene", None, "prepare.nuscenes.val_scenes"),
    ],
)
def test_real_mode_bad_input_names_file_and_field(real_copy, tmp_path, breakage, expect_file, expect_field):
    world, index = real_copy
    drivelm_path = world / index["drivelm"]["train"]
    changes = {}
    drivelm = json.loads(drivelm_path.read_text())
    scene = next(iter(drivelm))
    frame = next(iter(drivelm[scene]["key_frames"]))
    content = drivelm[scene]["key_frames"][frame]
    if breakage == "missing_table":
        (world / "nuscenes" / "v1.0-synthetic" / "sample_annotation.json").unlink()
    elif breakage == "record_without_field":
        _break_table(world, "ego_pose", lambda records: records[3].pop("translation"))
    elif breakage == "truncated_table":
        path = world / "nuscenes" / "v1.0-synthetic" / "scene.json"
        path.write_text(path.read_text()[:50])
    elif breakage == "missing_image":
        (drivelm_path.parent / content["image_paths"]["CAM_BACK"]).unlink()
    elif breakage == "drivelm_wrong_nesting":
        drivelm[scene] = {"frames": drivelm[scene]["key_frames"]}
    elif breakage == "ctag_unknown_camera":
        content["QA"]["perception"][0]["Q"] += " <c9,CAM_TOP,10.0,10.0>"
    elif breakage == "ctag_outside_image":
        content["QA"]["perception"][0]["Q"] += " <c9,CAM_FRONT,1700.0,10.0>"
    elif breakage == "image_path_escapes":
        content["image_paths"]["CAM_FRONT"] = "../../../../etc/passwd"
    elif breakage == "unknown_held_out_scene":
        changes = {"val_scenes": ["scene-9999"]}
    drivelm_path.write_text(json.dumps(drivelm))
    out = tmp_path / "prepared"
    with pytest.raises(InputError) as err:
        pipeline.call("prepare", _real_params(world, index, out, **changes))
    if expect_file:
        assert err.value.file and err.value.file.endswith(expect_file), err.value.render()
    if expect_field:
        assert err.value.field and expect_field in err.value.field, err.value.render()
    assert not out.exists()


def test_failed_synthetic_run_leaves_previous_output_untouched(tmp_path, monkeypatch):
    out = tmp_path / "prepared"
    _synthetic(out)
    before = _tree_digest(out)

    def explode(*args, **kwargs):
        raise InputError("simulated failure")

    monkeypatch.setattr("tracklmm.prepare.build_index", explode)
    with pytest.raises(InputError):
        _synthetic(out, seed=9)
    assert _tree_digest(out) == before
    assert [p.name for p in tmp_path.iterdir()] == ["prepared"]  # no temporary left behind
