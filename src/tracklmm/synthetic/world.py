"""Write synthetic scenes in the nuScenes v1.0 on-disk layout.

Deterministic by seed: each scene has its own random stream, tokens are hashes of (seed, table,
key), and files are written in a fixed order, so the same seed gives byte-identical output.
Layout under ``out_dir``::

    nuscenes/<version>/*.json (13 tables) + splits.json, samples/, sweeps/, maps/
    drivelm/drivelm_nus.json   DriveLM-format QAs about the key frames (image paths relative)
    truth.json                 simulator ground truth (scenarios, colours, kinematics)
"""

from __future__ import annotations

import hashlib
import json
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from PIL import Image
from pyquaternion import Quaternion
from tqdm import tqdm

from tracklmm.config import SyntheticWorld
from tracklmm.data.geometry import (
    CAMERAS,
    LIDAR,
    LIDAR_ROTATION,
    LIDAR_TRANSLATION,
    RIG,
    Pose,
    camera_rotation,
    intrinsic,
    matmul,
    rotation_matrix,
    yaw_quaternion,
)
from tracklmm.synthetic import drivelm_qa
from tracklmm.synthetic.motion import MOVING_SPEED
from tracklmm.synthetic.render import FrameRenderer, lidar_points, visibility_token
from tracklmm.synthetic.scenarios import CLASSES, COLOURS, ObjectPlan
from tracklmm.synthetic.simulation import FUTURE_STEPS, KEYFRAME_DT, SceneSimulation

BASE_TIMESTAMP_US = 1_533_151_603_547_590  # mid-2018, like nuScenes
LOCATIONS = ("singapore-onenorth", "boston-seaport", "singapore-queenstown", "singapore-hollandvillage")
SPLIT_NAMES = {"train": "synthetic_train", "val": "synthetic_val", "test": "synthetic_test", "base": "synthetic_base"}
TABLES = (
    "category",
    "attribute",
    "visibility",
    "instance",
    "sensor",
    "calibrated_sensor",
    "ego_pose",
    "log",
    "scene",
    "sample",
    "sample_data",
    "sample_annotation",
    "map",
)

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
VISIBILITY = {
    "1": ("v0-40", "visibility of whole object is between 0 and 40%"),
    "2": ("v40-60", "visibility of whole object is between 40 and 60%"),
    "3": ("v60-80", "visibility of whole object is between 60 and 80%"),
    "4": ("v80-100", "visibility of whole object is between 80 and 100%"),
}


def token(seed: int, table: str, *key) -> str:
    """A 32-hex token that depends only on (seed, table, key)."""
    return hashlib.md5("/".join([str(seed), table, *map(str, key)]).encode()).hexdigest()


def quaternion_record(quaternion: Quaternion) -> list[float]:
    """A rotation as a table writes it, rounded to 1e-8: its elements come from libm's sin / cos /
    sqrt, whose last bit differs between the FMA and the plain variant glibc picks per CPU."""
    return [round(float(v), 8) for v in quaternion.elements]


@dataclass
class ObjectState:
    """One annotated object at one key frame, as the DriveLM generator needs it (ego frame)."""

    index: int
    plan: ObjectPlan
    center_ego: np.ndarray  # (3,)
    velocity_ego: np.ndarray  # (2,)
    speed: float
    accel: float
    yaw_rate: float
    future_ego: np.ndarray  # (F, 2) positions at t + FUTURE_STEPS
    future_yaw_change: float  # radians, over the FUTURE_STEPS horizon
    future_speed: float  # at the end of the horizon
    projections: dict = field(default_factory=dict)  # camera -> render.Projection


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


def attribute_of(plan: ObjectPlan, speed: float) -> str | None:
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


@dataclass
class _Scene:
    """What the record writers of one scene share."""

    sim: SceneSimulation
    token: str
    logfile: str
    start_us: int
    calibration: dict[str, str]
    sample_tokens: list[str]
    rng: np.random.Generator
    sample_data: dict[str, list[dict]]  # per channel, in time order; prev / next filled at the end

    def timestamp(self, t: float) -> int:
        return self.start_us + int(round(t * 1e6))


class _JpegWriter:
    """Encodes the camera images on one background thread (PIL lets go of the GIL while it
    encodes), so painting the next frame overlaps writing this one; at most ``backlog`` painted
    images wait in memory. An encoding error surfaces at the next save or at close."""

    def __init__(self, quality: int, backlog: int = 12):
        self.quality, self.backlog = quality, backlog
        self.pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="jpeg")
        self.pending: deque = deque()

    def save(self, image: Image.Image, path: Path) -> None:
        self.pending.append(self.pool.submit(image.save, path, quality=self.quality))
        while len(self.pending) > self.backlog:
            self.pending.popleft().result()

    def close(self) -> None:
        try:
            while self.pending:
                self.pending.popleft().result()
        finally:
            self.pool.shutdown(cancel_futures=True)


class WorldWriter:
    """``scene_names`` (by index) replaces the synth-NNNN names, ``splits_file`` False leaves out
    the custom splits.json: a world named and split like v1.0-trainval (the rehearsal's)."""

    def __init__(
        self,
        cfg: SyntheticWorld,
        seed: int,
        out_dir: Path,
        *,
        scene_names: list[str] | None = None,
        splits_file: bool = True,
    ):
        self.cfg, self.seed, self.out = cfg, seed, Path(out_dir)
        self.scene_names, self.splits_file = scene_names, splits_file
        self.root = self.out / "nuscenes"
        self.tables: dict[str, list[dict]] = {name: [] for name in TABLES}
        self.renderer = FrameRenderer(cfg.image_width, cfg.image_height)
        self.drivelm: dict[str, dict] = {}
        self.truth: dict[str, dict] = {"scenes": {}, "instances": {}, "annotations": {}, "ego": {}}
        self.splits: dict[str, list[str]] = {name: [] for name in SPLIT_NAMES.values()}

    def token(self, table: str, *key) -> str:
        return token(self.seed, table, *key)

    def write(self, progress: bool = True) -> dict:
        self._static_tables()
        counts = self.cfg.scenes
        # base scenes last: adding them leaves the train / val / test scenes as they were
        split_of = ["train"] * counts.train + ["val"] * counts.val + ["test"] * counts.test + ["base"] * counts.base
        self.jpeg = _JpegWriter(self.cfg.jpeg_quality)
        try:
            for index in tqdm(
                range(len(split_of)), desc="synthetic scenes", disable=None if progress else True
            ):  # None: bars only on a terminal
                self._scene(index, split_of[index])
        finally:
            self.jpeg.close()
        self._write_files()
        return {
            "scenes": len(split_of),
            "samples": len(self.tables["sample"]),
            "annotations": len(self.tables["sample_annotation"]),
            "drivelm_frames": sum(len(s["key_frames"]) for s in self.drivelm.values()),
        }

    # ------------------------------------------------------------------------ fixed records
    def _static_tables(self) -> None:
        t = self.tables
        for cls in CLASSES.values():
            t["category"].append(
                {
                    "token": self.token("category", cls.category),
                    "name": cls.category,
                    "description": f"Synthetic {cls.word}.",
                }
            )
        for name, desc in ATTRIBUTES.items():
            t["attribute"].append({"token": self.token("attribute", name), "name": name, "description": desc})
        for vis_token, (level, desc) in VISIBILITY.items():
            t["visibility"].append({"token": vis_token, "level": level, "description": desc})
        for channel in (*CAMERAS, LIDAR):
            t["sensor"].append(
                {
                    "token": self.token("sensor", channel),
                    "channel": channel,
                    "modality": "lidar" if channel == LIDAR else "camera",
                }
            )
        for location in LOCATIONS:
            map_token = self.token("map", location)
            t["map"].append(
                {
                    "token": map_token,
                    "log_tokens": [],
                    "category": "semantic_prior",
                    "filename": f"maps/{map_token}.png",
                }
            )

    def _calibration(self, scene: int) -> dict[str, str]:
        tokens = {}
        for spec in RIG:
            tokens[spec.channel] = self.token("calibrated_sensor", scene, spec.channel)
            self.tables["calibrated_sensor"].append(
                {
                    "token": tokens[spec.channel],
                    "sensor_token": self.token("sensor", spec.channel),
                    "translation": list(spec.translation),
                    "rotation": quaternion_record(camera_rotation(spec)),
                    "camera_intrinsic": intrinsic(spec, self.cfg.image_width, self.cfg.image_height).tolist(),
                }
            )
        tokens[LIDAR] = self.token("calibrated_sensor", scene, LIDAR)
        self.tables["calibrated_sensor"].append(
            {
                "token": tokens[LIDAR],
                "sensor_token": self.token("sensor", LIDAR),
                "translation": list(LIDAR_TRANSLATION),
                "rotation": quaternion_record(LIDAR_ROTATION),
                "camera_intrinsic": [],
            }
        )
        return tokens

    # ------------------------------------------------------------------------------ scenes
    def _scene(self, index: int, split: str) -> None:
        rng = np.random.default_rng([self.seed, index])
        sim = SceneSimulation.run(index, self.cfg, self.seed, rng)
        scene_token = self.token("scene", index)
        location = LOCATIONS[index % len(LOCATIONS)]
        start_us = BASE_TIMESTAMP_US + index * 60_000_000 + int(rng.integers(0, 1000)) * 1000
        day = f"2018-08-{1 + index % 28:02d}"
        vehicle = f"n{15 + index % 3:03d}"
        logfile = f"{vehicle}-{day}-10-{index % 60:02d}-00+0800"
        log_token = self.token("log", index)
        self.tables["log"].append(
            {"token": log_token, "logfile": logfile, "vehicle": vehicle, "date_captured": day, "location": location}
        )
        next(m for m in self.tables["map"] if m["token"] == self.token("map", location))["log_tokens"].append(log_token)
        name = self.scene_names[index] if self.scene_names else f"synth-{index:04d}"
        self.splits[SPLIT_NAMES[split]].append(name)
        self.truth["scenes"][scene_token] = {"name": name, "split": split, "ego_scenario": sim.scenario}
        n_keys = len(sim.key_times)
        scene = _Scene(
            sim,
            scene_token,
            logfile,
            start_us,
            self._calibration(index),
            [self.token("sample", index, k) for k in range(n_keys)],
            rng,
            {channel: [] for channel in (*CAMERAS, LIDAR)},
        )

        for k, sample_token in enumerate(scene.sample_tokens):
            self.tables["sample"].append(
                {
                    "token": sample_token,
                    "timestamp": scene.timestamp(sim.key_times[k]),
                    "prev": scene.sample_tokens[k - 1] if k > 0 else "",
                    "next": scene.sample_tokens[k + 1] if k < n_keys - 1 else "",
                    "scene_token": scene_token,
                }
            )
        self.tables["scene"].append(
            {
                "token": scene_token,
                "log_token": log_token,
                "nbr_samples": n_keys,
                "first_sample_token": scene.sample_tokens[0],
                "last_sample_token": scene.sample_tokens[-1],
                "name": name,
                "description": f"Synthetic scene, ego {sim.scenario.replace('_', ' ')}, {len(sim.plans)} road users.",
            }
        )
        for i, (plan, span) in enumerate(zip(sim.plans, sim.spans)):
            if span is None:
                continue
            instance = self.token("instance", index, i)
            self.tables["instance"].append(
                {
                    "token": instance,
                    "category_token": self.token("category", plan.cls.category),
                    "nbr_annotations": span[1] - span[0] + 1,
                    "first_annotation_token": self.token("sample_annotation", index, i, span[0]),
                    "last_annotation_token": self.token("sample_annotation", index, i, span[1]),
                }
            )
            self.truth["instances"][instance] = {
                "category": plan.cls.category,
                "word": plan.cls.word,
                "colour": plan.colour,
                "rgb": list(COLOURS[plan.colour]),
                "role": plan.role,
                "size": list(plan.size),
            }

        frames = [self._key_frame(scene, k) for k in range(n_keys)]
        for records in scene.sample_data.values():
            for j, record in enumerate(records):
                record["prev"] = records[j - 1]["token"] if j > 0 else ""
                record["next"] = records[j + 1]["token"] if j < len(records) - 1 else ""
            self.tables["sample_data"].extend(records)
        self.drivelm[scene_token] = drivelm_qa.scene_entry(sim.scenario, frames, rng)

    def _key_frame(self, scene: _Scene, k: int) -> FrameTruth:
        sim, cfg, index = scene.sim, self.cfg, scene.sim.index
        t = float(sim.key_times[k])
        ts = scene.timestamp(t)
        sample_token = scene.sample_tokens[k]
        if k > 0:  # the sweeps between the previous key frame and this one belong to this sample
            for j in range(1, cfg.sweeps_per_sample + 1):
                t_sweep = float(sim.key_times[k - 1]) + j * KEYFRAME_DT / (cfg.sweeps_per_sample + 1)
                self._lidar(scene, k, j, t_sweep, key_frame=False)
        present = sim.present(k)
        pose = sim.ego_pose(t)
        centers, sizes, yaws, states = sim.boxes(present, t)
        counts = self._lidar(scene, k, 0, t, key_frame=True, boxes=(centers, sizes, yaws))
        projections, images = self.renderer.render(
            pose, centers, sizes, yaws, [COLOURS[sim.plans[i].colour] for i in present], cfg.write_images
        )
        image_files = {}
        for channel, image in zip(CAMERAS, images):
            image_files[channel] = f"samples/{channel}/{scene.logfile}__{channel}__{ts}.jpg"
            self._sample_data(scene, k, channel, 0, ts, pose, image_files[channel], key_frame=True)
            if image is not None:
                path = self.root / image_files[channel]
                path.parent.mkdir(parents=True, exist_ok=True)
                self.jpeg.save(image, path)

        ego_xy, to_ego = sim.ego_frame(t)
        ego_now, ego_future = sim.ego.state([t]), sim.ego.state(t + FUTURE_STEPS)
        objects = []
        for slot, i in enumerate(present):
            plan, st, span = sim.plans[i], states[slot], sim.spans[i]
            ann_token = self.token("sample_annotation", index, i, k)
            visible = sum(p[slot].visible_px for p in projections if slot in p)
            area = sum(p[slot].area_px for p in projections if slot in p)
            attribute = attribute_of(plan, float(st["speed"][0]))
            self.tables["sample_annotation"].append(
                {
                    "token": ann_token,
                    "sample_token": sample_token,
                    "instance_token": self.token("instance", index, i),
                    "visibility_token": visibility_token(visible, area),
                    "attribute_tokens": [self.token("attribute", attribute)] if attribute else [],
                    "translation": [round(float(v), 4) for v in centers[slot]],
                    "size": list(plan.size),
                    "rotation": quaternion_record(yaw_quaternion(yaws[slot])),
                    "prev": self.token("sample_annotation", index, i, k - 1) if k > span[0] else "",
                    "next": self.token("sample_annotation", index, i, k + 1) if k < span[1] else "",
                    "num_lidar_pts": int(counts[slot]),
                    "num_radar_pts": 0,
                }
            )
            self.truth["annotations"][ann_token] = {
                "speed": round(float(st["speed"][0]), 4),
                "accel": round(float(st["accel"][0]), 4),
                "yaw_rate": round(float(st["yaw_rate"][0]), 4),
                "velocity": [round(float(v), 4) for v in sim.global_velocity(st)],
                "visible_fraction": round(visible / area, 4) if area > 0 else 0.0,
            }
            future = sim.trajectories[i].state(t + FUTURE_STEPS)
            position = matmul(np.array([st["x"][0], st["y"][0]]) - ego_xy, to_ego.T)
            objects.append(
                ObjectState(
                    index=i,
                    plan=plan,
                    center_ego=np.array([position[0], position[1], plan.size[2] / 2]),
                    velocity_ego=matmul(np.array([st["vx"][0], st["vy"][0]]), to_ego.T),
                    speed=float(st["speed"][0]),
                    accel=float(st["accel"][0]),
                    yaw_rate=float(st["yaw_rate"][0]),
                    future_ego=matmul(np.stack([future["x"], future["y"]], 1) - ego_xy, to_ego.T),
                    future_yaw_change=float(future["yaw"][-1] - st["yaw"][0]),
                    future_speed=float(future["speed"][-1]),
                    projections={CAMERAS[c]: p[slot] for c, p in enumerate(projections) if slot in p},
                )
            )
        self.truth["ego"][sample_token] = {
            key: round(float(ego_now[key][0]), 4) for key in ("speed", "accel", "yaw_rate")
        }
        return FrameTruth(
            scene_token=scene.token,
            sample_token=sample_token,
            frame_index=k,
            ego_speed=float(ego_now["speed"][0]),
            ego_accel=float(ego_now["accel"][0]),
            ego_yaw_rate=float(ego_now["yaw_rate"][0]),
            ego_future=matmul(np.stack([ego_future["x"], ego_future["y"]], 1) - ego_xy, to_ego.T),
            ego_future_speed=ego_future["speed"],
            ego_future_yaw=ego_future["yaw"] - ego_now["yaw"][0],
            image_files=image_files,
            objects=objects,
            image_size=(cfg.image_width, cfg.image_height),
        )

    def _sample_data(
        self, scene: _Scene, k: int, channel: str, sweep: int, ts: int, pose: Pose, filename: str, key_frame: bool
    ) -> None:
        index = scene.sim.index
        pose_token = self.token("ego_pose", index, k, channel, sweep)
        self.tables["ego_pose"].append(
            {
                "token": pose_token,
                "timestamp": ts,
                "rotation": quaternion_record(pose.quaternion),
                "translation": [round(float(v), 4) for v in pose.translation],
            }
        )
        is_camera = channel != LIDAR
        scene.sample_data[channel].append(
            {
                "token": self.token("sample_data", index, k, channel, sweep),
                "sample_token": scene.sample_tokens[k],
                "ego_pose_token": pose_token,
                "calibrated_sensor_token": scene.calibration[channel],
                "timestamp": ts,
                "fileformat": "jpg" if is_camera else "pcd",
                "is_key_frame": key_frame,
                "height": self.cfg.image_height if is_camera else 0,
                "width": self.cfg.image_width if is_camera else 0,
                "filename": filename,
                "prev": "",
                "next": "",
            }
        )

    def _lidar(self, scene: _Scene, k: int, sweep: int, t: float, key_frame: bool, boxes=None) -> np.ndarray:
        """One LIDAR_TOP record (key frame or sweep of sample k) and its points; returns the
        points per object present at key frame k, the key frame's num_lidar_pts. ``boxes``: the
        key frame's (centres, sizes, yaws) when the caller has them already."""
        ts = scene.timestamp(t)
        filename = f"{'samples' if key_frame else 'sweeps'}/{LIDAR}/{scene.logfile}__{LIDAR}__{ts}.pcd.bin"
        pose = scene.sim.ego_pose(t)
        self._sample_data(scene, k, LIDAR, sweep, ts, pose, filename, key_frame)
        centers, sizes, yaws = boxes if boxes is not None else scene.sim.boxes(scene.sim.present(k), t)[:3]
        sensor = Pose(
            matmul(pose.rotation, rotation_matrix(LIDAR_ROTATION)), pose.apply(np.array(LIDAR_TRANSLATION)[None])[0]
        )
        points, counts = lidar_points(sensor, centers, sizes, yaws, scene.rng)
        if self.cfg.write_lidar:
            path = self.root / filename
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_bytes(points.tobytes())  # not ndarray.tofile: its short write carries no errno
        return counts

    # ------------------------------------------------------------------------------ output
    def _write_files(self) -> None:
        table_dir = self.root / self.cfg.version
        table_dir.mkdir(parents=True, exist_ok=True)
        for name, records in self.tables.items():
            (table_dir / f"{name}.json").write_text(json.dumps(records, indent=0), encoding="utf-8")
        if self.splits_file:
            (table_dir / "splits.json").write_text(json.dumps(self.splits, indent=1), encoding="utf-8")
        for record in self.tables["map"]:
            (self.root / "maps").mkdir(parents=True, exist_ok=True)
            Image.new("L", (64, 64), 255).save(self.root / record["filename"])
        (self.out / "drivelm").mkdir(parents=True, exist_ok=True)
        (self.out / "drivelm" / "drivelm_nus.json").write_text(json.dumps(self.drivelm, indent=1), encoding="utf-8")
        (self.out / "truth.json").write_text(json.dumps(self.truth), encoding="utf-8")


def generate_world(cfg: SyntheticWorld, seed: int, out_dir: Path, progress: bool = True, **naming) -> dict:
    """Write the world under out_dir (which the caller makes atomic) and return its counts."""
    return WorldWriter(cfg, seed, out_dir, **naming).write(progress)
