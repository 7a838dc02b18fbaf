"""DriveLM-format questions about the synthetic world, answered from the simulator's truth.

Phrasings are DriveLM-nuScenes' own (reference/DRIVELM.md), so the reference test-format
extraction applies unchanged. The answer rules below are ours (DriveLM never published its
annotation rules); every threshold is a named constant. Many answers need motion (speed,
stopped vs parked, turning, closing in), which a single image cannot show.
"""

from __future__ import annotations

import numpy as np

from tracklmm.data.ctag import format_ctag
from tracklmm.data.geometry import CAMERAS, SECTORS, ego_sector
from tracklmm.synthetic.motion import MOVING_SPEED

MIN_HISTORY = 4  # questions start at the 5th key frame, the first with a full 5-frame track window
SCENE_RANGE_M = 40.0  # objects farther away are not talked about
MIN_VISIBLE_IMAGE_FRACTION = 1e-4  # of the image area, to count as seen
TAG_MIN_VISIBLE = 0.3  # fraction of its silhouette that must be visible in the tag's camera
MAX_KEY_OBJECTS = 3
LANE_KEY_OBJECTS = 2  # of them lane users, when that many are tagged
TURN_RATE = 0.08  # rad/s: "Turn left." / "Turn right." as a current moving status
FUTURE_TURN = 0.35  # rad of heading change within 3 s: a turn in the future state / target action
EGO_HALF_WIDTH = 1.3  # metres, with margin: an object whose side comes this close to the ego's path is in it
PATH_LENGTH = 40.0  # metres: the ego's next 3 s, extended straight ahead along its final heading
CLOSING_SPEED = 0.5  # m/s: the ego is closing in on an object ahead
HEADWAY_S = 2.0  # seconds: an object ahead nearer than this headway needs the ego to slow down
ACCEL_TARGET = 0.4  # m/s^2 over the next 1.5 s: accelerate / decelerate as the target action

NUMBER_WORDS = {1: "one", 2: "two", 3: "three", 4: "four", 5: "five"}
ORDINALS = ("Firstly", "Secondly", "Thirdly")
COLLISION_ACTIONS = {
    "front": "Accelerate and go straight.",
    "front left": "Sharp left turn.",
    "front right": "Sharp right turn.",
    "back": "Back up.",
    "back left": "Back up and turn left.",
    "back right": "Back up and turn right.",
}
AGENT_CATEGORIES = {"Vehicle", "Pedestrian"}


def category_of(obj) -> str:
    category = obj.plan.cls.category
    if category.startswith("human."):
        return "Pedestrian"
    if category.startswith("movable_object."):
        return "Traffic element"
    return "Vehicle"


def status_word(obj) -> str | None:
    """moving / parked / stopped / standing; None for barriers and cones."""
    if category_of(obj) not in AGENT_CATEGORIES:
        return None
    if obj.speed > MOVING_SPEED:
        return "moving"
    if obj.plan.cls.word == "pedestrian":
        return "standing"
    return "parked" if obj.plan.role == "parked" else "stopped"


def moving_status(obj) -> str:
    if obj.speed <= MOVING_SPEED:
        return "Stopped."
    if obj.yaw_rate > TURN_RATE:
        return "Turn left."
    if obj.yaw_rate < -TURN_RATE:
        return "Turn right."
    return "Going ahead."


def future_state(obj) -> str:
    if obj.speed <= MOVING_SPEED and obj.future_speed <= MOVING_SPEED:
        return "Stationary."
    if obj.future_yaw_change > FUTURE_TURN:
        return "Turn left."
    if obj.future_yaw_change < -FUTURE_TURN:
        return "Turn right."
    if obj.future_speed <= MOVING_SPEED:
        return "Decelerate to a stop."
    return "Keep going straight."


def _count(n: int) -> str:
    return NUMBER_WORDS.get(n, "many")


def _noun(cls, n: int) -> str:
    return cls.word if n == 1 else cls.plural


def _ego_path(frame) -> np.ndarray:
    """Dense points along the ego's next 3 s, extended straight to PATH_LENGTH (a standing ego's
    moving direction is the road ahead of it)."""
    path = np.concatenate([np.zeros((1, 2)), frame.ego_future])
    steps = np.linalg.norm(np.diff(path, axis=0), axis=1)
    travelled = float(steps.sum())
    heading = float(frame.ego_future_yaw[-1])
    end = path[-1] + max(PATH_LENGTH - travelled, 0.0) * np.array([np.cos(heading), np.sin(heading)])
    path = np.concatenate([path, end[None]])
    fine = [
        np.linspace(path[i], path[i + 1], max(2, int(np.linalg.norm(path[i + 1] - path[i]) / 0.5)), endpoint=False)
        for i in range(len(path) - 1)
    ]
    return np.concatenate(fine + [path[-1:]])


def in_moving_direction(frame, obj, path: np.ndarray) -> bool:
    positions = np.concatenate([obj.center_ego[None, :2], obj.future_ego])
    ahead = positions[positions[:, 0] > 0.0]
    if len(ahead) == 0:
        return False
    gaps = np.linalg.norm(ahead[:, None, :] - path[None, :, :], axis=-1)
    return bool(gaps.min() < EGO_HALF_WIDTH + obj.plan.size[0] / 2)


def ego_stopped(frame) -> bool:
    return frame.ego_speed <= MOVING_SPEED and frame.ego_future_speed[2] <= MOVING_SPEED


def ego_action(frame, obj, in_path: bool) -> tuple[str, str]:
    """What the ego should do about one object, and why."""
    if ego_stopped(frame):
        return "remain stationary", "to follow the traffic rules"
    if in_path and obj.center_ego[0] > 0.0:
        closing = frame.ego_speed - obj.velocity_ego[0] > CLOSING_SPEED
        near = obj.center_ego[0] < HEADWAY_S * max(frame.ego_speed, 1.0) + obj.plan.size[1]
        if closing or near:
            return "decelerate gradually without braking", "to keep a safe distance from the object ahead"
    return "keep going at the same speed", "there is no safety issue"


def _state_phrase(obj) -> str:
    word = obj.plan.cls.word
    if word in ("barrier", "traffic cone"):
        return f"a {'road barrier' if word == 'barrier' else 'traffic cone'}"
    return {
        "Stopped.": status_word(obj) or "stopped",
        "Turn left.": "turning left",
        "Turn right.": "turning right",
        "Going ahead.": "going ahead",
    }[moving_status(obj)]


def behaviour(frame) -> str:
    """The 21 DriveLM behaviour sentences, from the ego's next second of motion."""
    speed = float(np.mean([frame.ego_speed, frame.ego_future_speed[0], frame.ego_future_speed[1]]))
    rate = float(frame.ego_future_yaw[1])  # heading change over the next 1 s = mean yaw rate
    if speed <= MOVING_SPEED:
        return "The ego vehicle is going straight. The ego vehicle is not moving."
    side = "left" if rate > 0 else "right"
    steer = (
        "going straight"
        if abs(rate) < 0.02
        else f"slightly steering to the {side}"
        if abs(rate) < 0.1
        else f"steering to the {side}"
    )
    pace = (
        "driving slowly"
        if speed < 3.0
        else "driving with normal speed"
        if speed < 7.0
        else "driving fast"
        if speed < 11.0
        else "driving very fast"
    )
    return f"The ego vehicle is {steer}. The ego vehicle is {pace}."


def target_action(frame) -> str:
    turn = float(frame.ego_future_yaw[-1])
    if turn > FUTURE_TURN:
        return "Turn left."
    if turn < -FUTURE_TURN:
        return "Turn right."
    if ego_stopped(frame):
        return "Remain stationary."
    accel = (frame.ego_future_speed[2] - frame.ego_speed) / 1.5
    if accel > ACCEL_TARGET:
        return "Accelerate and go straight."
    if accel < -ACCEL_TARGET:
        return "Decelerate and go straight."
    return "Go straight at a constant speed."


def _qa(question: str, answer: str) -> dict:
    return {"Q": question, "A": answer, "C": None, "con_up": None, "con_down": None, "cluster": None, "layer": None}


def _tag_for(obj, width: int, height: int) -> tuple[str, object] | None:
    """The camera that shows the object best with its projected centre inside the image."""
    best = None
    for camera in CAMERAS:
        proj = obj.projections.get(camera)
        if proj is None or proj.center_uv is None or proj.area_px <= 0:
            continue
        u, v = proj.center_uv
        if not (0.0 <= u <= width and 0.0 <= v <= height) or proj.visible_px / proj.area_px < TAG_MIN_VISIBLE:
            continue
        if best is None or proj.visible_px > best[1].visible_px:
            best = (camera, proj)
    return best


def _seen(obj, width: int, height: int) -> bool:
    visible = max((p.visible_px for p in obj.projections.values()), default=0.0)
    return visible >= MIN_VISIBLE_IMAGE_FRACTION * width * height and np.hypot(*obj.center_ego[:2]) <= SCENE_RANGE_M


def frame_entry(frame, rng: np.random.Generator) -> dict:
    width, height = frame.image_size
    seen = sorted((o for o in frame.objects if _seen(o, width, height)), key=lambda o: np.hypot(*o.center_ego[:2]))
    path = _ego_path(frame)
    in_path = {o.index: in_moving_direction(frame, o, path) for o in seen}

    tagged = [(o, t) for o in seen if (t := _tag_for(o, width, height)) is not None]
    # Key objects: two look-alike lane users (the world's motion test) in a seeded order, then what
    # is in the ego's path, nearest first. Not nearest-first among lane users: the test format asks
    # the moving status of the first key object only, and the nearest is most often the one stopped
    # in traffic (the ego closes in on it), which would make "Stopped." a safe guess.
    lanes = [item for item in tagged if item[0].plan.role == "lane"]
    lanes = [lanes[i] for i in rng.permutation(len(lanes))]
    others = sorted(
        (item for item in tagged if item[0].plan.role != "lane"),
        key=lambda item: (not in_path[item[0].index], np.hypot(*item[0].center_ego[:2])),
    )
    tagged = lanes[:LANE_KEY_OBJECTS] + others + lanes[LANE_KEY_OBJECTS:]
    key = tagged[:MAX_KEY_OBJECTS]
    tags, infos = {}, {}
    for n, (obj, (camera, proj)) in enumerate(key, start=1):
        tag = format_ctag(n, camera, float(proj.center_uv[0]), float(proj.center_uv[1]))
        tags[obj.index] = tag
        status = status_word(obj)
        infos[tag] = {
            "Category": category_of(obj),
            "Status": None if status is None else status.capitalize(),
            "Visual_description": f"{obj.plan.colour.capitalize()} {obj.plan.cls.word}.",
            "2d_bbox": [round(v, 1) for v in proj.bbox],
        }

    perception, prediction, planning = [], [], []
    by_direction: dict[str, list] = {d: [] for d in SECTORS}
    for obj in seen:
        by_direction[ego_sector(*obj.center_ego[:2])].append(obj)
    groups = []  # (direction, class, status, count) of what is there, for the yes / no questions
    for direction in SECTORS:
        objs = by_direction[direction]
        if not objs:
            continue
        classes: dict[str, list] = {}
        for obj in objs:
            classes.setdefault(obj.plan.cls.word, []).append(obj)
        parts = [f"{_count(len(v))} {_noun(v[0].plan.cls, len(v))}" for v in classes.values()]
        listing = (
            parts[0]
            if len(parts) == 1
            else ", ".join(parts[:-1]) + (", and " if len(parts) > 2 else " and ") + parts[-1]
        )
        verb = "is" if len(next(iter(classes.values()))) == 1 else "are"  # agrees with the first item
        perception.append(
            _qa(
                f"What are objects to the {direction} of the ego car?",
                f"There {verb} {listing} to the {direction} of the ego car.",
            )
        )
        for members in classes.values():
            cls = members[0].plan.cls
            statuses: dict[str, int] = {}
            for obj in members:
                if (word := status_word(obj)) is not None:
                    statuses[word] = statuses.get(word, 0) + 1
            if not statuses:
                continue
            for word in statuses:
                groups.append((direction, cls, word))
            plural = len(members) > 1
            question = (
                f"What is the status of the {_noun(cls, len(members))} that "
                f"{'are' if plural else 'is'} to the {direction} of the ego car?"
            )
            answer = ", and ".join(
                f"{_count(n)} {_noun(cls, n)} {'is' if n == 1 else 'are'} {word}" for word, n in statuses.items()
            )
            perception.append(_qa(question, answer[0].upper() + answer[1:] + "."))
    if groups:
        direction, cls, word = groups[int(rng.integers(len(groups)))]
        perception.append(_qa(f"Are there {word} {cls.plural} to the {direction} of the ego car?", "Yes."))
        present = {(d, c.word, w) for d, c, w in groups}
        kinds = list(dict.fromkeys((c, w) for _, c, w in groups))  # ordered: a set would follow the hash seed
        options = [(d, c, w) for d in SECTORS for c, w in kinds if (d, c.word, w) not in present]
        if options:
            direction, cls, word = options[int(rng.integers(len(options)))]
            perception.append(_qa(f"Are there {word} {cls.plural} to the {direction} of the ego car?", "No."))
    moving = sum(1 for o in seen if status_word(o) == "moving")
    still = len(seen) - moving
    perception.append(
        _qa(
            "Please describe the current scene.",
            f"There are {moving} moving road users and {still} stationary objects around the ego car. "
            + behaviour(frame).split(". ")[0]
            + ".",
        )
    )
    if key:
        mentions = [
            f"a {obj.plan.colour} {obj.plan.cls.word} to the {ego_sector(*obj.center_ego[:2])} of the ego vehicle"
            for obj, _ in key
        ]
        listing = mentions[0] if len(mentions) == 1 else ", ".join(mentions[:-1]) + ", and " + mentions[-1]
        ids = [tags[obj.index] for obj, _ in key]
        id_list = ids[0] if len(ids) == 1 else ", ".join(ids[:-1]) + ", and " + ids[-1]
        perception.append(
            _qa(
                "What are the important objects in the current scene? Those objects will be considered for the future "
                "reasoning and driving decision.",
                f"There is {listing}. The IDs of these objects are {id_list}.",
            )
        )
    # The look-alike lane users first: the test format keeps a frame's first moving-status question,
    # and theirs is the one a single image cannot answer.
    for obj, _ in sorted(key, key=lambda item: item[0].plan.role != "lane"):
        tag = tags[obj.index]
        if (word := status_word(obj)) is not None:
            perception.append(_qa(f"What is the observed status of object {tag}?", f"{word.capitalize()}."))
            perception.append(_qa(f"What is the moving status of object {tag}?", moving_status(obj)))
        perception.append(_qa(f"What is the visual description of {tag}?", infos[tag]["Visual_description"]))

    notices = []
    for n, (obj, _) in enumerate(key):
        tag = tags[obj.index]
        barrier = obj.plan.cls.word in ("barrier", "traffic cone")
        prediction.append(_qa(f"Is {tag} a traffic sign or a road barrier?", "Yes." if barrier else "No."))
        prediction.append(
            _qa(f"Would {tag} be in the moving direction of the ego vehicle?", "Yes." if in_path[obj.index] else "No.")
        )
        prediction.append(_qa(f"What is the future state of {tag}?", future_state(obj)))
        action, _ = ego_action(frame, obj, in_path[obj.index])
        notices.append(
            f"{ORDINALS[n]} notice that {tag}. The object is {_state_phrase(obj)}, "
            f"so the ego vehicle should {action.replace('keep going at', 'keep going ahead at')}."
        )
    if key:
        prediction.append(
            _qa(
                "What object should the ego vehicle notice first when the ego vehicle is getting to the next "
                "possible location? What is the state of the object that is first noticed by the ego vehicle and "
                "what action should the ego vehicle take? What object should the ego vehicle notice second when the "
                "ego vehicle is getting to the next possible location? What is the state of the object perceived by "
                "the ego vehicle as second and what action should the ego vehicle take? What object should the ego "
                "vehicle notice third? What is the state of the object perceived by the ego vehicle as third and what "
                "action should the ego vehicle take?",
                " ".join(notices),
            )
        )

    hazard = False
    for obj, _ in key:
        tag = tags[obj.index]
        action, reason = ego_action(frame, obj, in_path[obj.index])
        hazard |= action.startswith("decelerate")
        planning.append(
            _qa(
                f"Is {tag} an object that the ego vehicle should consider in the current scene?",
                "Yes." if in_path[obj.index] or np.hypot(*obj.center_ego[:2]) < 10.0 else "No.",
            )
        )
        planning.append(
            _qa(
                f"What actions could the ego vehicle take based on {tag}? Why take this action and what's "
                f"the probability?",
                f"The action is to {action}. The reason is {reason}, which has a high probability.",
            )
        )
        planning.append(
            _qa(
                f"What actions taken by the ego vehicle can lead to a collision with {tag}?",
                COLLISION_ACTIONS[ego_sector(*obj.center_ego[:2])],
            )
        )
    turning = abs(float(frame.ego_future_yaw[-1])) > FUTURE_TURN or abs(frame.ego_yaw_rate) > TURN_RATE
    if ego_stopped(frame):
        safe, danger = "Remain stationary, accelerate gently when the road ahead is clear.", "Accelerate suddenly."
    elif hazard:
        safe, danger = "Decelerate gradually without braking, keep a safe distance.", "Accelerate and go straight."
    elif turning:
        safe, danger = "Keep turning at a low speed, decelerate gradually without braking.", "Accelerate while turning."
    else:
        safe, danger = "Keep going at the same speed, decelerate gradually without braking.", "Brake suddenly."
    planning.append(_qa("In this scenario, what are safe actions to take for the ego vehicle?", safe))
    planning.append(_qa("In this scenario, what are dangerous actions to take for the ego vehicle?", danger))
    planning.append(_qa("What is the target action of the ego vehicle?", target_action(frame)))

    images = {camera: f"../nuscenes/{frame.image_files[camera]}" for camera in CAMERAS}
    return {
        "key_object_infos": infos,
        "QA": {
            "perception": perception,
            "prediction": prediction,
            "planning": planning,
            "behavior": [_qa("Predict the behavior of the ego vehicle.", behaviour(frame))],
        },
        "image_paths": images,
    }


SCENARIO_TEXT = {
    "accelerating": "The ego vehicle speeds up along the road.",
    "decelerating": "The ego vehicle slows down along the road.",
    "steady": "The ego vehicle keeps a steady speed along the road.",
    "stopped": "The ego vehicle waits while traffic moves around it.",
    "turn_left": "The ego vehicle turns left at the junction.",
    "turn_right": "The ego vehicle turns right at the junction.",
}


def scene_entry(scenario: str, frames: list, rng: np.random.Generator) -> dict:
    return {
        "scene_description": SCENARIO_TEXT[scenario],
        "key_frames": {f.sample_token: frame_entry(f, rng) for f in frames if f.frame_index >= MIN_HISTORY},
    }
