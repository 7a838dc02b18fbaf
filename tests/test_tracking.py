"""The tracking stage: hand-built tracker geometry, AMOTA on the micro world, key-object windows."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from tracklmm import pipeline
from tracklmm.config import TrackerSettings
from tracklmm.data.ctag import CTag
from tracklmm.errors import InputError
from tracklmm.tracking.boxes import FrameBoxes, bev_iou, nms_bev
from tracklmm.tracking.detections import load_results
from tracklmm.tracking.keyobjects import Pool, TrackWindows, match_ctags, project_to_camera, sample_views, select
from tracklmm.tracking.tracker import NEIGHBOURS, Tracker, greedy_match

GATES = {"car": 4.0, "truck": 4.0, "bus": 5.5, "trailer": 3.0, "pedestrian": 1.0, "motorcycle": 13.0, "bicycle": 3.0}


def boxes(*items) -> FrameBoxes:
    """items: (x, y, vx, vy, name, score)."""
    if not items:
        return FrameBoxes.empty()
    return FrameBoxes(
        np.array([[x, y, 1.0] for x, y, *_ in items]),
        np.tile([1.9, 4.5, 1.6], (len(items), 1)),
        np.zeros(len(items)),
        np.array([[vx, vy] for _, _, vx, vy, *_ in items], dtype=float),
        np.array([it[4] for it in items], dtype=object),
        np.array([it[5] for it in items], dtype=float),
    )


def tracker(matching="greedy", motion="centerpoint", max_age=3) -> Tracker:
    return Tracker(TrackerSettings(gates=GATES, max_age=max_age, matching=matching, motion=motion))


def test_velocity_compensation_keeps_a_fast_car():
    moving = tracker()
    first = moving.step(boxes((0.0, 0.0, 10.0, 0.0, "car", 0.9)), 0.0)
    second = moving.step(boxes((5.0, 0.0, 10.0, 0.0, "car", 0.9)), 0.5)  # 5 m on: beyond the 4 m gate
    assert second.track_id[0] == first.track_id[0]
    naive = tracker()
    start = naive.step(boxes((0.0, 0.0, 0.0, 0.0, "car", 0.9)), 0.0)
    later = naive.step(boxes((5.0, 0.0, 0.0, 0.0, "car", 0.9)), 0.5)
    assert later.track_id[0] != start.track_id[0]  # no velocity to move it back: beyond the gate, a new track


def test_class_gating():
    t = tracker()
    first = t.step(boxes((0.0, 0.0, 0.0, 0.0, "car", 0.9)), 0.0)
    second = t.step(boxes((0.5, 0.0, 0.0, 0.0, "truck", 0.9)), 0.5)
    assert second.track_id[0] != first.track_id[0]


def test_coasting_and_death_after_max_age():
    t = tracker(max_age=3)
    first = t.step(boxes((0.0, 0.0, 4.0, 0.0, "car", 0.9)), 0.0)
    for _ in range(3):  # unseen for 3 frames: coasts along its velocity
        assert len(t.step(boxes(), 0.5)) == 0
    back = t.step(boxes((8.0, 0.0, 4.0, 0.0, "car", 0.9)), 0.5)  # 4 frames x 0.5 s x 4 m/s = 8 m
    assert back.track_id[0] == first.track_id[0]
    gone = tracker(max_age=3)
    gone.step(boxes((0.0, 0.0, 4.0, 0.0, "car", 0.9)), 0.0)
    for _ in range(4):
        gone.step(boxes(), 0.5)
    assert len(gone.ids) == 0  # dead after 4 unseen frames
    assert gone.step(boxes((10.0, 0.0, 4.0, 0.0, "car", 0.9)), 0.5).track_id[0] == "1"


def test_greedy_and_hungarian_differ_where_they_should():
    def run(matching):
        t = tracker(matching)
        start = t.step(boxes((0.0, 0.0, 0.0, 0.0, "car", 0.9), (2.5, 0.0, 0.0, 0.0, "car", 0.8)), 0.0)
        now = t.step(boxes((1.4, 0.0, 0.0, 0.0, "car", 0.9), (3.9, 0.0, 0.0, 0.0, "car", 0.5)), 0.5)
        return dict(zip(start.track_id, "AB")), list(now.track_id)

    names, ids = run("greedy")
    assert [names[i] for i in ids] == ["B", "A"]  # the high-score detection grabs its nearest track
    names, ids = run("hungarian")
    assert [names[i] for i in ids] == ["A", "B"]  # the assignment with the least total distance


def dense_greedy(probe, det_codes, anchor, track_codes, gate_of_code, order):
    """The specification, on the full distance matrix: in score order, each detection takes the
    nearest free track of its class inside the gate (ties: the lower track index)."""
    cost = np.hypot(probe[:, None, 0] - anchor[None, :, 0], probe[:, None, 1] - anchor[None, :, 1])
    cost[(det_codes[:, None] != track_codes[None, :]) | (cost > gate_of_code[det_codes][:, None])] = np.inf
    free, pairs = np.ones(len(anchor), dtype=bool), []
    for det in order:
        row = np.where(free, cost[det], np.inf)
        if np.isfinite(row.min()):
            pairs.append((int(det), int(row.argmin())))
            free[row.argmin()] = False
    return pairs


@pytest.mark.parametrize("n", [1, 30, 500])
def test_sparse_greedy_equals_the_dense_specification(n):
    """Random scenes at three densities, plus a crowd where every detection has more than
    NEIGHBOURS same-class tracks in its gate (the exact fallback scan)."""
    rng = np.random.default_rng(n)
    gate_of_code = np.array([GATES[name] for name in sorted(GATES)] + [0.0])
    deep = False
    for trial in range(5):
        tracks = n + rng.integers(0, n + 1)
        anchor = rng.uniform(-60, 60, (tracks, 2))
        track_codes = rng.integers(0, len(GATES), tracks)
        crowd = min(3 * NEIGHBOURS, tracks)
        anchor[:crowd] = rng.normal(0, 0.3, (crowd, 2))
        track_codes[:crowd] = sorted(GATES).index("car")
        dets = max(1, n + rng.integers(-n // 4 - 1, n // 4 + 1))
        pick = rng.integers(0, tracks, dets)
        crowded = min(2 * crowd, dets)
        pick[:crowded] = np.arange(crowded) % crowd  # the crowd: more car detections than car tracks
        probe = anchor[pick] + rng.normal(0, 1.0, (dets, 2))
        det_codes = np.where(rng.random(dets) < 0.9, track_codes[pick], rng.integers(0, len(GATES), dets))
        order = np.argsort(-rng.random(dets), kind="stable")
        expected = dense_greedy(probe, det_codes, anchor, track_codes, gate_of_code, order)
        assert greedy_match(probe, det_codes, anchor, track_codes, gate_of_code, order) == expected, trial
        ranks = [
            int(
                (
                    np.hypot(*(anchor[track_codes == track_codes[t]] - probe[d]).T) < np.hypot(*(anchor[t] - probe[d]))
                ).sum()
            )
            for d, t in expected
        ]
        deep = deep or max(ranks, default=0) >= NEIGHBOURS
    assert deep or n == 1  # some detection took a track beyond its k-d tree candidates


def test_kalman_tracks_through_a_miss():
    t = tracker(motion="kalman")
    first = t.step(boxes((0.0, 0.0, 6.0, 0.0, "car", 0.9)), 0.0)
    t.step(boxes((3.0, 0.0, 6.0, 0.0, "car", 0.9)), 0.5)
    t.step(boxes(), 0.5)
    assert t.step(boxes((9.1, 0.1, 6.0, 0.0, "car", 0.9)), 0.5).track_id[0] == first.track_id[0]


def test_bev_nms_is_class_agnostic():
    frame = boxes((0.0, 0.0, 0, 0, "car", 0.6), (0.3, 0.0, 0, 0, "truck", 0.9), (10.0, 0.0, 0, 0, "car", 0.5))
    iou = bev_iou(frame)
    assert iou[0, 1] > 0.8 and iou[0, 2] == 0.0 and np.allclose(np.diag(iou), 1.0)
    assert nms_bev(frame, 0.1).tolist() == [1, 2]


def _pool(positions) -> Pool:
    tracks = np.zeros((len(positions), 5, 5))
    tracks[:, -1, :2] = positions
    return Pool(
        [str(i) for i in range(len(positions))],
        tracks,
        np.ones((len(positions), 5), bool),
        np.column_stack([positions, np.zeros(len(positions))]),
    )


def test_named_objects_first_then_the_nearest():
    positions = np.array([[d, 0.0] for d in (30, 3, 12, 50, 7, 20, 9, 15)], dtype=float)
    pool = _pool(positions)
    assert select(pool, [], 6) == [1, 4, 6, 2, 7, 5]  # nearest first
    # a c-tag names the farthest object: it takes the first slot, the nearest others fill up
    assert select(pool, [3, None], 6) == [3, 1, 4, 6, 2, 7]
    assert select(pool, [5, 0, 5], 6) == [5, 0, 1, 4, 6, 2]  # named order kept, duplicates once
    assert select(pool, [0, 3, 5], 2) == [0, 3]  # more named than room: the first named


def test_ctag_matching_prefers_the_image_over_3d(micro_nusc):
    sample = micro_nusc.sample[0]["token"]
    ego = micro_nusc.get(
        "ego_pose", micro_nusc.get("sample_data", micro_nusc.sample[0]["data"]["CAM_FRONT"])["ego_pose_token"]
    )
    from pyquaternion import Quaternion

    rot = Quaternion(ego["rotation"]).rotation_matrix
    # Two objects 1.2 m apart: one 20 m ahead, one 21 m ahead and 1 m to the left, and a third
    # object much nearer the ego but off to the side: it is nearest in 3-D to neither tag.
    local = np.array([[20.0, 0.0, 1.0], [21.0, 1.0, 1.0], [6.0, -4.0, 1.0]])
    centers = local @ rot.T + np.array(ego["translation"])
    pool = Pool(["a", "b", "c"], np.zeros((3, 5, 5)), np.ones((3, 5), bool), centers)
    uv, front = project_to_camera(micro_nusc, sample, "CAM_FRONT", centers)
    assert front[:2].all() and np.hypot(*(uv[0] - uv[1])) > 30  # apart in the image
    tags = [
        CTag(1, "CAM_FRONT", float(uv[1, 0]) + 2.0, float(uv[1, 1]) - 1.0),
        CTag(2, "CAM_FRONT", *map(float, uv[0])),
    ]
    assert match_ctags(sample_views(micro_nusc, sample), pool, tags, 64.0) == [1, 0]


def test_a_ctag_far_from_every_object_or_off_its_camera_names_none(micro_nusc):
    """A tag on a traffic light (nothing of the pool near its pixel) or an object that projects
    outside the tag's image names no object, not the nearest one however far."""
    sample = micro_nusc.sample[0]["token"]
    ego = micro_nusc.get(
        "ego_pose", micro_nusc.get("sample_data", micro_nusc.sample[0]["data"]["CAM_FRONT"])["ego_pose_token"]
    )
    from pyquaternion import Quaternion

    rot = Quaternion(ego["rotation"]).rotation_matrix
    local = np.array([[20.0, 0.0, 1.0], [8.0, 30.0, 1.0]])  # ahead; far to the left, out of CAM_FRONT's view
    centers = local @ rot.T + np.array(ego["translation"])
    pool = Pool(["car", "aside"], np.zeros((2, 5, 5)), np.ones((2, 5), bool), centers)
    uv, front = project_to_camera(micro_nusc, sample, "CAM_FRONT", centers)
    assert front[0] and not 0 <= uv[1, 0] < 1600  # the second lies in front of the plane, outside the image
    near = CTag(1, "CAM_FRONT", float(uv[0, 0]) + 40.0, float(uv[0, 1]))
    light = CTag(2, "CAM_FRONT", float(uv[0, 0]) + 450.0, max(0.0, float(uv[0, 1]) - 300.0))
    assert match_ctags(sample_views(micro_nusc, sample), pool, [near, light], 64.0) == [0, None]
    assert match_ctags(sample_views(micro_nusc, sample), pool, [light], 4096.0) == [0]  # the limit is what refuses it
    off_image = CTag(3, "CAM_FRONT", 1599.0, float(uv[0, 1]))
    aside = Pool(["aside"], pool.tracks[1:], pool.mask[1:], centers[1:])
    assert match_ctags(sample_views(micro_nusc, sample), aside, [off_image], 4096.0) == [None]


@pytest.fixture(scope="module")
def tracked(micro_pipeline):
    return micro_pipeline["tracking"]


def test_amota_on_simulated_detections(tracked, micro_params):
    on_disk = json.loads(open(micro_params.tracking.metrics).read())
    assert on_disk["amota"] == tracked["amota"] > 0.8
    assert on_disk["synthetic_world"] is True and on_disk["eval_split"] == "synthetic_val"
    assert tracked["motar"] > 0.9 and tracked["ids"] < 10
    keys = on_disk["key_objects"]  # the synthetic tags are projected GT centres: every one names its object
    assert keys["ctags_unmatched_gt"] == 0 and keys["ctags_unmatched_by_kind"]["gt"] == {}
    assert sum(keys["ctags_unmatched_by_kind"]["tracker"].values()) == keys["ctags_unmatched_tracker"]


def test_hungarian_matching_works_too(tracked, micro_params, tmp_path):
    cfg = micro_params.tracking
    params = micro_params.model_copy(
        update={
            "mlflow": micro_params.mlflow.model_copy(update={"enabled": False}),
            "tracking": cfg.model_copy(
                update={
                    "out_dir": str(tmp_path / "tracking"),
                    "metrics": str(tmp_path / "m.json"),
                    "tracker": cfg.tracker.model_copy(update={"matching": "hungarian"}),
                }
            ),
        }
    )
    assert pipeline.call("tracking", params, progress=False)["amota"] > 0.8


def test_tracking_run_logged_to_mlflow(tracked):
    import mlflow

    runs = mlflow.search_runs(experiment_names=["tracklmm"], filter_string="tags.stage = 'tracking'")
    assert len(runs) >= 1 and math.isclose(runs.iloc[0]["metrics.amota"], tracked["amota"])
    assert runs.iloc[0]["tags.data_source"] == "synthetic"


def test_windows_cover_every_question_and_force_ctag_objects(tracked, micro_params, micro_nusc):
    out = micro_params.tracking.out_dir
    windows = TrackWindows.load(f"{out}/windows.json")
    content = windows.content
    drivelm = json.loads(open(f"{micro_params.drivelm.out_dir}/train_llama.json").read())
    annotation = json.loads(open(micro_params.annotation.out).read())
    ids = [r["id"] for r in drivelm] + [qa["id"] for r in annotation for qa in r["qa"]]
    assert set(ids) <= set(content["questions"])
    from tracklmm.data.ctag import parse_ctags

    checked = 0
    for record in drivelm[::7]:
        tags = parse_ctags(record["conversations"][0]["value"])
        question = content["questions"][record["id"]]
        pool = content["frames"][question["sample_token"]]["gt"]
        assert len(question["gt"]) <= 6 and len(question["tracker"]) <= 6
        for tag in tags:
            uv, _ = project_to_camera(
                micro_nusc, question["sample_token"], tag.camera, np.array([pool["centers"][i] for i in question["gt"]])
            )
            # The synthetic tags are the projected GT centres: one chosen object sits on the tag.
            assert np.hypot(uv[:, 0] - tag.u, uv[:, 1] - tag.v).min() < 1.0
            checked += 1
    assert checked > 20
    example = windows.example(drivelm[0]["id"], "tracker")
    assert example["objects"].shape == (6, 5, 5) and example["object_mask"].shape == (6, 5)
    assert example["ego"].shape == (5, 5) and example["ego_mask"][-1]
    n = len(content["questions"][drivelm[0]["id"]]["tracker"])
    assert not example["objects"][n:].any() and not example["object_mask"][n:].any()


def test_external_tracks_are_accepted(tracked, micro_params, tmp_path):
    cfg = micro_params.tracking
    params = micro_params.model_copy(
        update={
            "mlflow": micro_params.mlflow.model_copy(update={"enabled": False}),
            "tracking": cfg.model_copy(
                update={
                    "out_dir": str(tmp_path / "tracking"),
                    "metrics": str(tmp_path / "m.json"),
                    "external_tracks": f"{cfg.out_dir}/tracks.json",
                }
            ),
        }
    )
    summary = pipeline.call("tracking", params, progress=False)
    assert summary["amota"] == pytest.approx(tracked["amota"]) and summary["source"].startswith("external:")
    ours = json.loads(open(f"{cfg.out_dir}/windows.json").read())
    theirs = json.loads((tmp_path / "tracking" / "windows.json").read_text())
    assert ours["questions"] == theirs["questions"]


def _detections_file(tmp_path, micro_params, edit):
    source = json.loads(open(f"{micro_params.tracking.out_dir}/detections.json").read())
    edit(source["results"])
    path = tmp_path / "dets.json"
    path.write_text(json.dumps(source))
    return path


@pytest.mark.parametrize(
    "breakage, field",
    [
        ("missing_sample", "results.{token}"),
        ("unknown_class", "results.{token}[0].detection_name"),
        ("nan_translation", "results.{token}[0].translation"),
        ("too_many_boxes", "results.{token}"),
        ("wrong_schema", "results.{token}[0].size"),
    ],
)
def test_bad_detection_files(tracked, micro_params, tmp_path, breakage, field):
    token = next(
        t
        for t, boxes in json.loads(open(f"{micro_params.tracking.out_dir}/detections.json").read())["results"].items()
        if boxes
    )

    def edit(results):
        if breakage == "missing_sample":
            del results[token]
        elif breakage == "unknown_class":
            results[token][0]["detection_name"] = "tram"
        elif breakage == "nan_translation":
            results[token][0]["translation"][1] = float("nan")
        elif breakage == "too_many_boxes":
            results[token] = results[token] * 501
        elif breakage == "wrong_schema":
            results[token][0]["size"] = "big"

    path = _detections_file(tmp_path, micro_params, edit)
    cfg = micro_params.tracking
    params = micro_params.model_copy(
        update={
            "tracking": cfg.model_copy(
                update={"out_dir": str(tmp_path / "out"), "metrics": str(tmp_path / "m.json"), "detections": str(path)}
            )
        }
    )
    with pytest.raises(InputError) as err:
        pipeline.call("tracking", params, progress=False)
    assert err.value.file == str(path) and err.value.field == field.format(token=token)
    assert not (tmp_path / "out").exists() and not (tmp_path / "m.json").exists()


def test_load_results_reads_what_we_write(tracked, micro_params):
    path = f"{micro_params.tracking.out_dir}/tracks.json"
    data = json.loads(open(path).read())
    loaded = load_results(path, list(data["results"]), tracking=True)
    token = next(t for t, b in data["results"].items() if b)
    assert len(loaded[token]) == len(data["results"][token])
    assert loaded[token].track_id[0] == data["results"][token][0]["tracking_id"]
    assert loaded[token].score[0] == pytest.approx(data["results"][token][0]["tracking_score"])
