"""One synthetic scene as a simulation: who moves where, placed in global coordinates.

No I/O here: ``world.py`` turns a simulation into nuScenes records and files, and tests of later
stages can ask a simulation for the true state of anything at any time.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tracklmm.config import SyntheticWorld
from tracklmm.data.geometry import Pose, yaw_quaternion
from tracklmm.synthetic.motion import Trajectory, simulate
from tracklmm.synthetic.scenarios import EGO_SCENARIOS, ObjectPlan, ego_motion, plan_objects

KEYFRAME_DT = 0.5  # seconds between key frames (2 Hz)
FUTURE_S = 4.0  # simulated past the last key frame, for the prediction questions
FUTURE_STEPS = np.arange(1, 7) * KEYFRAME_DT  # the 3 s ahead that future-motion answers look at


@dataclass
class SceneSimulation:
    index: int
    scenario: str
    ego: Trajectory
    plans: list[ObjectPlan]
    trajectories: list[Trajectory]
    origin: np.ndarray  # global position of the scene's local frame
    heading: float  # global yaw of the local frame's x axis
    key_times: np.ndarray  # seconds from scene start
    spans: list[tuple[int, int] | None]  # first / last annotated key frame per object

    @classmethod
    def run(cls, index: int, cfg: SyntheticWorld, seed: int, rng: np.random.Generator) -> SceneSimulation:
        scenario = EGO_SCENARIOS[(index + seed) % len(EGO_SCENARIOS)]
        key_times = np.arange(cfg.samples_per_scene) * KEYFRAME_DT
        duration = float(key_times[-1]) + FUTURE_S
        ego_spec = ego_motion(scenario, rng, duration)
        n_objects = int(rng.integers(cfg.objects_per_scene.min, cfg.objects_per_scene.max + 1))
        plans = plan_objects(ego_spec, n_objects, rng, duration)
        # Not axis-aligned, away from the global origin, like a real map.
        origin = rng.uniform(300.0, 1800.0, size=2)
        heading = float(rng.uniform(0.0, 2 * np.pi))
        if abs((heading % (np.pi / 2)) - np.pi / 4) > np.pi / 4 - np.deg2rad(5):
            heading += np.deg2rad(10)
        sim = cls(
            index,
            scenario,
            simulate(ego_spec, duration),
            plans,
            [simulate(p.motion, duration) for p in plans],
            origin,
            heading,
            key_times,
            [],
        )
        sim.spans = sim._annotation_spans(cfg.annotation_range_m)
        return sim

    def _annotation_spans(self, range_m: float) -> list[tuple[int, int] | None]:
        """An object is annotated over the contiguous span of key frames where it exists and lies
        within range of the ego (gaps inside the span are filled, as nuScenes' tracks are)."""
        ego = self.ego.state(self.key_times)
        spans = []
        for plan, traj in zip(self.plans, self.trajectories):
            st = traj.state(self.key_times)
            near = np.hypot(st["x"] - ego["x"], st["y"] - ego["y"]) <= range_m
            alive = (self.key_times >= plan.lifetime[0]) & (self.key_times <= plan.lifetime[1])
            hits = np.flatnonzero(near & alive)
            spans.append((int(hits[0]), int(hits[-1])) if len(hits) else None)
        return spans

    def present(self, k: int) -> list[int]:
        """Objects annotated at key frame k, in a fixed order."""
        return [i for i, span in enumerate(self.spans) if span and span[0] <= k <= span[1]]

    def _to_global(self, x, y) -> np.ndarray:
        c, s = np.cos(self.heading), np.sin(self.heading)
        return np.stack([c * x - s * y + self.origin[0], s * x + c * y + self.origin[1]], -1)

    def ego_pose(self, t: float) -> Pose:
        st = self.ego.state([t])
        xy = self._to_global(st["x"][0], st["y"][0])
        return Pose.from_quaternion(yaw_quaternion(self.heading + st["yaw"][0]), [xy[0], xy[1], 0.0])

    def boxes(self, objects: list[int], t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[dict]]:
        """Global centres (N, 3), sizes (N, 3), yaws (N,) and local states of the objects at t."""
        states = [self.trajectories[i].state([t]) for i in objects]
        centers = np.array(
            [[*self._to_global(st["x"][0], st["y"][0]), self.plans[i].size[2] / 2] for i, st in zip(objects, states)]
        ).reshape(-1, 3)
        sizes = np.array([self.plans[i].size for i in objects]).reshape(-1, 3)
        yaws = np.array([self.heading + st["yaw"][0] for st in states])
        return centers, sizes, yaws, states

    def global_velocity(self, state: dict) -> np.ndarray:
        c, s = np.cos(self.heading), np.sin(self.heading)
        vx, vy = state["vx"][0], state["vy"][0]
        return np.array([c * vx - s * vy, s * vx + c * vy])

    def ego_frame(self, t: float):
        """(position, rotation) taking scene-local xy to the ego frame at time t."""
        st = self.ego.state([t])
        yaw = st["yaw"][0]
        rot = np.array([[np.cos(yaw), np.sin(yaw)], [-np.sin(yaw), np.cos(yaw)]])
        return np.array([st["x"][0], st["y"][0]]), rot
