"""The DriveLM-format QA file of the synthetic world, and c-tag / image-path handling."""

from __future__ import annotations

import os
from collections import Counter

import pytest

from tracklmm.data.ctag import CTag, format_ctag, parse_ctags
from tracklmm.data.drivelm import QA_CATEGORIES, load_drivelm, resolve_image_path
from tracklmm.data.geometry import CAMERAS
from tracklmm.errors import InputError

QA_KEYS = {"Q", "A", "C", "con_up", "con_down", "cluster", "layer"}


@pytest.fixture(scope="module")
def drivelm(micro_world, micro_index):
    return load_drivelm(micro_world / micro_index["drivelm"]["train"])


def test_structure_follows_reference_format(drivelm, micro_nusc):
    scene_tokens = {s["token"] for s in micro_nusc.scene}
    assert set(drivelm) == scene_tokens
    frames = 0
    for scene, entry in drivelm.items():
        assert isinstance(entry["scene_description"], str) and entry["scene_description"]
        for frame, content in entry["key_frames"].items():
            frames += 1
            assert micro_nusc.get("sample", frame)["scene_token"] == scene
            assert set(content) == {"key_object_infos", "QA", "image_paths"}
            assert list(content["QA"]) == list(QA_CATEGORIES)
            assert list(content["image_paths"]) == list(CAMERAS)
            for info in content["key_object_infos"].values():
                assert set(info) == {"Category", "Status", "Visual_description", "2d_bbox"}
                x1, y1, x2, y2 = info["2d_bbox"]
                assert 0 <= x1 < x2 <= 1600 and 0 <= y1 < y2 <= 900
            for items in content["QA"].values():
                for qa in items:
                    assert set(qa) == QA_KEYS and qa["Q"] and qa["A"]
            assert len(content["QA"]["behavior"]) == 1
    assert frames == 7 * (12 - 4)  # every key frame (7 scenes) with a full 5-frame history


def test_every_category_and_the_motion_questions_occur(drivelm):
    per_category = Counter()
    answers: dict[str, Counter] = {}
    for entry in drivelm.values():
        for content in entry["key_frames"].values():
            for category, items in content["QA"].items():
                per_category[category] += len(items)
                for qa in items:
                    stem = qa["Q"].split("<")[0]
                    answers.setdefault(stem, Counter())[qa["A"]] += 1
    assert all(per_category[c] > 0 for c in QA_CATEGORIES)
    moving = answers["What is the moving status of object "]
    assert {"Going ahead.", "Stopped."} <= set(moving)
    assert {"Moving.", "Parked."} <= set(answers["What is the observed status of object "])
    behaviour = answers["Predict the behavior of the ego vehicle."]
    assert "The ego vehicle is going straight. The ego vehicle is not moving." in behaviour
    assert any("steering to the left" in a for a in behaviour) and any("steering to the right" in a for a in behaviour)
    assert len(answers["What is the target action of the ego vehicle?"]) >= 4
    assert {"Yes.", "No."} <= set(answers["Would "])


def test_ctags_parse_and_lie_inside_their_images(drivelm, micro_world, micro_index):
    dataroot = micro_world / micro_index["dataroot"]
    tags = 0
    for entry in drivelm.values():
        for content in entry["key_frames"].values():
            infos = set(content["key_object_infos"])
            for items in content["QA"].values():
                for qa in items:
                    for tag in parse_ctags(qa["Q"] + qa["A"], image_size=(1600, 900)):
                        tags += 1
                        assert str(tag) in infos  # every tag used is a declared key object
            for tag in infos:
                (parsed,) = parse_ctags(tag, image_size=(1600, 900))
                assert str(parsed) == tag
            for camera, relative in content["image_paths"].items():
                assert relative.startswith(f"../nuscenes/samples/{camera}/")
                path = resolve_image_path(relative, micro_world / "drivelm", dataroot)
                assert path.is_file()
    assert tags > 100


def test_ctag_round_trip_and_errors():
    assert format_ctag(1, "CAM_BACK", 1088.34, 497.46) == "<c1,CAM_BACK,1088.3,497.5>"
    assert parse_ctags("see <c2,CAM_FRONT,10.0,20.5> and <c3,CAM_BACK_LEFT,1.0,2.0>.") == [
        CTag(2, "CAM_FRONT", 10.0, 20.5),
        CTag(3, "CAM_BACK_LEFT", 1.0, 2.0),
    ]
    with pytest.raises(InputError, match="unknown camera 'CAM_TOP'") as err:
        parse_ctags("<c1,CAM_TOP,1.0,2.0>", file="f.json", field="x.Q")
    assert err.value.file == "f.json" and err.value.field == "x.Q"
    with pytest.raises(InputError, match="outside the 1600x900 image"):
        parse_ctags("<c1,CAM_FRONT,1700.0,2.0>", image_size=(1600, 900))


def test_image_paths_cannot_escape_the_root(tmp_path):
    root = tmp_path / "nuscenes"
    (root / "samples").mkdir(parents=True)
    base = tmp_path / "drivelm"
    base.mkdir()
    (root / "samples" / "ok.jpg").write_bytes(b"x")
    assert resolve_image_path("../nuscenes/samples/ok.jpg", base, root) == (root / "samples" / "ok.jpg").resolve()
    for bad in ("../../etc/passwd", "/etc/passwd", "../nuscenes/../../x.jpg"):
        with pytest.raises(InputError, match="absolute|escapes"):
            resolve_image_path(bad, base, root)
    os.symlink("/etc", root / "samples" / "out")
    with pytest.raises(InputError, match="escapes"):
        resolve_image_path("../nuscenes/samples/out/passwd", base, root)


@pytest.mark.parametrize(
    "content, field",
    [
        ([], "(top level)"),
        ({"s": {"frames": {}}}, "s.key_frames"),
        (
            {"s": {"key_frames": {"f": {"QA": {"perception": [{"Q": "q"}]}, "image_paths": {}}}}},
            "s.key_frames.f.QA.perception[0]",
        ),
        ({"s": {"key_frames": {"f": {"QA": {"sensing": []}, "image_paths": {}}}}}, "s.key_frames.f.QA"),
        ({"s": {"key_frames": {"f": {"QA": {}, "image_paths": {"CAM_FRONT": "x"}}}}}, "s.key_frames.f.image_paths"),
        (
            {
                "s": {
                    "key_frames": {"f": {"key_object_infos": {"<c1,CAM_UP,1.0,1.0>": {}}, "QA": {}, "image_paths": {}}}
                }
            },
            "s.key_frames.f.key_object_infos",
        ),
    ],
)
def test_malformed_drivelm_files_name_the_field(tmp_path, content, field):
    import json

    path = tmp_path / "bad.json"
    path.write_text(json.dumps(content))
    with pytest.raises(InputError) as err:
        load_drivelm(path)
    assert err.value.file == str(path) and err.value.field == field


def test_truncated_drivelm_file(tmp_path):
    path = tmp_path / "cut.json"
    path.write_text('{"scene": {"key_frames": ')
    with pytest.raises(InputError, match="not valid JSON"):
        load_drivelm(path)
