"""The bad-input table (issue 10): one row per broken input, through the stage entry points.

Every row breaks one thing in a fresh copy of the user's files, runs the entry point in-process
(the same `stage_main` / `main` the command line runs) and asserts: exit code 2, exactly one
line on stderr that names the file and the field, no traceback, and no output left behind.
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import pytest
import yaml
from conftest import check_params, deep_update, default_params_dict, png_header

from tracklmm import pipeline
from tracklmm.cli import stage_main

SMALL_USER_WORLD = {
    "scenes": {"train": 2, "val": 1, "test": 1, "base": 0},
    "samples_per_scene": 6,
    "image_width": 320,
    "image_height": 180,
    "objects_per_scene": {"min": 4, "max": 6},
}
TABLES = Path("nuscenes") / "v1.0-synthetic"


@pytest.fixture(scope="module")
def user_world(tmp_path_factory):
    """A small synthetic world written in the nuScenes + DriveLM formats: the user's data to break."""
    from tracklmm.config import parse_params

    root = tmp_path_factory.mktemp("user_world")
    params = parse_params(
        deep_update(default_params_dict(), {"prepare": {"out_dir": str(root / "w"), "synthetic": SMALL_USER_WORLD}})
    )
    pipeline.call("prepare", params, progress=False)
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
    real = {
        "version": "v1.0-synthetic",
        "dataroot": str(root / "nuscenes"),
        "drivelm_train": str(root / "drivelm" / "drivelm_nus.json"),
        "val_scenes": ["synth-0001"],
    }
    return Case(
        root,
        tmp,
        {
            "prepare": {"source": "nuscenes", "out_dir": str(out), "nuscenes": real},
            "evaluation": {"split": "val"},
            "annotation": {"splits": ["train"]},
        },
        out,
    )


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
    c.edit_json(
        c.drivelm,
        lambda d: c.first_frame(d)["QA"]["perception"][0].__setitem__(
            "Q", c.first_frame(d)["QA"]["perception"][0]["Q"] + text
        ),
    )


def _write_small_jpeg(path: Path, size=(100, 100)) -> None:
    from PIL import Image

    path.unlink()
    Image.new("RGB", size).save(path, format="JPEG")


def _with_test_file(edit):
    """The user's last scene moved from the train file into a test-format file (tags, MCQs), then
    ``edit`` applied to that file's first QA."""

    def breakage(c):
        from tracklmm.data.drivelm_format import extract_test_format

        data = json.loads(c.drivelm.read_text())
        scene = list(data)[-1]
        test = extract_test_format({scene: data.pop(scene)}, mode="fixed", seed=0)
        c.drivelm.write_text(json.dumps(data))
        first = next(iter(test[scene]["key_frames"].values()))["QA"]
        edit(next(qa for items in first.values() for qa in items))
        path = c.drivelm.parent / "test.json"
        path.write_text(json.dumps(test))
        c.params["prepare"]["nuscenes"]["drivelm_test"] = str(path)

    return breakage


PREPARE_ROWS = {
    "test_file_without_tags": (_with_test_file(lambda qa: qa.pop("tag")), "test.json", ".tag"),
    "test_file_part_answered": (_with_test_file(lambda qa: qa.__setitem__("A", "")), "test.json", ".A"),
    "image_decompression_bomb": (lambda c: _image(c).write_bytes(png_header(30000, 30000)), "decompression-bomb", None),
    "table_truncated": (lambda c: c.table("scene").write_text(c.table("scene").read_text()[:60]), "scene.json", None),
    "table_not_json": (lambda c: c.table("sample").write_bytes(b"\x00\x01 not json"), "sample.json", None),
    "table_missing": (lambda c: c.table("sample_annotation").unlink(), "sample_annotation.json", None),
    "record_missing_field": (
        lambda c: c.edit_json(c.table("ego_pose"), lambda r: r[3].pop("translation")),
        "ego_pose.json",
        "translation",
    ),
    "broken_next_chain": (
        lambda c: c.edit_json(c.table("sample"), lambda r: r[2].__setitem__("next", "f" * 32)),
        "sample.json",
        "next",
    ),
    "broken_prev_chain": (
        lambda c: c.edit_json(c.table("sample"), lambda r: r[4].__setitem__("prev", "e" * 32)),
        "sample.json",
        "prev",
    ),
    "sample_without_lidar": (_lidar_sample_data, "sample_data.json", "LIDAR_TOP"),
    "missing_image": (lambda c: _image(c, "CAM_BACK").unlink(), "drivelm_nus.json", "image_paths.CAM_BACK"),
    "image_not_an_image": (lambda c: _image(c).write_text("<html>not a jpeg</html>"), "CAM_FRONT", "image"),
    "image_wrong_size": (lambda c: _write_small_jpeg(_image(c)), "CAM_FRONT", "size"),
    "drivelm_not_json": (lambda c: c.drivelm.write_text('{"scene": '), "drivelm_nus.json", None),
    "drivelm_wrong_nesting": (
        lambda c: c.edit_json(c.drivelm, lambda d: d.update({k: {"frames": v["key_frames"]} for k, v in d.items()})),
        "drivelm_nus.json",
        "key_frames",
    ),
    "ctag_unknown_camera": (
        lambda c: _add_to_question(c, " <c9,CAM_TOP,10.0,10.0>"),
        "drivelm_nus.json",
        "QA.perception",
    ),
    "ctag_outside_image": (
        lambda c: _add_to_question(c, " <c9,CAM_FRONT,1700.0,10.0>"),
        "drivelm_nus.json",
        "QA.perception",
    ),
    "image_path_escapes_root": (
        lambda c: _set_image_path(c, "../../../../etc/passwd"),
        "drivelm_nus.json",
        "image_paths.CAM_FRONT",
    ),
    "image_path_absolute": (lambda c: _set_image_path(c, "/etc/passwd"), "drivelm_nus.json", "image_paths.CAM_FRONT"),
    "image_symlink_out_of_root": (
        lambda c: (_image(c).unlink(), _image(c).symlink_to("/etc/hostname")),
        "drivelm_nus.json",
        "image_paths.CAM_FRONT",
    ),
    "held_out_scene_unknown": (
        lambda c: c.params["prepare"]["nuscenes"].__setitem__("val_scenes", ["scene-9999"]),
        None,
        "prepare.nuscenes.val_scenes",
    ),
    "drivelm_empty": (lambda c: c.drivelm.write_text("{}"), "drivelm_nus.json", None),
    "params_unknown_key": (lambda c: c.params["prepare"].__setitem__("colour", "red"), "params.yaml", "prepare.colour"),
    "params_wrong_type": (lambda c: c.params.__setitem__("seed", "zero"), "params.yaml", "seed"),
}


def _edit_record(table: str, index: int, field: str, value):
    return lambda c: c.edit_json(c.table(table), lambda records: records[index].__setitem__(field, value))


def _raw_replace(path_of, old: str, new: str):
    """Edit a file's text (NaN literals, duplicate keys: what json.dumps would never write)."""

    def edit(c):
        path = path_of(c)
        text = path.read_text()
        assert old in text
        path.write_text(text.replace(old, new, 1))

    return edit


def _duplicate_token(c):
    c.edit_json(c.table("sample_annotation"), lambda r: r[5].__setitem__("token", r[4]["token"]))


def _swap_sample_times(c):
    def swap(records):
        records[1]["timestamp"], records[2]["timestamp"] = records[2]["timestamp"], records[1]["timestamp"]

    c.edit_json(c.table("sample"), swap)


def _log_in_no_map(c):
    c.edit_json(c.table("map"), lambda maps: [m.__setitem__("log_tokens", []) for m in maps])


def _scene_first_sample_of_another(c):
    c.edit_json(
        c.table("scene"), lambda scenes: scenes[0].__setitem__("first_sample_token", scenes[1]["first_sample_token"])
    )


def _camera_without_intrinsic(c):
    sensors = {s["token"]: s["modality"] for s in json.loads(c.table("sensor").read_text())}
    c.edit_json(
        c.table("calibrated_sensor"),
        lambda records: next(r for r in records if sensors[r["sensor_token"]] == "camera").__setitem__(
            "camera_intrinsic", []
        ),
    )


def _negate_focal_lengths(c):
    sensors = {s["token"]: s["modality"] for s in json.loads(c.table("sensor").read_text())}

    def negate(records):
        camera = next(r for r in records if sensors[r["sensor_token"]] == "camera")
        camera["camera_intrinsic"][0][0] *= -1
        camera["camera_intrinsic"][1][1] *= -1

    c.edit_json(c.table("calibrated_sensor"), negate)


def _teleport_ego(c):
    """One key frame's ego pose moved 1e9 m (its neighbours stay): a corrupt record, not a drive."""
    frame = next(r for r in json.loads(c.table("sample_data").read_text()) if r["is_key_frame"] and r["prev"])

    def move(poses):
        next(p for p in poses if p["token"] == frame["ego_pose_token"])["translation"][0] = 1e9

    c.edit_json(c.table("ego_pose"), move)


NUSCENES_ROWS = {  # rule 2: every token unique, references resolve, numbers finite, quaternions unit, chains in time
    "duplicate_token": (_duplicate_token, "sample_annotation.json", ".token"),
    "dangling_instance": (
        _edit_record("sample_annotation", 3, "instance_token", "0" * 32),
        "sample_annotation.json",
        ".instance_token",
    ),
    "dangling_attribute": (
        _edit_record("sample_annotation", 3, "attribute_tokens", ["1" * 32]),
        "sample_annotation.json",
        ".attribute_tokens",
    ),
    "dangling_ego_pose": (
        _edit_record("sample_data", 7, "ego_pose_token", "2" * 32),
        "sample_data.json",
        ".ego_pose_token",
    ),
    "dangling_log": (_edit_record("scene", 0, "log_token", "3" * 32), "scene.json", ".log_token"),
    "zero_quaternion": (_edit_record("ego_pose", 2, "rotation", [0, 0, 0, 0]), "ego_pose.json", ".rotation"),
    "non_unit_quaternion": (
        _edit_record("calibrated_sensor", 1, "rotation", [2.0, 0, 0, 0]),
        "calibrated_sensor.json",
        ".rotation",
    ),
    "quaternion_of_three": (
        _edit_record("sample_annotation", 2, "rotation", [1.0, 0, 0]),
        "sample_annotation.json",
        ".rotation",
    ),
    "nan_translation": (
        _raw_replace(lambda c: c.table("ego_pose"), '"translation": [', '"translation": [NaN, '),
        "ego_pose.json",
        ".translation",
    ),
    "infinite_size": (
        _edit_record("sample_annotation", 1, "size", [1e400, 1.0, 1.0]),
        "sample_annotation.json",
        ".size",
    ),
    "zero_size": (_edit_record("sample_annotation", 1, "size", [0.0, 1.0, 1.0]), "sample_annotation.json", ".size"),
    "string_timestamp": (_edit_record("sample", 0, "timestamp", "1533151603547590"), "sample.json", ".timestamp"),
    "bool_width": (_edit_record("sample_data", 0, "width", True), "sample_data.json", ".width"),
    "negative_lidar_points": (
        _edit_record("sample_annotation", 0, "num_lidar_pts", -1),
        "sample_annotation.json",
        ".num_lidar_pts",
    ),
    "timestamps_not_increasing": (_swap_sample_times, "sample.json", "timestamps must increase"),
    "filename_escapes_dataroot": (
        _edit_record("sample_data", 0, "filename", "../../../etc/passwd"),
        "sample_data.json",
        ".filename",
    ),
    "filename_with_nul": (
        _edit_record("sample_data", 0, "filename", "samples/a\u0000b.jpg"),
        "sample_data.json",
        ".filename",
    ),
    "unknown_modality": (_edit_record("sensor", 0, "modality", "sonar"), "sensor.json", ".modality"),
    "camera_without_intrinsic": (_camera_without_intrinsic, "calibrated_sensor.json", ".camera_intrinsic"),
    "camera_negated_focal_lengths": (_negate_focal_lengths, "calibrated_sensor.json", ".camera_intrinsic"),
    "ego_pose_moved_1e9_m": (_teleport_ego, "ego_pose.json", ".translation"),
    "log_in_no_map": (_log_in_no_map, "log.json", ".token"),
    "first_sample_of_another_scene": (_scene_first_sample_of_another, "scene.json", ".first_sample_token"),
    "table_not_a_list": (lambda c: c.table("visibility").write_text('{"token": "1"}'), "visibility.json", None),
    "map_file_missing": (lambda c: next((c.root / "nuscenes" / "maps").iterdir()).unlink(), "map.json", ".filename"),
    "duplicate_key_in_record": (
        _raw_replace(lambda c: c.table("log"), '"vehicle":', '"vehicle": "x", "vehicle":'),
        "log.json",
        "vehicle",
    ),
}


def _first_info(c, edit):
    def change(data):
        frame = c.first_frame(data)
        edit(next(iter(frame["key_object_infos"].values())))

    c.edit_json(c.drivelm, change)


def _empty_all_qas(c):
    c.edit_json(
        c.drivelm,
        lambda d: [
            frame["QA"].__setitem__(k, [])
            for s in d.values()
            for frame in s["key_frames"].values()
            for k in list(frame["QA"])
        ],
    )


def _duplicate_scene_key(c):
    text = c.drivelm.read_text()
    first = next(iter(json.loads(text)))
    c.drivelm.write_text(text.replace("{", f'{{"{first}": {{"key_frames": {{}}}}, ', 1))


DRIVELM_ROWS = {  # rule 3: c-tags parse exactly, keys unique, key-object infos typed, QAs present, paths clean
    "ctag_three_parts": (lambda c: _add_to_question(c, " <c3,CAM_FRONT,400.0>"), "drivelm_nus.json", "QA.perception"),
    "ctag_letters_for_numbers": (
        lambda c: _add_to_question(c, " <c3,CAM_FRONT,abc,10.0>"),
        "drivelm_nus.json",
        "QA.perception",
    ),
    "ctag_exponent": (lambda c: _add_to_question(c, " <c3,CAM_FRONT,1e3,10.0>"), "drivelm_nus.json", "QA.perception"),
    "duplicate_scene_key": (_duplicate_scene_key, "drivelm_nus.json", None),
    "info_without_description": (
        lambda c: _first_info(c, lambda info: info.pop("Visual_description")),
        "drivelm_nus.json",
        "Visual_description",
    ),
    "info_bbox_of_three": (
        lambda c: _first_info(c, lambda info: info.__setitem__("2d_bbox", [1, 2, 3])),
        "drivelm_nus.json",
        "2d_bbox",
    ),
    "info_status_a_number": (
        lambda c: _first_info(c, lambda info: info.__setitem__("Status", 3)),
        "drivelm_nus.json",
        "Status",
    ),
    "info_not_an_object": (
        lambda c: c.edit_json(
            c.drivelm,
            lambda d: c.first_frame(d)["key_object_infos"].update(
                {k: "car" for k in c.first_frame(d)["key_object_infos"]}
            ),
        ),
        "drivelm_nus.json",
        "key_object_infos",
    ),
    "no_qa_at_all": (_empty_all_qas, "drivelm_nus.json", None),
    "answer_a_number": (
        lambda c: c.edit_json(c.drivelm, lambda d: c.first_frame(d)["QA"]["perception"][0].__setitem__("A", 7)),
        "drivelm_nus.json",
        "QA.perception[0]",
    ),
    "image_path_with_nul": (
        lambda c: _set_image_path(c, "../nuscenes/samples/CAM_FRONT/a\x00.jpg"),
        "drivelm_nus.json",
        "image_paths.CAM_FRONT",
    ),
    "nested_too_deeply": (lambda c: c.drivelm.write_text("[" * 100_000 + "]" * 100_000), "drivelm_nus.json", None),
    "unknown_qa_category": (
        lambda c: c.edit_json(c.drivelm, lambda d: c.first_frame(d)["QA"].__setitem__("gossip", [])),
        "drivelm_nus.json",
        "QA",
    ),
}


def _run(stage: str, case: Case, capsys, **options) -> tuple[int, str]:
    path = case.tmp / "params.yaml"
    path.write_text(yaml.safe_dump(deep_update(default_params_dict(), case.params)))
    code = stage_main(stage, options=lambda args: options, argv=["--params", str(path)])
    return code, capsys.readouterr().err


def _assert_one_clear_line(code: int, err: str, file: str | None, field: str | None, out: Path) -> None:
    lines = err.strip().splitlines()
    assert code == 2, err
    assert len(lines) == 1 and "Traceback" not in err, err
    assert file is None or file in lines[0], lines[0]
    assert field is None or field in lines[0], lines[0]
    assert not out.exists(), f"{out} left behind"


PREPARE_TABLE = {
    **PREPARE_ROWS,
    **{f"nuscenes_{k}": v for k, v in NUSCENES_ROWS.items()},
    **{f"drivelm_{k}": v for k, v in DRIVELM_ROWS.items()},
}


@pytest.mark.parametrize("row", sorted(PREPARE_TABLE))
def test_prepare_bad_input(row, user_world, tmp_path, capsys):
    breakage, file, field = PREPARE_TABLE[row]
    case = _prepare_case(user_world, tmp_path)
    breakage(case)
    code, err = _run("prepare", case, capsys, progress=False)
    _assert_one_clear_line(code, err, file, field, case.out)


# ------------------------------------------------------------------------------- tracking stage
def _tracking_case(micro_params, tmp: Path, source: str) -> tuple[Case, Path]:
    cfg = micro_params.tracking
    data = json.loads((Path(cfg.out_dir) / source).read_text())
    path = tmp / source
    path.write_text(json.dumps(data))
    out = tmp / "tracking"
    key = "detections" if source == "detections.json" else "external_tracks"
    params = {
        "prepare": {"out_dir": micro_params.prepare.out_dir},  # what the micro world's stages wrote
        "annotation": {"out": micro_params.annotation.out},
        "drivelm": {"out_dir": micro_params.drivelm.out_dir},
        "tracking": {"out_dir": str(out), "metrics": str(tmp / "tracking.json"), key: str(path)},
        "mlflow": {"enabled": False},
    }
    return Case(tmp, tmp, params, out), path


def _first_box(results: dict) -> tuple[str, dict]:
    token = next(t for t, boxes in results.items() if boxes)
    return token, results[token][0]


TRACKING_ROWS = {
    "detections_not_json": ("detections.json", lambda p: p.write_text("[1, 2"), None),
    "detections_nan": (
        "detections.json",
        lambda p: _edit_box(p, "translation", [1.0, float("nan"), 0.0]),
        "translation",
    ),
    "detections_infinite_velocity": (
        "detections.json",
        lambda p: _edit_box(p, "velocity", [float("inf"), 0.0]),
        "velocity",
    ),
    "detections_unknown_class": ("detections.json", lambda p: _edit_box(p, "detection_name", "tram"), "detection_name"),
    "detections_over_500_boxes": (
        "detections.json",
        lambda p: _edit_results(p, lambda r, t: r.__setitem__(t, r[t] * 501)),
        "results.",
    ),
    "detections_missing_sample": ("detections.json", lambda p: _edit_results(p, lambda r, t: r.pop(t)), "results."),
    "tracks_nan_score": ("tracks.json", lambda p: _edit_box(p, "tracking_score", float("nan")), "tracking_score"),
    "tracks_unknown_class": ("tracks.json", lambda p: _edit_box(p, "tracking_name", "tram"), "tracking_name"),
    # rule 4: every box as the format defines it, ids consistent, the samples the dataroot's
    "detections_translation_of_two": (
        "detections.json",
        lambda p: _edit_box(p, "translation", [1.0, 2.0]),
        "translation",
    ),
    "detections_negative_size": ("detections.json", lambda p: _edit_box(p, "size", [1.0, -2.0, 1.0]), "size"),
    "detections_zero_quaternion": (
        "detections.json",
        lambda p: _edit_box(p, "rotation", [0.0, 0.0, 0.0, 0.0]),
        "rotation",
    ),
    "detections_non_unit_quaternion": (
        "detections.json",
        lambda p: _edit_box(p, "rotation", [0.5, 0.0, 0.0, 0.0]),
        "rotation",
    ),
    "detections_velocity_of_three": (
        "detections.json",
        lambda p: _edit_box(p, "velocity", [1.0, 0.0, 0.0]),
        "velocity",
    ),
    "detections_score_above_one": (
        "detections.json",
        lambda p: _edit_box(p, "detection_score", 1.5),
        "detection_score",
    ),
    "detections_score_a_boolean": (
        "detections.json",
        lambda p: _edit_box(p, "detection_score", True),
        "detection_score",
    ),
    "detections_boolean_coordinate": (
        "detections.json",
        lambda p: _edit_box(p, "translation", [True, 0.0, 0.0]),
        "translation",
    ),
    "detections_class_null": ("detections.json", lambda p: _edit_box(p, "detection_name", None), "detection_name"),
    "detections_box_not_object": (
        "detections.json",
        lambda p: _edit_results(p, lambda r, t: r[t].__setitem__(0, [1, 2])),
        "results.",
    ),
    "detections_foreign_sample": (
        "detections.json",
        lambda p: _edit_results(p, lambda r, t: r.__setitem__("f" * 32, [])),
        "results.ffff",
    ),
    "detections_no_meta": ("detections.json", lambda p: p.write_text(json.dumps({"results": {}})), "(top level)"),
    "tracks_id_twice_in_a_sample": (
        "tracks.json",
        lambda p: _edit_results(p, lambda r, t: r[t].append(dict(r[t][0]))),
        "tracking_id",
    ),
    "tracks_empty_id": ("tracks.json", lambda p: _edit_box(p, "tracking_id", ""), "tracking_id"),
    "tracks_missing_sample": ("tracks.json", lambda p: _edit_results(p, lambda r, t: r.pop(t)), "results."),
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
    source, breakage, field = TRACKING_ROWS[row]
    case, path = _tracking_case(micro_params, tmp_path, source)
    breakage(path)
    code, err = _run("tracking", case, capsys, progress=False)
    _assert_one_clear_line(code, err, path.name, field, case.out)
    assert not (tmp_path / "tracking.json").exists()


# -------------------------------------------------------------------------- evaluation command
def _questions() -> dict:
    from test_evaluation import qa, questions_file

    return questions_file(
        {
            "f": [
                qa(
                    "What is the moving status of object <c1,CAM_FRONT,100.0,100.0>? Please select the correct "
                    "answer from the following options: A. Going ahead. B. Stopped.",
                    "A",
                    0,
                ),
                qa("What are the important objects?", "There is a car.", 2),
            ]
        }
    )


EVALUATION_ROWS = {
    "predictions_missing_id": (
        lambda q, p: p.write_text(json.dumps([{"id": "scene_f_0", "answer": "A"}])),
        "p.json",
        "scene_f_1",
    ),
    "predictions_duplicate_id": (
        lambda q, p: p.write_text(
            json.dumps([{"id": "scene_f_0", "answer": "A"}] * 2 + [{"id": "scene_f_1", "answer": "x"}])
        ),
        "p.json",
        "scene_f_0",
    ),
    "predictions_not_json": (lambda q, p: p.write_text("[{"), "p.json", None),
    "questions_wrong_nesting": (
        lambda q, p: q.write_text(json.dumps({"scene": {"frames": {}}})),
        "q.json",
        "key_frames",
    ),
    # rule 5: sizes bounded, an empty set refused, GT inconsistencies named by file and QA id
    "questions_empty": (lambda q, p: q.write_text(json.dumps({"scene": {"key_frames": {}}})), "q.json", None),
    "questions_tag_out_of_range": (
        lambda q, p: _edit_questions(q, lambda qa: qa.__setitem__("tag", [7])),
        "q.json",
        "scene_f_0.tag",
    ),
    "questions_tag_missing": (lambda q, p: _edit_questions(q, lambda qa: qa.pop("tag")), "q.json", "scene_f_0.tag"),
    "questions_duplicate_key": (
        lambda q, p: q.write_text(q.read_text().replace('{"key_frames"', '{"key_frames": {}, "key_frames"', 1)),
        "q.json",
        "key_frames",
    ),
    "questions_not_utf8": (lambda q, p: q.write_bytes(b"\xff\xfe{}"), "q.json", None),
    "questions_only_no_answers": (
        lambda q, p: _edit_questions(q, lambda qa: qa.__setitem__("A", ""), every=True),
        "q.json",
        "cannot be scored",
    ),
    "questions_some_answers_missing": (
        lambda q, p: _edit_questions(q, lambda qa: qa.__setitem__("A", "")),
        "q.json",
        "scene_f_0.A",
    ),
    "predictions_id_not_a_string": (lambda q, p: p.write_text(json.dumps([{"id": 3, "answer": "A"}])), "p.json", "[0]"),
    "predictions_answer_a_number": (
        lambda q, p: p.write_text(json.dumps([{"id": "scene_f_0", "answer": 1}, {"id": "scene_f_1", "answer": "x"}])),
        "p.json",
        "scene_f_0.answer",
    ),
    "predictions_of_another_split": (
        lambda q, p: p.write_text(
            json.dumps(
                [
                    {"id": "scene_f_0", "answer": "A"},
                    {"id": "scene_f_1", "answer": "A car."},
                    {"id": "other_g_0", "answer": "B"},
                ]
            )
        ),
        "p.json",
        "other_g_0",
    ),
    "predictions_object_not_list": (lambda q, p: p.write_text(json.dumps({"answers": []})), "p.json", "(top level)"),
}


def _edit_questions(path: Path, edit, every: bool = False) -> None:
    data = json.loads(path.read_text())
    items = [qa for s in data.values() for f in s["key_frames"].values() for qas in f["QA"].values() for qa in qas]
    for qa in items if every else items[:1]:
        edit(qa)
    path.write_text(json.dumps(data))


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


# ----------------------------------------------------------------------------------- params (rule 1)
def _params_text(edit):
    """A params file made from the defaults by editing their YAML text."""

    def write(path: Path) -> None:
        path.write_text(edit(yaml.safe_dump(default_params_dict(), sort_keys=False)))

    return write


def _params_dict(changes: dict):
    def write(path: Path) -> None:
        path.write_text(yaml.safe_dump(deep_update(default_params_dict(), changes)))

    return write


PARAMS_ROWS = {
    "duplicate_key": (_params_text(lambda t: t.replace("seed: 0\n", "seed: 0\nseed: 1\n", 1)), "seed"),
    "duplicate_nested_key": (
        _params_text(
            lambda t: t.replace("  out_dir: data/prepared\n", "  out_dir: data/prepared\n  out_dir: data/other\n", 1)
        ),
        "out_dir",
    ),
    "not_utf8": (lambda path: path.write_bytes(b"seed: 0\nname: \xff\xfe\n"), "UTF-8"),
    "not_a_mapping": (lambda path: path.write_text("- seed\n- 0\n"), "mapping"),
    "nan": (_params_dict({"annotation": {"horizon_s": float("nan")}}), "annotation.horizon_s"),
    "infinity": (
        _params_dict({"tracking": {"key_objects": {"max_range_m": float("inf")}}}),
        "tracking.key_objects.max_range_m",
    ),
    "negative_sigma": (
        _params_dict({"tracking": {"simulated_detector": {"position_sigma": -0.1}}}),
        "tracking.simulated_detector.position_sigma",
    ),
    "probability_above_one": (
        _params_dict({"tracking": {"simulated_detector": {"detect_prob": [0.5, 1.5, 0.9, 0.9]}}}),
        "tracking.simulated_detector.detect_prob.1",
    ),
    "mix_p_negative": (_params_dict({"training": {"finetuning": {"mix_p": -0.5}}}), "training.finetuning.mix_p"),
    "zero_gate": (_params_dict({"tracking": {"tracker": {"gates": {"car": 0.0}}}}), "tracking.tracker.gates.car"),
    "gate_missing": (
        _params_text(lambda t: t.replace("    gates:\n      car: 4.0\n", "    gates:\n", 1)),
        "tracking.tracker.gates",
    ),
    "seed_too_large": (_params_dict({"seed": 2**40}), "seed"),
    "seed_negative": (_params_dict({"seed": -1}), "seed"),
    "boolean_count": (
        _params_dict({"prepare": {"synthetic": {"samples_per_scene": True}}}),
        "prepare.synthetic.samples_per_scene",
    ),
    "warmup_beyond_epochs": (
        _params_dict({"training": {"pretraining": {"warmup_epochs": 5.0, "epochs": 1}}}),
        "training.pretraining",
    ),
    "zero_batch": (_params_dict({"training": {"finetuning": {"batch_size": 0}}}), "training.finetuning.batch_size"),
    "override_unknown_key": (
        _params_dict({"training": {"model_overrides": {"llm.hiden_size": 64}}}),
        "training.model_overrides.llm.hiden_size",
    ),
    "override_negative_size": (
        _params_dict({"training": {"model_overrides": {"llm.hidden_size": -8}}}),
        "training.model_overrides.llm.hidden_size",
    ),
    "override_heads_do_not_divide": (
        _params_dict({"training": {"track_overrides": {"trajectory.heads": 5}}}),
        "training.track_overrides.trajectory.heads",
    ),
    "override_unknown_output_norm": (
        _params_dict({"training": {"track_overrides": {"trajectory.output_norm": "max"}}}),
        "training.track_overrides.trajectory.output_norm",
    ),
    "override_unknown_readout": (
        _params_dict({"training": {"model_overrides": {"trajectory.readout": "mean"}}}),
        "training.model_overrides.trajectory.readout",
    ),
    "split_list_names_an_empty_split": (
        _params_dict({"prepare": {"synthetic": {"scenes": {"base": 0}}}}),
        "annotation.splits",
    ),
    "windows_that_do_not_fit_the_model": (
        _params_dict({"tracking": {"key_objects": {"window": 4}}}),
        "tracking.key_objects.window",
    ),
    "prompt_longer_than_the_llm": (_params_dict({"evaluation": {"max_new_tokens": 400}}), "evaluation.max_new_tokens"),
    "nul_byte_in_a_path": (_params_dict({"prepare": {"out_dir": "data/pre\x00pared"}}), "prepare.out_dir"),
    "version_that_climbs_out": (
        _params_dict({"prepare": {"nuscenes": {"version": "../../etc"}}}),
        "prepare.nuscenes.version",
    ),
    "val_without_held_out_scenes": (
        _params_dict(
            {
                "prepare": {"source": "nuscenes", "nuscenes": {"drivelm_test": "/t.json"}},
                "annotation": {"splits": ["train"]},
                "evaluation": {"split": "val"},
            }
        ),
        "evaluation.split",
    ),
}


@pytest.mark.parametrize("row", sorted(PARAMS_ROWS))
def test_params_bad_input(row, tmp_path, capsys):
    write, field = PARAMS_ROWS[row]
    path = tmp_path / "params.yaml"
    write(path)
    code = check_params("prepare", path)
    _assert_one_clear_line(code, capsys.readouterr().err, "params.yaml", field, tmp_path / "prepared")


# ------------------------------------------------------------------------------ OS errors (rule 6)
def _os_error_cases(tmp: Path) -> dict[str, tuple[dict, str]]:
    (tmp / "a_file").write_text("not a directory")
    return {
        "output_under_a_file": ({"prepare": {"out_dir": str(tmp / "a_file" / "prepared")}}, "a_file"),
        "output_under_proc": ({"prepare": {"out_dir": "/proc/self/tracklmm-prepared"}}, "/proc/self"),
        "output_under_sys": ({"prepare": {"out_dir": "/sys/tracklmm-prepared"}}, "/sys"),
    }


@pytest.mark.parametrize("row", ["output_under_a_file", "output_under_proc", "output_under_sys"])
def test_os_errors_are_one_line_exit_1(row, tmp_path, capsys):
    changes, where = _os_error_cases(tmp_path)[row]
    path = tmp_path / "params.yaml"
    path.write_text(yaml.safe_dump(deep_update(default_params_dict(), changes)))
    code = stage_main("prepare", options=lambda args: {"progress": False}, argv=["--params", str(path)])
    lines = capsys.readouterr().err.strip().splitlines()
    assert code == 1 and len(lines) == 1 and lines[0].startswith("prepare: failed: ") and where in lines[0], lines


# ------------------------------------------------------------------------ checkpoints (evaluation stage)
def _drop_tensor(tensors, name):
    tensors.pop(name)


def _reshape_tensor(tensors, name):
    import torch

    tensors[name] = torch.zeros(3, 3)


CHECKPOINT_ROWS = {
    "checkpoint_missing_key": (_drop_tensor, "declared but absent"),
    "checkpoint_wrong_shape": (_reshape_tensor, "wrong shape"),
    "checkpoint_pickle_payload": (None, "pickle"),
}


@pytest.mark.parametrize("row", sorted(CHECKPOINT_ROWS))
def test_evaluation_stage_bad_checkpoint(row, micro_params, micro_pipeline, tmp_path, capsys):
    import torch
    from safetensors.torch import load_file, save_file

    from tracklmm.model.checkpoint import model_tensors, save_checkpoint
    from tracklmm.model.config import load_preset
    from tracklmm.model.lmm import TrackLMM

    model = TrackLMM(load_preset("tiny").with_changes(variant="image"), with_clip=False)
    checkpoint = save_checkpoint(
        tmp_path / "models" / "image" / "checkpoint",
        model.cfg,
        model_tensors(model, [n for n, _ in model.named_parameters()]),
        phase="all",
    )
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
    case = Case(
        tmp_path,
        tmp_path,
        {
            "prepare": {"out_dir": micro_params.prepare.out_dir},
            "drivelm": {"out_dir": micro_params.drivelm.out_dir},
            "tracking": {"out_dir": micro_params.tracking.out_dir},
            "training": {"feature_cache": str(tmp_path / "cache"), "finetuning": {"out_dir": str(tmp_path / "models")}},
            "evaluation": {"out_dir": str(out), "metrics_dir": str(tmp_path / "metrics"), "judge": "none"},
            "mlflow": {"enabled": False},
        },
        out,
    )
    code, err = _run("evaluation", case, capsys, variant="image")
    _assert_one_clear_line(code, err, "model.safetensors", None, out)
    assert words in err
    assert not (tmp_path / "metrics").exists()


def test_the_table_has_rows_for_every_rule():
    per_rule = {
        "params": len(PARAMS_ROWS),
        "nuscenes tables": len(NUSCENES_ROWS),
        "drivelm": len(DRIVELM_ROWS),
        "detections and tracks": len(TRACKING_ROWS),
        "predictions and questions": len(EVALUATION_ROWS),
        "os errors": 3,
    }
    assert all(count >= 2 for count in per_rule.values()), per_rule
    rows = len(PARAMS_ROWS) + len(PREPARE_TABLE) + len(TRACKING_ROWS) + len(EVALUATION_ROWS) + len(CHECKPOINT_ROWS) + 3
    assert rows >= 100, rows


def test_a_test_question_left_out_of_training_keeps_every_id_of_the_challenges_file(user_world, tmp_path, capsys):
    """ctags_outside_image: drop_qa with a c-tag outside its image in one test question: the test
    file's LLaMA records still carry every id of the file, each with its own question (nothing
    renumbered), and the drivelm stage counts the QA it left out of training."""
    from tracklmm.evaluation.files import question_ids

    case = _prepare_case(user_world, tmp_path)
    _with_test_file(lambda qa: qa.__setitem__("Q", qa["Q"] + " <c7,CAM_FRONT,9000.0,10.0>"))(case)
    case.params["prepare"]["nuscenes"]["ctags_outside_image"] = "drop_qa"
    case.params["drivelm"] = {"out_dir": str(tmp_path / "drivelm"), "stats": str(tmp_path / "drivelm.json")}
    code, err = _run("prepare", case, capsys, progress=False)
    assert code == 0, err
    code, err = _run("drivelm", case, capsys)
    assert code == 0, err
    test_file = json.loads(Path(case.params["prepare"]["nuscenes"]["drivelm_test"]).read_text())
    records = json.loads((tmp_path / "drivelm" / "test_llama.json").read_text())
    assert {r["id"]: r["conversations"][0]["value"] for r in records} == question_ids(test_file)
    assert json.loads((tmp_path / "drivelm.json").read_text())["dropped_ctag_outside_image"]["test"] == 1
