"""Pretraining QAs (paper Algorithm 1) checked against the simulator's ground truth."""

from __future__ import annotations

import json
import re
import shutil

import numpy as np
import pytest
from conftest import default_params_dict

from tracklmm import pipeline
from tracklmm.annotation import kinematics
from tracklmm.config import parse_params
from tracklmm.errors import InputError
from tracklmm.synthetic.motion import GRID_DT
from tracklmm.synthetic.world import token

NUMBER = r"-?\d+\.\d"


@pytest.fixture(scope="module")
def annotated(micro_params, micro_world):
    stats = pipeline.call("annotation", micro_params, progress=False)
    records = json.loads(open(micro_params.annotation.out).read())
    return records, stats


@pytest.fixture(scope="module")
def truth_lookup(micro_params, micro_simulations):
    """instance token -> (simulation, object index); sample token -> (simulation, key frame)."""
    seed = micro_params.seed
    instances, samples = {}, {}
    for scene_index, sim in enumerate(micro_simulations.values()):
        for i in range(len(sim.plans)):
            instances[token(seed, "instance", scene_index, i)] = (sim, i)
        for k in range(len(sim.key_times)):
            samples[token(seed, "sample", scene_index, k)] = (sim, k)
    return instances, samples


def _turns(record):
    conv = record["conversations"]
    return [
        (qa, conv[2 * n]["value"].removeprefix("<image>\n"), conv[2 * n + 1]["value"])
        for n, qa in enumerate(record["qa"])
    ]


def _true_window(sim, traj, k, window, frames_valid):
    """Fine-grid truth over the observed part of the window, in the key frame's ego frame."""
    t_end = sim.key_times[k]
    t_start = sim.key_times[k - frames_valid + 1]
    grid = np.arange(t_start, t_end + GRID_DT / 2, GRID_DT)
    state = traj.state(grid)
    origin, rot = sim.ego_frame(t_end)
    xy = (np.stack([state["x"], state["y"]], 1) - origin) @ rot.T
    return grid, state, xy, origin, rot


def _answers(records, truth_lookup, rules):
    """Yields (kind, target, answer, truth context) for every QA of every record."""
    instances, samples = truth_lookup
    for record in records:
        sim, k = samples[record["sample_token"]]
        for qa, _question, answer in _turns(record):
            if qa["target"] == "ego":
                traj, frames = sim.ego, int(sum(record["ego_mask"]))
            else:
                obj = record["objects"][qa["target"]]
                sim_obj, i = instances[obj["instance_token"]]
                assert sim_obj is sim
                traj, frames = sim.trajectories[i], int(sum(record["object_mask"][qa["target"]]))
            yield qa["template"], answer, _true_window(sim, traj, k, 5, frames), traj, sim, k


def test_average_speed_within_0_1(annotated, truth_lookup, micro_params):
    records, _ = annotated
    rules = micro_params.annotation
    errors = []
    for template, answer, (_grid, state, _, _, _), _, _, _ in _answers(records, truth_lookup, rules):
        if template.endswith("_speed"):
            errors.append(abs(float(answer.split()[0]) - state["speed"].mean()))
    assert len(errors) > 300 and max(errors) < 0.1


def test_acceleration_status_matches_truth(annotated, truth_lookup, micro_params, micro_truth):
    records, _ = annotated
    rules = micro_params.annotation
    wrong, ambiguous, total = 0, 0, 0
    by_scenario: dict[str, set] = {}
    for template, answer, (grid, state, _, _, _), _, sim, _k in _answers(records, truth_lookup, rules):
        if not template.endswith("_acceleration"):
            continue
        total += 1
        slope = np.polyfit(grid, state["speed"], 1)[0]
        truth = (
            "Accelerating."
            if slope > rules.accel_threshold
            else "Decelerating."
            if slope < -rules.accel_threshold
            else "Maintaining a steady speed."
        )
        if abs(abs(slope) - rules.accel_threshold) < 0.1:
            ambiguous += 1
        elif answer != truth:
            wrong += 1
        if template == "ego_acceleration":
            by_scenario.setdefault(sim.scenario, set()).add(answer)
    assert total > 300 and wrong == 0 and ambiguous < total * 0.05
    assert by_scenario == {
        "accelerating": {"Accelerating."},
        "decelerating": {"Decelerating."},
        "steady": {"Maintaining a steady speed."},
        "stopped": {"Maintaining a steady speed."},
        "turn_left": {"Maintaining a steady speed."},
        "turn_right": {"Maintaining a steady speed."},
    }


def test_direction_matches_truth(annotated, truth_lookup, micro_params):
    records, _ = annotated
    rules = micro_params.annotation
    answers = {
        "Going left.": "left",
        "Going right.": "right",
        "Going straight.": "straight",
        "Not moving.": "stationary",
    }
    seen, wrong = set(), 0
    for template, answer, (grid, _state, xy, _, _), _, _, _ in _answers(records, truth_lookup, rules):
        if template != "object_direction":
            continue
        velocity = (xy[-1] - xy[0]) / (grid[-1] - grid[0])
        angle = abs(np.degrees(np.arctan2(velocity[1], velocity[0])))
        near_boundary = min(abs(angle - rules.straight_deg), abs(angle - (180 - rules.straight_deg))) < 5.0
        near_still = abs(np.linalg.norm(velocity) - rules.moving_speed) < 0.05
        truth = kinematics.relative_direction(grid, xy, rules)
        seen.add(answers[answer])
        if answers[answer] != truth and not (near_boundary or near_still):
            wrong += 1
    assert wrong == 0 and seen == {"left", "right", "straight", "stationary"}


def test_predicted_position_within_stated_error(annotated, truth_lookup, micro_params):
    records, _ = annotated
    rules = micro_params.annotation
    errors, excess = [], []
    for template, answer, (grid, _state, _, origin, rot), traj, sim, k in _answers(records, truth_lookup, rules):
        if not template.endswith("_prediction"):
            continue
        x, y = (float(v) for v in re.findall(NUMBER, answer))
        future = traj.state([sim.key_times[k] + rules.horizon_s])
        truth = (np.array([future["x"][0], future["y"][0]]) - origin) @ rot.T
        error = float(np.hypot(x - truth[0], y - truth[1]))
        span = traj.state(np.arange(grid[0], grid[-1] + rules.horizon_s, GRID_DT))
        bound = (
            kinematics.prediction_error_bound(
                float(span["speed"].max()),
                float(np.abs(span["yaw_rate"]).max()),
                float(np.ptp(span["accel"])),
                float(np.ptp(span["yaw_rate"])),
                float(grid[-1] - grid[0]),
                rules.horizon_s,
            )
            + 0.08
        )  # 0.1-m rounding
        errors.append(error)
        excess.append(error - bound)
    assert len(errors) > 300
    assert max(excess) <= 0.0, f"worst excess over the stated bound: {max(excess):.3f} m"
    assert np.median(errors) < 0.1


def test_colour_of_visible_objects(annotated, micro_truth):
    records, _ = annotated
    checked, correct = 0, 0
    for record in records:
        for obj in record["objects"]:
            visible = micro_truth["annotations"][obj["annotation_token"]]["visible_fraction"]
            if visible < 0.3:
                continue
            checked += 1
            correct += obj["colour"] == micro_truth["instances"][obj["instance_token"]]["colour"]
    assert checked > 200 and correct / checked >= 0.9


def test_tracks_follow_the_model_convention(annotated, micro_nusc):
    from tracklmm.tracking.windows import EgoFrame

    records, _ = annotated
    for record in records[:40]:
        ego = np.array(record["ego_track"])
        assert ego.shape == (5, 5) and record["ego_mask"][-1]
        assert np.abs(ego[-1, :3]).max() < 1e-6  # the ego sits at the origin of its own current frame
        assert abs(ego[-1, 4]) < 0.3  # and moves along its own x axis
        frame = EgoFrame.at_sample(micro_nusc, record["sample_token"])
        for obj, track, mask in zip(record["objects"], record["object_tracks"], record["object_mask"]):
            track = np.array(track)
            assert track.shape == (5, 5) and mask[-1]
            ann = micro_nusc.get("sample_annotation", obj["annotation_token"])
            assert np.allclose(track[-1, :3], frame.points(np.array([ann["translation"]]))[0], atol=2e-3)
            assert not track[~np.array(mask)].any()  # padding is zero
        assert len(record["image"]) == 6 and all(p.startswith("samples/CAM_") for p in record["image"])
        assert record["conversations"][0]["value"].startswith("<image>\n")


def test_stats_and_determinism(annotated, micro_params, tmp_path):
    records, stats = annotated
    on_disk = json.loads(open(micro_params.annotation.stats).read())
    assert on_disk == stats and stats["synthetic_world"] is True
    assert sum(stats["template"].values()) == stats["qas"] == sum(len(r["qa"]) for r in records)
    assert set(stats["template"]) == {
        "object_speed",
        "object_acceleration",
        "object_direction",
        "object_prediction",
        "ego_speed",
        "ego_acceleration",
        "ego_prediction",
    }
    again = micro_params.model_copy(
        update={
            "annotation": micro_params.annotation.model_copy(
                update={"out": str(tmp_path / "qa.json"), "stats": str(tmp_path / "stats.json"), "workers": 1}
            )
        }
    )
    pipeline.call("annotation", again, progress=False)
    assert (tmp_path / "qa.json").read_bytes() == open(micro_params.annotation.out, "rb").read()


def _broken_copy(micro_params, micro_world, tmp_path):
    copy = tmp_path / "prepared"
    shutil.copytree(micro_world, copy)
    params = micro_params.model_copy(
        update={
            "prepare": micro_params.prepare.model_copy(update={"out_dir": str(copy)}),
            "annotation": micro_params.annotation.model_copy(
                update={
                    "out": str(tmp_path / "out" / "qa.json"),
                    "stats": str(tmp_path / "out" / "stats.json"),
                    "workers": 1,
                }
            ),
        }
    )
    return copy, params


def test_missing_image_names_the_file(micro_params, micro_world, tmp_path):
    copy, params = _broken_copy(micro_params, micro_world, tmp_path)
    victims = sorted((copy / "nuscenes" / "samples" / "CAM_FRONT").iterdir())  # every front image: one is read
    for victim in victims:
        victim.unlink()
    with pytest.raises(InputError) as err:
        pipeline.call("annotation", params, progress=False)
    assert any(victim.name in err.value.render() for victim in victims)
    assert not (tmp_path / "out").exists()


def test_malformed_table_names_file_and_field(micro_params, micro_world, tmp_path):
    copy, params = _broken_copy(micro_params, micro_world, tmp_path)
    path = copy / "nuscenes" / "v1.0-synthetic" / "sample_annotation.json"
    records = json.loads(path.read_text())
    del records[7]["size"]
    path.write_text(json.dumps(records))
    with pytest.raises(InputError) as err:
        pipeline.call("annotation", params, progress=False)
    assert err.value.file.endswith("sample_annotation.json") and err.value.field == f"{records[7]['token']}.size"
    assert not (tmp_path / "out").exists()


def test_kinematics_units():
    rules = parse_params(default_params_dict()).annotation.model_copy(
        update={"accel_threshold": 0.3, "moving_speed": 0.3, "straight_deg": 30.0, "horizon_s": 0.5}
    )
    assert rules.prediction == "constant_acceleration"
    t = np.arange(5) * 0.5
    x = 2.0 * t + 0.5 * 1.0 * t**2  # v0 = 2 m/s, a = 1 m/s^2, straight along +x
    xy = np.stack([x, np.zeros_like(x)], 1)
    assert kinematics.average_speed(t, xy) == pytest.approx(3.0)
    assert kinematics.acceleration_status(t, xy, rules) == "accelerating"
    assert kinematics.acceleration_status(t, xy[::-1].copy() * 0 + xy[:1], rules) == "steady"
    assert np.allclose(kinematics.predict_position(t, xy, rules), [2.0 * 2.5 + 0.5 * 2.5**2, 0.0])
    cv = rules.model_copy(update={"prediction": "constant_velocity"})
    assert np.allclose(kinematics.predict_position(t, xy, cv), [x[-1] + (x[-1] - x[-2]), 0.0])
    crossing = np.stack([np.full(5, 10.0), 1.5 * t], 1)
    assert kinematics.relative_direction(t, crossing, rules) == "left"
    assert kinematics.relative_direction(t, crossing[:, ::-1] * [1, -1], rules) == "straight"
    assert kinematics.relative_direction(t, -crossing, rules) == "right"


def test_a_worker_that_dies_fails_the_stage_at_once(micro_params, micro_world, tmp_path, monkeypatch):
    """A killed worker process (out of memory, a crash in native code) fails the stage with one
    message and no output; multiprocessing.Pool would have waited for its result forever."""
    import os

    from tracklmm.annotation import generate
    from tracklmm.errors import StageFailure

    _, params = _broken_copy(micro_params, micro_world, tmp_path)
    params = params.model_copy(update={"annotation": params.annotation.model_copy(update={"workers": 2})})
    monkeypatch.setattr(generate, "annotate_scene", lambda *args: os._exit(9))  # the forked workers inherit it
    with pytest.raises(StageFailure) as err:
        pipeline.call("annotation", params, progress=False)
    assert "annotation worker process died" in str(err.value) and "annotation.workers: 1" in str(err.value)
    assert not (tmp_path / "out").exists()
