"""Generate the synthetic world and write it in the nuScenes v1.0 on-disk layout.

Deterministic by seed: each scene has its own random stream, tokens are hashes of (seed, table,
key), and files are written in a fixed order, so the same seed gives byte-identical output.
Layout under ``out_dir``::

    nuscenes/<version>/*.json (13 tables) + splits.json, samples/, sweeps/, maps/
    drivelm/drivelm_nus.json   DriveLM-format QAs about every key frame (image paths relative)
    truth.json                 simulator ground truth (scenarios, colours, kinematics)
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from PIL import Image
from tqdm import tqdm

from tracklmm.config import SyntheticWorld
from tracklmm.data.geometry import CAMERAS, LIDAR, LIDAR_ROTATION, LIDAR_TRANSLATION, RIG, Pose, camera_rotation, intrinsic, yaw_quaternion
from tracklmm.data.synthetic import drivelm_qa
from tracklmm.data.synthetic.motion import MOVING_SPEED, Trajectory, simulate
from tracklmm.data.synthetic.render import FrameRenderer, lidar_points, visibility_token
from tracklmm.data.synthetic.scenarios import COLOURS, EGO_SCENARIOS, ObjectPlan, ego_motion, plan_objects

KEYFRAME_DT = 0.5  # seconds between key frames (2 Hz)
FUTURE_S = 4.0  # simulated past the last key frame, for the prediction questions
BASE_TIMESTAMP_US = 1_533_151_603_547_590  # mid-2018, like nuScenes
LOCATIONS = ("singapore-onenorth", "boston-seaport", "singapore-queenstown", "singapore-hollandvillage")
SPLIT_NAMES = {"train": "synthetic_train", "val": "synthetic_val", "test": "synthetic_test"}

ATTRIBUTES = {
    "vehicle.moving": "Vehicle is moving.",
    "vehicle.stopped": "Vehicle, with a driver/rider in/on it, is currently stationary but has an intent to move.",
    "vehicle.parked": "Vehicle is stationary (usually for longer duration) with no immediate intent to move.",
    "cycle.with_rider": "There is a rider on the bicycle or motorcycle.",
    "cycle.without_rider": "There is NO rider on the bicycle or motorcycle.",
    "pedestrian.sitting_lying_down": "The human is sitting or lying down.",
    "pedestrian.standing": "The human is standing.",
    "pedestrian.moving": "The human is moving.",
}
VISIBILITY = {"1": ("v0-40", "visibility of whole object is between 0 and 40%"),
              "2": ("v40-60", "visibility of whole object is between 40 and 60%"),
              "3": ("v60-80", "visibility of whole object is between 60 and 80%"),
              "4": ("v80-100", "visibility of whole object is between 80 and 100%")}


class Tokens:
    """32-hex tokens that depend only on (seed, table, key)."""

    def __init__(self, seed: int):
        self.seed = seed

    def __call__(self, table: str, *key) -> str:
        text = "/".join([str(self.seed), table, *map(str, key)])
        return hashlib.md5(text.encode()).hexdigest()


@dataclass
class ObjectState:
    """One annotated object at one key frame, as the DriveLM generator needs it."""

    index: int
    plan: ObjectPlan
    instance_token: str
    center_ego: np.ndarray  # (3,) current ego frame
    velocity_ego: np.ndarray  # (2,)
    speed: float
    accel: float
    yaw_rate: float
    attribute: str | None
    future_ego: np.ndarray  # (F, 2) positions at t + 0.5 .. 3.0 s in the current ego frame
    future_yaw_change: float
    future_speed: float
    projections: dict[str, object] = field(default_factory=dict)  # camera -> render.Projection


@dataclass
class FrameTruth:
    scene_token: str
    sample_token: str
    frame_index: int
    ego_speed: float
    ego_accel: float
    ego_yaw_rate: float
    ego_future: np.ndarray  # (F, 2) ego positions at t + FUTURE_STEPS in the current ego frame
    ego_future_speed: np.ndarray  # (F,)
    ego_future_yaw: np.ndarray  # (F,) heading change since t, radians
    image_files: dict[str, str]
    objects: list[ObjectState]
    image_size: tuple[int, int]


FUTURE_STEPS = np.arange(1, 7) * 0.5


def _attribute(plan: ObjectPlan, speed: float) -> str | None:
    word = plan.cls.word
    if word in ("barrier", "traffic cone"):
        return None
    if word == "pedestrian":
        return "pedestrian.moving" if speed > MOVING_SPEED else "pedestrian.standing"
    if word in ("bicycle", "motorcycle"):
        return "cycle.without_rider" if plan.role == "parked" else "cycle.with_rider"
    if speed > MOVING_SPEED:
        return "vehicle.moving"
    return "vehicle.parked" if plan.role == "parked" else "vehicle.stopped"


class WorldWriter:
    def __init__(self, cfg: SyntheticWorld, seed: int, out_dir: Path):
        self.cfg, self.seed, self.out = cfg, seed, Path(out_dir)
        self.root = self.out / "nuscenes"
        self.token = Tokens(seed)
        self.tables: dict[str, list[dict]] = {name: [] for name in (
            "category", "attribute", "visibility", "instance", "sensor", "calibrated_sensor", "ego_pose",
            "log", "scene", "sample", "sample_data", "sample_annotation", "map")}
        self.renderer = FrameRenderer(cfg.image_width, cfg.image_height)
        self.drivelm: dict[str, dict] = {}
        self.truth: dict[str, dict] = {"scenes": {}, "instances": {}, "annotations": {}, "ego": {}}
        self.splits: dict[str, list[str]] = {name: [] for name in SPLIT_NAMES.values()}

    # ----------------------------------------------------------------------------- static tables
    def _static_tables(self) -> None:
        from tracklmm.data.synthetic.scenarios import CLASSES

        t = self.tables
        for cls in CLASSES.values():
            t["category"].append({"token": self.token("category", cls.category), "name": cls.category,
                                  "description": f"Synthetic {cls.word}."})
        for name, desc in ATTRIBUTES.items():
            t["attribute"].append({"token": self.token("attribute", name), "name": name, "description": desc})
        for token, (level, desc) in VISIBILITY.items():
            t["visibility"].append({"token": token, "level": level, "description": desc})
        for channel in (*CAMERAS, LIDAR):
            t["sensor"].append({"token": self.token("sensor", channel), "channel": channel,
                                "modality": "lidar" if channel == LIDAR else "camera"})
        for location in LOCATIONS:
            t["map"].append({"token": self.token("map", location), "log_tokens": [], "category": "semantic_prior",
                             "filename": f"maps/{self.token('map', location)}.png"})

    def _calibration(self, scene: int) -> dict[str, str]:
        tokens = {}
        for spec in RIG:
            token = self.token("calibrated_sensor", scene, spec.channel)
            K = intrinsic(spec, self.cfg.image_width, self.cfg.image_height)
            self.tables["calibrated_sensor"].append({
                "token": token, "sensor_token": self.token("sensor", spec.channel),
                "translation": list(spec.translation), "rotation": list(camera_rotation(spec).elements),
                "camera_intrinsic": K.tolist()})
            tokens[spec.channel] = token
        token = self.token("calibrated_sensor", scene, LIDAR)
        self.tables["calibrated_sensor"].append({
            "token": token, "sensor_token": self.token("sensor", LIDAR), "translation": list(LIDAR_TRANSLATION),
            "rotation": list(LIDAR_ROTATION.elements), "camera_intrinsic": []})
        tokens[LIDAR] = token
        return tokens

    # ---------------------------------------------------------------------------------- scenes
    def write(self, progress: bool = True) -> dict:
        self._static_tables()
        counts = self.cfg.scenes
        split_of = ["train"] * counts.train + ["val"] * counts.val + ["test"] * counts.test
        for scene_index in tqdm(range(len(split_of)), desc="synthetic scenes", disable=not progress):
            self._scene(scene_index, split_of[scene_index])
        self._write_files()
        return {"scenes": len(split_of), "samples": len(self.tables["sample"]),
                "annotations": len(self.tables["sample_annotation"]),
                "drivelm_frames": sum(len(s["key_frames"]) for s in self.drivelm.values())}

    def _scene(self, index: int, split: str) -> None:
        cfg, tok = self.cfg, self.token
        rng = np.random.default_rng([self.seed, index])
        scenario = EGO_SCENARIOS[(index + self.seed) % len(EGO_SCENARIOS)]
        n_keys = cfg.samples_per_scene
        span = (n_keys - 1) * KEYFRAME_DT
        duration = span + FUTURE_S
        ego_spec = ego_motion(scenario, rng, duration)
        ego = simulate(ego_spec, duration)
        plans = plan_objects(ego_spec, int(rng.integers(cfg.objects_per_scene.min, cfg.objects_per_scene.max + 1)),
                             rng, duration)
        trajectories = [simulate(plan.motion, duration) for plan in plans]

        # Place the scene's local frame in the world: not axis-aligned, away from the origin.
        origin = rng.uniform(300.0, 1800.0, size=2)
        heading = rng.uniform(0.0, 2 * np.pi)
        if abs((heading % (np.pi / 2)) - np.pi / 4) > np.pi / 4 - np.deg2rad(5):
            heading += np.deg2rad(10)
        c, s = np.cos(heading), np.sin(heading)
        to_global = np.array([[c, -s], [s, c]])

        scene_token = tok("scene", index)
        location = LOCATIONS[index % len(LOCATIONS)]
        start_us = BASE_TIMESTAMP_US + index * 60_000_000 + int(rng.integers(0, 1000)) * 1000
        vehicle = f"n{15 + index % 3:03d}"
        logfile = f"{vehicle}-2018-08-{1 + index % 28:02d}-10-{index % 60:02d}-00+0800"
        log_token = tok("log", index)
        self.tables["log"].append({"token": log_token, "logfile": logfile, "vehicle": vehicle,
                                   "date_captured": f"2018-08-{1 + index % 28:02d}", "location": location})
        next(m for m in self.tables["map"] if m["token"] == tok("map", location))["log_tokens"].append(log_token)
        calib = self._calibration(index)
        name = f"synth-{index:04d}"
        self.splits[SPLIT_NAMES[split]].append(name)
        self.truth["scenes"][scene_token] = {"name": name, "split": split, "ego_scenario": scenario}

        def ego_pose_at(t: float) -> Pose:
            st = ego.state([t])
            xy = to_global @ np.array([st["x"][0], st["y"][0]]) + origin
            return Pose.from_quaternion(yaw_quaternion(heading + st["yaw"][0]), [xy[0], xy[1], 0.0])

        def object_boxes(idx: list[int], t: float):
            states = [trajectories[i].state([t]) for i in idx]
            centers = np.array([[*(to_global @ np.array([st["x"][0], st["y"][0]]) + origin), plans[i].size[2] / 2]
                                for i, st in zip(idx, states)]).reshape(-1, 3)
            yaws = np.array([heading + st["yaw"][0] for st in states])
            sizes = np.array([plans[i].size for i in idx]).reshape(-1, 3)
            return centers, sizes, yaws, states

        key_times = np.arange(n_keys) * KEYFRAME_DT
        # An object is annotated over the contiguous span of key frames where it exists and lies
        # within range of the ego (gaps inside the span are filled, as nuScenes' tracks are).
        ego_xy = np.stack([ego.state(key_times)["x"], ego.state(key_times)["y"]], 1)
        spans = []
        for plan, traj in zip(plans, trajectories):
            st = traj.state(key_times)
            near = np.hypot(st["x"] - ego_xy[:, 0], st["y"] - ego_xy[:, 1]) <= cfg.annotation_range_m
            alive = (key_times >= plan.lifetime[0]) & (key_times <= plan.lifetime[1])
            hits = np.flatnonzero(near & alive)
            spans.append((int(hits[0]), int(hits[-1])) if len(hits) else None)

        sample_tokens = [tok("sample", index, k) for k in range(n_keys)]
        for k in range(n_keys):
            self.tables["sample"].append({
                "token": sample_tokens[k], "timestamp": start_us + int(round(key_times[k] * 1e6)),
                "prev": sample_tokens[k - 1] if k > 0 else "", "next": sample_tokens[k + 1] if k < n_keys - 1 else "",
                "scene_token": scene_token})
        self.tables["scene"].append({
            "token": scene_token, "log_token": log_token, "nbr_samples": n_keys, "first_sample_token": sample_tokens[0],
            "last_sample_token": sample_tokens[-1], "name": name,
            "description": f"Synthetic scene, ego {scenario.replace('_', ' ')}, {len(plans)} road users."})

        # Instances and their annotation chains.
        ann_tokens: dict[tuple[int, int], str] = {}
        for i, (plan, span) in enumerate(zip(plans, spans)):
            if span is None:
                continue
            inst = tok("instance", index, i)
            frames = list(range(span[0], span[1] + 1))
            for k in frames:
                ann_tokens[(i, k)] = tok("sample_annotation", index, i, k)
            self.tables["instance"].append({
                "token": inst, "category_token": tok("category", plan.cls.category), "nbr_annotations": len(frames),
                "first_annotation_token": ann_tokens[(i, frames[0])], "last_annotation_token": ann_tokens[(i, frames[-1])]})
            self.truth["instances"][inst] = {"category": plan.cls.category, "word": plan.cls.word, "colour": plan.colour,
                                             "rgb": list(COLOURS[plan.colour]), "role": plan.role, "size": list(plan.size)}

        scene_frames: list[FrameTruth] = []
        prev_sd = {ch: "" for ch in (*CAMERAS, LIDAR)}
        sd_records: dict[str, list[dict]] = {ch: [] for ch in (*CAMERAS, LIDAR)}
        for k in range(n_keys):
            t = key_times[k]
            ts = start_us + int(round(t * 1e6))
            # Lidar sweeps between the previous key frame and this one belong to this sample.
            if k > 0:
                for j in range(1, cfg.sweeps_per_sample + 1):
                    ts_sweep = start_us + int(round((key_times[k - 1] + j * KEYFRAME_DT / (cfg.sweeps_per_sample + 1)) * 1e6))
                    self._lidar_record(index, k, j, ts_sweep, (ts_sweep - start_us) / 1e6, sample_tokens[k], calib, logfile,
                                       ego_pose_at, object_boxes, spans, rng, sd_records, key_frame=False)
            present = [i for i, span in enumerate(spans) if span and span[0] <= k <= span[1]]
            pose = ego_pose_at(t)
            centers, sizes, yaws, states = object_boxes(present, t)
            counts = self._lidar_record(index, k, 0, ts, t, sample_tokens[k], calib, logfile, ego_pose_at,
                                        object_boxes, spans, rng, sd_records, key_frame=True)
            projections, images = self.renderer.render(pose, centers, sizes, yaws,
                                                       [COLOURS[plans[i].colour] for i in present], cfg.write_images)
            image_files = {}
            for cam_index, channel in enumerate(CAMERAS):
                filename = f"samples/{channel}/{logfile}__{channel}__{ts}.jpg"
                image_files[channel] = filename
                self._sample_data(index, k, channel, ts, sample_tokens[k], calib[channel], pose, filename, True,
                                  sd_records)
                if images[cam_index] is not None:
                    path = self.root / filename
                    path.parent.mkdir(parents=True, exist_ok=True)
                    images[cam_index].save(path, quality=cfg.jpeg_quality)

            ego_now = ego.state([t])
            ego_future = ego.state(t + FUTURE_STEPS)
            ego_xy_now = np.array([ego_now["x"][0], ego_now["y"][0]])
            yaw_now = ego_now["yaw"][0]
            rot_to_ego = np.array([[np.cos(yaw_now), np.sin(yaw_now)], [-np.sin(yaw_now), np.cos(yaw_now)]])
            objects = []
            for slot, i in enumerate(present):
                st = states[slot]
                token = ann_tokens[(i, k)]
                visible = sum(p[slot].visible_px for p in projections if slot in p)
                area = sum(p[slot].area_px for p in projections if slot in p)
                attribute = _attribute(plans[i], float(st["speed"][0]))
                span = spans[i]
                self.tables["sample_annotation"].append({
                    "token": token, "sample_token": sample_tokens[k], "instance_token": tok("instance", index, i),
                    "visibility_token": visibility_token(visible, area),
                    "attribute_tokens": [tok("attribute", attribute)] if attribute else [],
                    "translation": [round(float(v), 4) for v in centers[slot]],
                    "size": list(plans[i].size), "rotation": list(yaw_quaternion(yaws[slot]).elements),
                    "prev": ann_tokens[(i, k - 1)] if k > span[0] else "",
                    "next": ann_tokens[(i, k + 1)] if k < span[1] else "",
                    "num_lidar_pts": int(counts[slot]), "num_radar_pts": 0})
                vel_global = to_global @ np.array([st["vx"][0], st["vy"][0]])
                self.truth["annotations"][token] = {
                    "speed": round(float(st["speed"][0]), 4), "accel": round(float(st["accel"][0]), 4),
                    "yaw_rate": round(float(st["yaw_rate"][0]), 4),
                    "velocity": [round(float(vel_global[0]), 4), round(float(vel_global[1]), 4)],
                    "visible_fraction": round(visible / area, 4) if area > 0 else 0.0}
                fut = trajectories[i].state(t + FUTURE_STEPS)
                fut_xy = (np.stack([fut["x"], fut["y"]], 1) - ego_xy_now) @ rot_to_ego.T
                obj_xy = (np.array([st["x"][0], st["y"][0]]) - ego_xy_now) @ rot_to_ego.T
                objects.append(ObjectState(
                    index=i, plan=plans[i], instance_token=tok("instance", index, i),
                    center_ego=np.array([obj_xy[0], obj_xy[1], plans[i].size[2] / 2]),
                    velocity_ego=rot_to_ego @ np.array([st["vx"][0], st["vy"][0]]),
                    speed=float(st["speed"][0]), accel=float(st["accel"][0]), yaw_rate=float(st["yaw_rate"][0]),
                    attribute=attribute, future_ego=fut_xy,
                    future_yaw_change=float(fut["yaw"][-1] - st["yaw"][0]), future_speed=float(fut["speed"][-1]),
                    projections={CAMERAS[c]: p[slot] for c, p in enumerate(projections) if slot in p}))
            self.truth["ego"][sample_tokens[k]] = {"speed": round(float(ego_now["speed"][0]), 4),
                                                   "accel": round(float(ego_now["accel"][0]), 4),
                                                   "yaw_rate": round(float(ego_now["yaw_rate"][0]), 4)}
            scene_frames.append(FrameTruth(
                scene_token=scene_token, sample_token=sample_tokens[k], frame_index=k,
                ego_speed=float(ego_now["speed"][0]), ego_accel=float(ego_now["accel"][0]),
                ego_yaw_rate=float(ego_now["yaw_rate"][0]),
                ego_future=(np.stack([ego_future["x"], ego_future["y"]], 1) - ego_xy_now) @ rot_to_ego.T,
                ego_future_speed=ego_future["speed"], ego_future_yaw=ego_future["yaw"] - yaw_now,
                image_files=image_files, objects=objects, image_size=(cfg.image_width, cfg.image_height)))

        for channel, records in sd_records.items():
            for j, rec in enumerate(records):
                rec["prev"] = records[j - 1]["token"] if j > 0 else ""
                rec["next"] = records[j + 1]["token"] if j < len(records) - 1 else ""
            self.tables["sample_data"].extend(records)
        self.drivelm[scene_token] = drivelm_qa.scene_entry(scenario, scene_frames, rng)

    def _sample_data(self, scene, k, channel, ts, sample_token, calib_token, pose, filename, key_frame, sd_records,
                     sweep=0) -> None:
        token = self.token("sample_data", scene, k, channel, sweep)
        pose_token = self.token("ego_pose", scene, k, channel, sweep)
        self.tables["ego_pose"].append({"token": pose_token, "timestamp": ts,
                                        "rotation": [round(float(v), 8) for v in pose.quaternion.elements],
                                        "translation": [round(float(v), 4) for v in pose.translation]})
        is_camera = channel != LIDAR
        sd_records[channel].append({
            "token": token, "sample_token": sample_token, "ego_pose_token": pose_token,
            "calibrated_sensor_token": calib_token, "timestamp": ts, "fileformat": "jpg" if is_camera else "pcd",
            "is_key_frame": key_frame, "height": self.cfg.image_height if is_camera else 0,
            "width": self.cfg.image_width if is_camera else 0, "filename": filename, "prev": "", "next": ""})

    def _lidar_record(self, scene, k, sweep, ts, t, sample_token, calib, logfile, ego_pose_at, object_boxes, spans, rng,
                      sd_records, key_frame) -> np.ndarray:
        folder = "samples" if key_frame else "sweeps"
        filename = f"{folder}/{LIDAR}/{logfile}__{LIDAR}__{ts}.pcd.bin"
        pose = ego_pose_at(t)
        self._sample_data(scene, k, LIDAR, ts, sample_token, calib[LIDAR], pose, filename, key_frame, sd_records, sweep)
        # Key frames: the annotated objects, in annotation order; sweeps: the same set of objects.
        present = [i for i, span in enumerate(spans) if span and span[0] <= k <= span[1]]
        centers, sizes, yaws, _ = object_boxes(present, t)
        sensor_global = Pose(pose.rotation @ LIDAR_ROTATION.rotation_matrix,
                             pose.apply(np.array(LIDAR_TRANSLATION)[None])[0])
        points, counts = lidar_points(sensor_global, centers, sizes, yaws, rng)
        if self.cfg.write_lidar:
            path = self.root / filename
            path.parent.mkdir(parents=True, exist_ok=True)
            points.tofile(path)
        return counts

    # ---------------------------------------------------------------------------------- output
    def _write_files(self) -> None:
        table_dir = self.root / self.cfg.version
        table_dir.mkdir(parents=True, exist_ok=True)
        for name, records in self.tables.items():
            (table_dir / f"{name}.json").write_text(json.dumps(records, indent=0), encoding="utf-8")
        (table_dir / "splits.json").write_text(json.dumps(self.splits, indent=1), encoding="utf-8")
        map_dir = self.root / "maps"
        map_dir.mkdir(parents=True, exist_ok=True)
        for record in self.tables["map"]:
            Image.new("L", (64, 64), 255).save(self.root / record["filename"])
        (self.out / "drivelm").mkdir(parents=True, exist_ok=True)
        (self.out / "drivelm" / "drivelm_nus.json").write_text(json.dumps(self.drivelm, indent=1), encoding="utf-8")
        (self.out / "truth.json").write_text(json.dumps(self.truth), encoding="utf-8")


def generate_world(cfg: SyntheticWorld, seed: int, out_dir: Path, progress: bool = True) -> dict:
    """Write the world under out_dir (which the caller makes atomic) and return its counts."""
    return WorldWriter(cfg, seed, out_dir).write(progress)
