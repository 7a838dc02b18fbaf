"""The synthetic world read back through the real nuScenes devkit."""

from __future__ import annotations

import json

import numpy as np
import pytest
from nuscenes.utils.geometry_utils import BoxVisibility, view_points
from PIL import Image
from pyquaternion import Quaternion

from tracklmm.data.geometry import CAMERAS, image_polygon, matmul, polygon_area, rotation_matrix
from tracklmm.synthetic.scenarios import EGO_SCENARIOS


def test_image_polygon_is_the_hull_clipped_to_the_image():
    # a 200 x 100 box's corners (and an interior point the hull drops), its left half off the image
    inside = image_polygon(np.array([[-100, 10], [100, 10], [100, 110], [-100, 110], [0, 50]]), 1600, 900)
    assert polygon_area(inside) == pytest.approx(100 * 100)
    assert inside[:, 0].min() == 0.0 and len(inside) == 4
    assert image_polygon(np.array([[-50, -50], [-10, -50], [-10, -10]]), 1600, 900).shape == (0, 2)  # all outside
    assert polygon_area(image_polygon(np.array([[1, 1], [2, 2], [3, 3]]), 1600, 900)) == 0.0  # collinear


def test_matmul_and_rotation_matrix_are_the_machine_independent_arithmetic():
    """What decides the world's bytes: numpy's products within rounding, and exactly the
    index-order sum of products (scalar IEEE arithmetic, the same bits on every CPU)."""
    rng = np.random.default_rng(3)
    points, matrix = rng.normal(size=(50, 3)), rng.normal(size=(3, 4))
    product = matmul(points, matrix)
    assert np.allclose(product, points @ matrix, rtol=0, atol=1e-12)
    x = points[7]
    assert product[7, 2] == (x[0] * matrix[0, 2] + x[1] * matrix[1, 2]) + x[2] * matrix[2, 2]
    for _ in range(20):
        q = Quaternion(rng.normal(size=4))  # not unit: normalised as pyquaternion does
        assert np.allclose(rotation_matrix(q), q.rotation_matrix, rtol=0, atol=1e-14)
        assert np.array_equal(rotation_matrix(q), rotation_matrix(list(q.elements)))
    assert np.allclose(rotation_matrix(q) @ rotation_matrix(q).T, np.eye(3), atol=1e-14)


def test_devkit_indexes_all_tables(micro_nusc, micro_index):
    nusc = micro_nusc
    assert len(nusc.scene) == 7 and len(nusc.sample) == 7 * 12  # train 3, val 2, test 1, base 1
    assert micro_index["counts"]["sample_annotations"] == len(nusc.sample_annotation) > 200
    for sample in nusc.sample:
        assert set(sample["data"]) == {*CAMERAS, "LIDAR_TOP"}
        lidar = nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
        assert lidar["timestamp"] == sample["timestamp"] and lidar["is_key_frame"]
    times = [s["timestamp"] for s in nusc.sample if s["scene_token"] == nusc.scene[0]["token"]]
    assert set(np.diff(sorted(times))) == {500_000}
    sweeps = [sd for sd in nusc.sample_data if not sd["is_key_frame"]]
    assert sweeps and all(sd["filename"].startswith("sweeps/LIDAR_TOP/") for sd in sweeps)
    # A sweep belongs to the next key frame's sample and sits before it in time.
    for sd in sweeps[:20]:
        assert sd["timestamp"] < nusc.get("sample", sd["sample_token"])["timestamp"]
    # Headings are not axis-aligned.
    yaws = [
        Quaternion(
            nusc.get("ego_pose", nusc.get("sample_data", s["data"]["LIDAR_TOP"])["ego_pose_token"])["rotation"]
        ).yaw_pitch_roll[0]
        for s in nusc.sample
    ]
    assert all(abs(np.degrees(y) % 90.0 - 45.0) < 44.0 for y in yaws[::12])


def test_lidar_points_fill_boxes(micro_nusc):
    from nuscenes.utils.data_classes import LidarPointCloud
    from nuscenes.utils.geometry_utils import points_in_box

    nusc = micro_nusc
    sample = nusc.sample[5]
    path, boxes, _ = nusc.get_sample_data(sample["data"]["LIDAR_TOP"])
    cloud = LidarPointCloud.from_file(path)
    for box in boxes:
        ann = nusc.get("sample_annotation", box.token)
        inside = int(points_in_box(box, cloud.points[:3], wlh_factor=1.0).sum())
        assert inside >= ann["num_lidar_pts"]  # ground points may fall into a box too, never fewer
    assert (
        sum(nusc.get("sample_annotation", t)["num_lidar_pts"] > 0 for t in sample["anns"]) >= len(sample["anns"]) // 2
    )


def test_box_projections_land_on_painted_boxes(micro_nusc, micro_truth):
    nusc = micro_nusc
    checked, hits = 0, 0
    for sample in nusc.sample[::3]:
        for camera in CAMERAS:
            path, boxes, K = nusc.get_sample_data(sample["data"][camera], box_vis_level=BoxVisibility.ALL)
            image = np.asarray(Image.open(path).convert("RGB")).astype(int)
            for box in boxes:
                truth = micro_truth["annotations"][box.token]
                if truth["visible_fraction"] < 0.97:
                    continue  # partly hidden somewhere: its centre pixel may show the occluder
                corners = view_points(box.corners(), K, normalize=True)[:2]
                u, v = corners.mean(axis=1).astype(int)
                rgb = micro_truth["instances"][nusc.get("sample_annotation", box.token)["instance_token"]]["rgb"]
                checked += 1
                hits += int(np.abs(image[v, u] - rgb).max() < 40)
    assert checked > 30
    assert hits / checked > 0.95


def test_box_velocity_matches_simulation(micro_nusc, micro_truth):
    nusc = micro_nusc
    errors = []
    for ann in nusc.sample_annotation:
        if not ann["prev"] or not ann["next"]:
            continue  # the devkit's one-sided difference at track ends lags by a*dt/2
        velocity = nusc.box_velocity(ann["token"])[:2]
        errors.append(np.abs(velocity - micro_truth["annotations"][ann["token"]]["velocity"]).max())
    assert len(errors) > 100
    # The devkit differences positions 0.5 s either side; where a weaving lane user reverses its
    # steering, that chord leaves the instantaneous velocity by up to ~v * w * 0.5 s / 7 (0.16 m/s at
    # 14 m/s and 0.16 rad/s).
    assert np.median(errors) < 0.02 and np.percentile(errors, 99) < 0.2 and max(errors) < 0.4


def _ego_track(nusc, scene):
    token, track = scene["first_sample_token"], []
    while token:
        sample = nusc.get("sample", token)
        pose = nusc.get("ego_pose", nusc.get("sample_data", sample["data"]["LIDAR_TOP"])["ego_pose_token"])
        track.append(
            (sample["timestamp"] / 1e6, *pose["translation"][:2], Quaternion(pose["rotation"]).yaw_pitch_roll[0])
        )
        token = sample["next"]
    return np.array(track)


def test_ego_motion_recomputed_from_poses_matches_scenario(micro_nusc, micro_truth):
    nusc = micro_nusc
    seen = set()
    for scene in nusc.scene:
        scenario = micro_truth["scenes"][scene["token"]]["ego_scenario"]
        seen.add(scenario)
        track = _ego_track(nusc, scene)
        t, xy, yaw = track[:, 0], track[:, 1:3], np.unwrap(track[:, 3])
        speed = np.linalg.norm(np.gradient(xy, t, axis=0), axis=1)
        interior = slice(1, -1)
        samples = [s for s in nusc.sample if s["scene_token"] == scene["token"]]
        samples.sort(key=lambda s: s["timestamp"])
        truth_speed = np.array([micro_truth["ego"][s["token"]]["speed"] for s in samples])
        assert np.abs(speed[interior] - truth_speed[interior]).max() < 0.1
        accel = np.polyfit(t - t[0], speed, 1)[0]
        heading_change = np.degrees(yaw[-1] - yaw[0])
        if scenario == "accelerating":
            assert accel > 0.7
        elif scenario == "decelerating":
            assert accel < -0.7
        elif scenario == "steady":
            assert abs(accel) < 0.05 and speed.min() > 6.5
        elif scenario == "stopped":
            assert speed.max() < 0.05
        elif scenario == "turn_left":
            assert heading_change > 25.0
        elif scenario == "turn_right":
            assert heading_change < -25.0
        if scenario not in ("turn_left", "turn_right"):
            assert abs(heading_change) < 1.0
    assert seen == set(EGO_SCENARIOS)


def test_attributes_and_visibility_follow_motion(micro_nusc, micro_truth):
    nusc = micro_nusc
    for ann in nusc.sample_annotation:
        speed = micro_truth["annotations"][ann["token"]]["speed"]
        names = [nusc.get("attribute", t)["name"] for t in ann["attribute_tokens"]]
        if "vehicle.moving" in names or "pedestrian.moving" in names:
            assert speed > 0.3
        if any(n in names for n in ("vehicle.parked", "vehicle.stopped", "pedestrian.standing")):
            assert speed <= 0.3
        assert ann["visibility_token"] in {"1", "2", "3", "4"}
    levels = {ann["visibility_token"] for ann in nusc.sample_annotation}
    assert {"1", "4"} <= levels  # both hidden and fully visible objects occur


def test_detection_eval_on_gt_as_detections(micro_nusc, micro_index, tmp_path):
    """The devkit's own detection evaluation scores ground truth, submitted as detections, ~1 mAP."""
    from nuscenes.eval.common.config import config_factory
    from nuscenes.eval.detection.evaluate import DetectionEval
    from nuscenes.eval.detection.utils import category_to_detection_name

    nusc = micro_nusc
    val_tokens = set(micro_index["splits"]["val"]["scene_tokens"])
    results = {}
    for sample in nusc.sample:
        if sample["scene_token"] not in val_tokens:
            continue
        boxes = []
        for token in sample["anns"]:
            ann = nusc.get("sample_annotation", token)
            name = category_to_detection_name(ann["category_name"])
            if name is None or ann["num_lidar_pts"] + ann["num_radar_pts"] == 0:
                continue  # the evaluator drops GT boxes without points; a detection there is a false positive
            velocity = np.nan_to_num(nusc.box_velocity(token)[:2]).tolist()
            attrs = [nusc.get("attribute", t)["name"] for t in ann["attribute_tokens"]]
            boxes.append(
                {
                    "sample_token": sample["token"],
                    "translation": ann["translation"],
                    "size": ann["size"],
                    "rotation": ann["rotation"],
                    "velocity": velocity,
                    "detection_name": name,
                    "detection_score": 0.9,
                    "attribute_name": attrs[0] if attrs else "",
                }
            )
        results[sample["token"]] = boxes
    path = tmp_path / "gt_as_detections.json"
    meta = {"use_camera": False, "use_lidar": True, "use_radar": False, "use_map": False, "use_external": False}
    path.write_text(json.dumps({"meta": meta, "results": results}))
    evaluator = DetectionEval(
        nusc,
        config_factory("detection_cvpr_2019"),
        str(path),
        eval_set=micro_index["splits"]["val"]["devkit_split"],
        output_dir=str(tmp_path / "eval"),
        verbose=False,
    )
    metrics, _ = evaluator.evaluate()
    summary = metrics.serialize()
    # The devkit gives AP 0 to a class with no ground truth in the split, so average the rest.
    present = {b.detection_name for b in evaluator.gt_boxes.all}
    aps = {name: float(np.mean(list(summary["label_aps"][name].values()))) for name in present}
    assert len(present) >= 4 and min(aps.values()) > 0.9, aps
    assert np.mean(list(aps.values())) > 0.95
    assert all(summary["label_tp_errors"][name]["trans_err"] < 0.01 for name in present)


def test_scenarios_cover_every_road_user_role(micro_nusc, micro_truth):
    from tracklmm.synthetic.scenarios import ROLE_WEIGHTS, ROLES

    seen = {i["role"] for i in micro_truth["instances"].values()}
    common = {role for role, weight in zip(ROLES, ROLE_WEIGHTS) if weight >= 1.0}  # rarer ones may miss a micro world
    assert common <= seen <= set(ROLES) and "lane" in seen
    assert len({i["colour"] for i in micro_truth["instances"].values()}) >= 6
    appear = leave = 0
    for instance in micro_nusc.instance:
        first = micro_nusc.get("sample_annotation", instance["first_annotation_token"])
        last = micro_nusc.get("sample_annotation", instance["last_annotation_token"])
        appear += bool(micro_nusc.get("sample", first["sample_token"])["prev"])
        leave += bool(micro_nusc.get("sample", last["sample_token"])["next"])
    assert appear > 0 and leave > 0


def test_background_jpeg_writer_writes_what_pil_writes_and_surfaces_errors(tmp_path):
    """The world's JPEGs are encoded on a thread: the bytes are PIL's own, and a failed write
    is raised to the generator (here: a missing directory), not lost in the thread."""
    from tracklmm.synthetic.world import _JpegWriter

    image = Image.fromarray((np.arange(48 * 64 * 3) % 251).astype(np.uint8).reshape(48, 64, 3))
    writer = _JpegWriter(quality=90, backlog=1)
    for i in range(3):
        writer.save(image, tmp_path / f"{i}.jpg")
    writer.close()
    image.save(tmp_path / "direct.jpg", quality=90)
    assert all((tmp_path / f"{i}.jpg").read_bytes() == (tmp_path / "direct.jpg").read_bytes() for i in range(3))

    writer = _JpegWriter(quality=90)
    writer.save(image, tmp_path / "missing" / "x.jpg")
    with pytest.raises(FileNotFoundError):
        writer.close()
