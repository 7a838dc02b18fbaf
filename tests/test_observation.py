"""An observation: one frame as a car gives it (images, rig, ego poses, detections or tracks),
the served model's input: read field by field, and turned into the key-object inputs the
tracking stage makes for the same frame."""

from __future__ import annotations

import base64
import copy
import json

import numpy as np
import pytest

from tracklmm.config import KeyObjects
from tracklmm.data.geometry import CAMERAS
from tracklmm.errors import InputError
from tracklmm.inputs.observation import frame_boxes, observation_from_dataset, observed_frame, parse_observation
from tracklmm.observe import main as observe
from tracklmm.tracking.detections import read_results


@pytest.fixture(scope="module")
def frame_asked(micro_params, micro_pipeline, micro_nusc):
    """A val key frame with a whole track window before it, and the tracking stage's outputs."""
    tracking = micro_params.tracking
    tracks = read_results(f"{tracking.out_dir}/tracks.json", tracking=True)["results"]
    scene = next(s for s in micro_nusc.scene if s["first_sample_token"] in tracks)
    token = scene["first_sample_token"]
    for _ in range(tracking.key_objects.window + 1):
        token = micro_nusc.get("sample", token)["next"]
    return scene, token


def _observation(micro_params, micro_nusc, micro_world, token, kind):
    boxes = read_results(f"{micro_params.tracking.out_dir}/{kind}.json", tracking=kind == "tracks")["results"]
    dataroot = micro_world / json.loads((micro_world / "index.json").read_text())["dataroot"]
    window = micro_params.tracking.key_objects.window
    return observation_from_dataset(micro_nusc, dataroot, token, frames=window, boxes=boxes, box_kind=kind)


def test_an_observations_tracks_give_the_tracking_stages_inputs(micro_params, micro_nusc, micro_world, frame_asked):
    """Built from the tracking stage's tracks, the frame is the one its windows file holds: the
    ego's window and the tracker pool, object by object."""
    _, token = frame_asked
    observation = parse_observation(_observation(micro_params, micro_nusc, micro_world, token, "tracks"), 5)
    tracking = micro_params.tracking
    entry, pool, view = observed_frame(observation, tracking.key_objects, tracking.tracker)
    stored = json.loads(open(f"{tracking.out_dir}/windows.json").read())["frames"][token]
    assert entry["ego"] == stored["ego"] and entry["ego_mask"] == stored["ego_mask"]
    assert entry["tracker"] == stored["tracker"] and len(pool.ids) > 0
    front = micro_nusc.get("sample_data", micro_nusc.get("sample", token)["data"]["CAM_FRONT"])
    assert (view("CAM_FRONT").width, view("CAM_FRONT").height) == (front["width"], front["height"])


def test_detections_are_tracked_inside(micro_params, micro_nusc, micro_world, frame_asked):
    _, token = frame_asked
    observation = parse_observation(_observation(micro_params, micro_nusc, micro_world, token, "detections"), 5)
    tracks = frame_boxes(observation, micro_params.tracking.tracker)
    assert list(tracks) == [f"frames[{n}]" for n in range(5)]
    last_ids = set(tracks["frames[4]"].track_id)
    assert last_ids and last_ids & set(tracks["frames[2]"].track_id)  # objects followed across frames
    entry, pool, _ = observed_frame(observation, micro_params.tracking.key_objects, micro_params.tracking.tracker)
    assert len(pool.ids) > 0 and np.array(entry["tracker"]["mask"]).sum(1).max() >= 3


def _broken(observation: dict, change) -> dict:
    broken = copy.deepcopy(observation)
    change(broken)
    return broken


BAD = [
    (lambda o: o.pop("cameras"), "cameras"),
    (
        lambda o: o["cameras"]["CAM_FRONT"].update(camera_intrinsic=[[1, 0, 0], [0, 1]]),
        "cameras.CAM_FRONT.camera_intrinsic",
    ),
    (lambda o: o["frames"][1]["ego_pose"].update(rotation=[0, 0, 0, 0]), "frames[1].ego_pose.rotation"),
    (lambda o: o["frames"][-1]["images"].pop("CAM_BACK"), "frames[-1].images"),
    (lambda o: o["frames"][-1]["images"].update(CAM_BACK="not base64!"), "frames[4].images.CAM_BACK: not base64"),
    (
        lambda o: o["frames"][-1]["images"].update(CAM_BACK=base64.b64encode(b"\xff\xd8\xff\xe0 truncated").decode()),
        "frames[4].images.CAM_BACK: the image is not a readable image",
    ),
    (lambda o: o["frames"][2].update(timestamp=o["frames"][1]["timestamp"]), "frames: timestamps must increase"),
    (lambda o: o["frames"][0].update(tracks=[]), "frames[0]: detections or tracks, not both"),
    (lambda o: o["frames"][2]["detections"][0].update(detection_name="ufo"), "results.frames[2][0].detection_name"),
    (lambda o: o.update(frames=o["frames"] * 2), "frames: needs a list of 1 to 5 frames"),
]


@pytest.mark.parametrize("change,words", BAD, ids=[words.split(":")[0] for _, words in BAD])
def test_a_bad_observation_is_one_error_naming_the_field(
    micro_params, micro_nusc, micro_world, frame_asked, change, words
):
    _, token = frame_asked
    observation = _broken(_observation(micro_params, micro_nusc, micro_world, token, "detections"), change)
    with pytest.raises(InputError) as caught:
        frame_boxes(parse_observation(json.dumps(observation), 5), micro_params.tracking.tracker)
    assert caught.value.render().startswith("observation: ") and words in caught.value.render()


def test_observe_writes_a_frame_and_never_overwrites(micro_params, micro_pipeline, frame_asked, tmp_path, capsys):
    scene, token = frame_asked
    params = tmp_path / "params.yaml"
    params.write_text(json.dumps(micro_params.model_dump(mode="json")))
    out = tmp_path / "frame.json"
    argv = ["--scene", scene["name"], "--frame", token, "--out", str(out), "--params", str(params)]
    assert observe([*argv, "--boxes", "tracks"]) == 0
    written = json.loads(out.read_text())
    assert [sorted(frame["images"]) for frame in written["frames"]] == [sorted(CAMERAS)] * 5
    assert all("tracks" in frame for frame in written["frames"])
    before = out.read_bytes()
    capsys.readouterr()
    assert observe(argv) == 2 and "exists" in capsys.readouterr().err and out.read_bytes() == before
    window = KeyObjects.model_validate(micro_params.tracking.key_objects.model_dump()).window
    assert len(parse_observation(out.read_text(), window).frames) == window
