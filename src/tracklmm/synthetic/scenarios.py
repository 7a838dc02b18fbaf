"""What happens in each synthetic scene: the ego's manoeuvre and the objects around it.

Ego scenarios cycle through accelerating, decelerating, steady, stopped, turning left and turning
right, so every split sees each. Objects are drawn from road-user roles (look-alike lane users,
leading, following, oncoming, neighbouring lane, crossing, parked, stopping, turning, walking,
standing, static barriers and cones) with seeded parameters. Lane users are the world's motion
test: cars and trucks ahead in the ego's lane or the next, at an angle, one going, one stopped in
traffic, one turning left and one turning right in every scene, so their moving status needs their
track and its answers come in balanced numbers.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tracklmm.synthetic.motion import MotionSpec, Phase

EGO_SCENARIOS = ("accelerating", "decelerating", "steady", "stopped", "turn_left", "turn_right")

LANE_WIDTH = 3.5


@dataclass(frozen=True)
class ObjectClass:
    category: str  # nuScenes category name
    word: str  # DriveLM-style class word
    plural: str
    size: tuple[float, float, float]  # mean [width, length, height], metres
    colours: tuple[str, ...]


COLOURS: dict[str, tuple[int, int, int]] = {
    "red": (200, 30, 35),
    "blue": (35, 70, 200),
    "green": (40, 150, 60),
    "yellow": (235, 200, 30),
    "white": (240, 240, 240),
    "black": (25, 25, 28),
    "gray": (140, 140, 145),
    "orange": (245, 125, 20),
}
SKY_RGB = (150, 195, 235)
GROUND_RGB = (95, 95, 98)

CLASSES: dict[str, ObjectClass] = {
    c.word: c
    for c in (
        ObjectClass(
            "vehicle.car", "car", "cars", (1.9, 4.6, 1.7), ("red", "blue", "white", "black", "gray", "green", "yellow")
        ),
        ObjectClass("vehicle.truck", "truck", "trucks", (2.5, 7.0, 3.0), ("white", "red", "blue", "yellow")),
        ObjectClass("vehicle.bus.rigid", "bus", "buses", (2.9, 11.0, 3.4), ("white", "red", "yellow")),
        ObjectClass("vehicle.trailer", "trailer", "trailers", (2.5, 9.0, 3.5), ("white", "gray")),
        ObjectClass(
            "vehicle.construction",
            "construction vehicle",
            "construction vehicles",
            (2.8, 6.5, 3.2),
            ("yellow", "orange"),
        ),
        ObjectClass(
            "human.pedestrian.adult",
            "pedestrian",
            "pedestrians",
            (0.7, 0.7, 1.75),
            ("red", "blue", "green", "black", "white", "yellow"),
        ),
        ObjectClass("vehicle.bicycle", "bicycle", "bicycles", (0.6, 1.8, 1.4), ("red", "blue", "green", "black")),
        ObjectClass("vehicle.motorcycle", "motorcycle", "motorcycles", (0.8, 2.1, 1.5), ("red", "black", "blue")),
        ObjectClass("movable_object.barrier", "barrier", "barriers", (2.0, 0.5, 1.0), ("orange", "white")),
        ObjectClass("movable_object.trafficcone", "traffic cone", "traffic cones", (0.4, 0.4, 0.9), ("orange",)),
    )
}

ROLES = (
    "lane",
    "leading",
    "following",
    "oncoming",
    "neighbour",
    "crossing",
    "parked",
    "stopping",
    "turning",
    "walking",
    "standing",
    "static",
)
# Roles a class can take, and how often each role is drawn.
ROLE_CLASSES = {
    "lane": ("car", "car", "car", "truck"),
    "leading": ("car", "car", "truck", "bus", "motorcycle"),
    "following": ("car", "car", "truck"),
    "oncoming": ("car", "car", "truck", "bus", "motorcycle"),
    "neighbour": ("car", "car", "truck", "bicycle"),
    "crossing": ("pedestrian", "pedestrian", "bicycle"),
    "parked": ("car", "car", "truck", "trailer", "construction vehicle", "bicycle"),
    "stopping": ("car", "car", "truck"),
    "turning": ("car", "car", "truck"),
    "walking": ("pedestrian",),
    "standing": ("pedestrian",),
    "static": ("barrier", "barrier", "traffic cone"),
}
ROLE_WEIGHTS = np.array([3.0, 0.4, 0.8, 1.2, 0.8, 0.8, 1.4, 0.3, 0.3, 1.0, 0.6, 1.0])
# A lane user's motion: what its moving status will be, in look-alike shapes, colours, places and
# headings, so that one image cannot tell it (issue 20). Every scene has one lane user of each
# (the first objects drawn, in a seeded order), so the moving-status answers come in balanced
# numbers and no answer is a safe guess.
LANE_MOTIONS = ("going", "stopped", "turn_left", "turn_right")
LANE_USERS = len(LANE_MOTIONS)
WEAVE_S = 3.5  # seconds a turning lane user steers one way: most 2 s track windows see one direction


@dataclass(frozen=True)
class ObjectPlan:
    role: str
    cls: ObjectClass
    colour: str
    size: tuple[float, float, float]
    motion: MotionSpec
    lifetime: tuple[float, float]  # seconds from scene start; outside it the object does not exist


def ego_motion(scenario: str, rng: np.random.Generator, duration: float) -> MotionSpec:
    """Ego control for one scenario; phases are sized so the speed never hits its bounds."""
    if scenario == "accelerating":
        v0, a = rng.uniform(1.5, 3.5), rng.uniform(0.9, 1.4)
        return MotionSpec(0, 0, 0, v0, accel=(Phase(0.0, min(duration, (16.0 - v0) / a), a),))
    if scenario == "decelerating":
        v0, a = rng.uniform(12.0, 15.0), -rng.uniform(0.9, 1.2)
        return MotionSpec(0, 0, 0, v0, accel=(Phase(0.0, min(duration, (v0 - 1.5) / -a), a),))
    if scenario == "steady":
        return MotionSpec(0, 0, 0, rng.uniform(7.0, 12.0))
    if scenario == "stopped":
        return MotionSpec(0, 0, 0, 0.0)
    sign = 1.0 if scenario == "turn_left" else -1.0
    start = rng.uniform(1.5, 3.0)
    rate = sign * rng.uniform(0.22, 0.3)
    return MotionSpec(0, 0, 0, rng.uniform(5.0, 7.0), yaw_rate=(Phase(start, start + np.pi / 2 / abs(rate), rate),))


def _sized(cls: ObjectClass, rng: np.random.Generator) -> tuple[float, float, float]:
    width, length, height = (dim * rng.uniform(0.92, 1.08) for dim in cls.size)
    return (round(width, 3), round(length, 3), round(height, 3))


def _object_motion(
    role: str, ego: MotionSpec, rng: np.random.Generator, duration: float, lane_motion: str = "going"
) -> MotionSpec:
    side = rng.choice([-1.0, 1.0])
    heading_noise = rng.normal(0.0, 0.004)  # lane keeping: < 0.2 m drift over 40 m
    if role == "lane":
        # In the ego's lane or the one to its right, ahead; at an angle whatever it does, so that the
        # heading in one frame says nothing of a turn: going, stopped in traffic, or turning.
        motion = lane_motion
        lane, yaw0 = rng.choice([0.0, -LANE_WIDTH]), rng.uniform(-0.45, 0.45)
        if motion == "stopped":  # far enough ahead that the ego reaches it late in the scene
            return MotionSpec(rng.uniform(12.0, 30.0) + ego.v0 * rng.uniform(0.0, 4.0), lane, yaw0, 0.0)
        # Keeping the ego's pace, so it stays in view; beside a stopped ego it creeps (still moving).
        speed = float(np.clip(ego.v0 + rng.uniform(-2.0, 2.0), 2.5, 14.0)) if ego.v0 >= 1.0 else rng.uniform(0.6, 1.5)
        if motion == "going":
            return MotionSpec(rng.uniform(8.0, 30.0), lane, yaw0, speed, accel=ego.accel)
        # A turner weaves: it steers one way for WEAVE_S, then the other (left first or right first),
        # so its heading stays within the lane users' spread while its track shows the turning.
        sign, rate = (1.0 if motion == "turn_left" else -1.0), rng.uniform(0.15, 0.22)
        offset = rng.uniform(0.0, WEAVE_S)
        phases = tuple(
            Phase(offset + WEAVE_S * k, offset + WEAVE_S * (k + 1), sign * rate * (-1) ** k)
            for k in range(int(duration / WEAVE_S) + 1)
        )
        return MotionSpec(rng.uniform(8.0, 30.0), lane, yaw0, speed, accel=ego.accel, yaw_rate=phases)
    if role == "leading":
        v = max(ego.v0 + rng.uniform(-2.0, 2.0), 2.0)
        x0 = rng.uniform(12.0, 30.0)
        # Leading traffic turns where the ego turns, earlier by its head start.
        lead = x0 / max(v, 1.0)
        rates = tuple(Phase(p.start - lead, p.end - lead, p.value) for p in ego.yaw_rate)
        accel = (Phase(rng.uniform(0, 4), rng.uniform(5, 8), rng.choice([-0.6, 0.0, 0.6])),)
        return MotionSpec(x0, rng.uniform(-0.3, 0.3), heading_noise, v, accel=accel, yaw_rate=rates)
    if role == "following":
        return MotionSpec(
            rng.uniform(-25.0, -9.0),
            rng.uniform(-0.3, 0.3),
            heading_noise,
            max(ego.v0 + rng.uniform(-1.0, 1.0), 0.0),
            accel=ego.accel,
            yaw_rate=ego.yaw_rate,
        )
    if role == "oncoming":
        return MotionSpec(
            rng.uniform(30.0, 80.0), LANE_WIDTH + rng.uniform(-0.3, 0.3), np.pi + heading_noise, rng.uniform(6.0, 12.0)
        )
    if role == "neighbour":
        return MotionSpec(
            rng.uniform(-15.0, 35.0),
            -LANE_WIDTH + rng.uniform(-0.3, 0.3),
            heading_noise,
            max(ego.v0 + rng.uniform(-3.0, 3.0), 3.0),
        )
    if role == "crossing":
        y0 = side * rng.uniform(8.0, 14.0)
        return MotionSpec(rng.uniform(12.0, 35.0), y0, -side * np.pi / 2 + heading_noise, rng.uniform(1.1, 1.6))
    if role == "parked":
        return MotionSpec(
            rng.uniform(-20.0, 60.0), side * rng.uniform(5.8, 7.0), rng.choice([0.0, np.pi]) + heading_noise, 0.0
        )
    if role == "stopping":
        v0, a = rng.uniform(5.0, 10.0), -rng.uniform(1.5, 2.5)
        start = rng.uniform(0.5, 4.0)
        lane = rng.choice([0.0, -LANE_WIDTH]) if ego.v0 < 1.0 else -LANE_WIDTH
        return MotionSpec(rng.uniform(8.0, 30.0), lane, heading_noise, v0, accel=(Phase(start, start + v0 / -a, a),))
    if role == "turning":
        start = rng.uniform(1.0, 5.0)
        rate = side * rng.uniform(0.3, 0.4)
        x0, y0, yaw0 = rng.uniform(20.0, 45.0), LANE_WIDTH, np.pi + heading_noise
        return MotionSpec(
            x0, y0, yaw0, rng.uniform(4.0, 7.0), yaw_rate=(Phase(start, start + np.pi / 2 / abs(rate), rate),)
        )
    if role == "walking":
        return MotionSpec(
            rng.uniform(-10.0, 40.0),
            side * rng.uniform(6.5, 8.5),
            rng.choice([0.0, np.pi]) + heading_noise,
            rng.uniform(1.0, 1.6),
        )
    if role == "standing":
        return MotionSpec(rng.uniform(0.0, 40.0), side * rng.uniform(6.5, 8.5), rng.uniform(-np.pi, np.pi), 0.0)
    if role == "static":
        return MotionSpec(rng.uniform(5.0, 45.0), side * rng.uniform(4.4, 5.2), heading_noise, 0.0)
    raise ValueError(f"unknown role {role!r}")


def plan_objects(ego: MotionSpec, n_objects: int, rng: np.random.Generator, duration: float) -> list[ObjectPlan]:
    """Draw n_objects road users; about one in six appears or leaves during the scene."""
    plans = []
    weights = ROLE_WEIGHTS / ROLE_WEIGHTS.sum()
    lane_motions = [str(m) for m in rng.permutation(LANE_MOTIONS)]
    for number in range(n_objects):
        role = "lane" if number < LANE_USERS else str(rng.choice(ROLES, p=weights))
        cls = CLASSES[str(rng.choice(ROLE_CLASSES[role]))]
        colour = str(rng.choice(cls.colours))
        lifetime = (0.0, duration)
        if role not in ("parked", "static", "standing") and rng.uniform() < 1 / 6:
            cut = rng.uniform(0.25, 0.6) * duration
            lifetime = (cut, duration) if rng.uniform() < 0.5 else (0.0, cut + duration * 0.3)
        plans.append(
            ObjectPlan(
                role,
                cls,
                colour,
                _sized(cls, rng),
                _object_motion(role, ego, rng, duration, lane_motions[number % LANE_USERS]),
                lifetime,
            )
        )
    return plans
