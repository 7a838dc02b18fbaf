"""Pretraining QAs from nuScenes through the devkit: the paper's Algorithm 1.

For every key sample of the configured splits: the ego's window and up to ``max_objects`` key
objects nearest to the ego (detection classes, within range, visible enough), each described by
colour and direction ("black car to the front left"); the paper's four object and three ego
templates answered by ``kinematics``. One record per key sample, in the DriveLM LLaMA format
(``conversations`` holds every QA of the sample as human / gpt turns) plus the tracks in the
model's convention and a ``qa`` list naming each turn's template and target.
"""

from __future__ import annotations

import multiprocessing
from collections import Counter
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool

import numpy as np
from nuscenes.eval.detection.utils import category_to_detection_name
from nuscenes.utils.geometry_utils import BoxVisibility
from tqdm import tqdm

from tracklmm.annotation import colour as colour_mod
from tracklmm.annotation.kinematics import (
    acceleration_status,
    average_speed,
    predict_position,
    relative_direction,
)
from tracklmm.config import Annotation
from tracklmm.data.geometry import (
    CAMERAS,
    ego_sector,
    image_polygon,
    polygon_area,
    project_box_silhouette,
)
from tracklmm.errors import InputError, StageFailure
from tracklmm.images import open_image
from tracklmm.tracking.windows import EgoFrame, annotation_window, ego_window, instance_history, sample_history

CLASS_WORDS = {
    "car": "car",
    "truck": "truck",
    "bus": "bus",
    "trailer": "trailer",
    "construction_vehicle": "construction vehicle",
    "pedestrian": "pedestrian",
    "motorcycle": "motorcycle",
    "bicycle": "bicycle",
    "barrier": "barrier",
    "traffic_cone": "traffic cone",
}

OBJECT_TEMPLATES = {
    "object_speed": "What is the average speed of the {obj} along this trajectory?",
    "object_acceleration": "Is the {obj} accelerating, decelerating, or maintaining a steady speed along its path?",
    "object_direction": "Is the {obj} going left, right, or straight with respect to the ego vehicle?",
    "object_prediction": "What is the predicted position of the {obj} after the last observed point?",
}
EGO_TEMPLATES = {
    "ego_speed": "What is the average speed of the ego vehicle along this trajectory?",
    "ego_acceleration": "Is the ego vehicle accelerating, decelerating, or maintaining a steady speed along its path?",
    "ego_prediction": "What is the predicted position of the ego vehicle after the last observed point?",
}
ACCELERATION_ANSWERS = {
    "accelerating": "Accelerating.",
    "decelerating": "Decelerating.",
    "steady": "Maintaining a steady speed.",
}
DIRECTION_ANSWERS = {
    "left": "Going left.",
    "right": "Going right.",
    "straight": "Going straight.",
    "stationary": "Not moving.",
}


def _speed_answer(value: float) -> str:
    return f"{value:.1f} m/s."


def _position_answer(xy: np.ndarray) -> str:
    return f"({xy[0]:.1f}, {xy[1]:.1f})."


def _silhouettes(nusc, sample: dict, ann_tokens: set[str]) -> dict[str, dict[str, tuple[np.ndarray, float]]]:
    """camera -> annotation token -> (clipped silhouette polygon, camera distance), via the devkit."""
    out = {}
    for camera in CAMERAS:
        sd = nusc.get("sample_data", sample["data"][camera])
        _, boxes, K = nusc.get_sample_data(sd["token"], box_vis_level=BoxVisibility.NONE)  # our clipping decides
        seen = {}
        for box in boxes:
            if box.token not in ann_tokens:
                continue
            silhouette = project_box_silhouette(box.corners().T, K)
            if silhouette is None:
                continue
            polygon = image_polygon(silhouette, sd["width"], sd["height"])
            if polygon_area(polygon) > 0:
                seen[box.token] = (polygon, float(np.linalg.norm(box.center)))
        out[camera] = seen
    return out


def _load_scaled(path, scale: int) -> tuple[np.ndarray, float]:
    """Decode a JPEG at 1/scale through libjpeg's DCT scaling (much faster than a full decode)."""
    with open_image(path) as image:
        full_width = image.size[0]
        image.draft("RGB", (max(1, image.size[0] // scale), max(1, image.size[1] // scale)))
        rgb = np.asarray(image.convert("RGB"))
    return rgb, rgb.shape[1] / full_width


def _object_colours(nusc, sample: dict, tokens: list[str], settings: Annotation) -> dict[str, tuple]:
    """annotation token -> (colour name or None, camera, horizontal region) in its best camera."""
    polygons = _silhouettes(nusc, sample, set(sample["anns"]))
    images: dict[str, tuple[np.ndarray, float]] = {}
    out = {}
    for token in tokens:
        candidates = [(polygon_area(p[token][0]), camera) for camera, p in polygons.items() if token in p]
        if not candidates:
            out[token] = (None, None, None)
            continue
        _, camera = max(candidates)
        polygon, depth = polygons[camera][token]
        if camera not in images:
            sd = nusc.get("sample_data", sample["data"][camera])
            try:
                images[camera] = _load_scaled(nusc.get_sample_data_path(sd["token"]), settings.colour.decode_scale)
            except OSError as err:
                raise InputError(
                    f"camera image cannot be read ({err})", file=sd["filename"], field=f"sample_data {sd['token']}"
                ) from None
        rgb, scale = images[camera]
        nearer = [p * scale for other, (p, d) in polygons[camera].items() if other != token and d < depth]
        name, _ = colour_mod.dominant_colour(
            rgb, polygon * scale, nearer, settings.colour.shrink, settings.colour.min_pixels
        )
        width = nusc.get("sample_data", sample["data"][camera])["width"]
        u = float(polygon[:, 0].mean())
        region = "left" if u < width / 3 else "right" if u > 2 * width / 3 else "centre"
        out[token] = (name, camera, region)
    return out


def annotate_sample(nusc, sample_token: str, settings: Annotation, stats: Counter) -> dict | None:
    sample = nusc.get("sample", sample_token)
    history = sample_history(nusc, sample_token, settings.window)
    frame = EgoFrame.at_sample(nusc, sample_token)
    ego_track, ego_mask = ego_window(nusc, history, frame)
    if ego_mask.sum() < settings.min_track_frames:
        stats["samples_skipped_short_history"] += 1
        return None
    times = np.array([nusc.get("sample", t)["timestamp"] / 1e6 if t else np.nan for t in history])

    candidates = []
    for token in sample["anns"]:
        ann = nusc.get("sample_annotation", token)
        name = category_to_detection_name(ann["category_name"])
        if name is None or int(ann["visibility_token"]) < settings.min_visibility:
            continue
        position = frame.points(np.array([ann["translation"]]))[0]
        distance = float(np.hypot(*position[:2]))
        if distance <= settings.max_range_m:
            candidates.append((distance, token, CLASS_WORDS[name]))
    candidates.sort()
    tracks, masks, chosen = [], [], []
    for _distance, token, word in candidates:
        track, mask = annotation_window(nusc, instance_history(nusc, token, settings.window), history, frame)
        if mask.sum() < settings.min_track_frames:
            stats["objects_skipped_short_track"] += 1
            continue
        tracks.append(track)
        masks.append(mask)
        chosen.append((token, word))
        if len(chosen) == settings.max_objects:
            break
    if settings.colour.enabled:
        colours = _object_colours(nusc, sample, [t for t, _ in chosen], settings)
    else:
        colours = {token: (None, None, None) for token, _ in chosen}

    rules = settings  # the kinematics thresholds are the section's own fields
    turns, qa = [], []

    def ask(template: str, question: str, answer: str, target) -> None:
        turns.extend(
            [
                {"from": "human", "value": "<image>\n" + question if not turns else question},
                {"from": "gpt", "value": answer},
            ]
        )
        qa.append({"id": f"{sample_token}_{len(qa)}", "template": template, "target": target})
        stats[f"template:{template}"] += 1

    objects = []
    for slot, ((token, word), track, mask) in enumerate(zip(chosen, tracks, masks)):
        name, camera, region = colours[token]
        sector = ego_sector(*track[-1, :2])
        description = f"{name} {word} to the {sector}" if name else f"{word} to the {sector}"
        ann = nusc.get("sample_annotation", token)
        objects.append(
            {
                "instance_token": ann["instance_token"],
                "annotation_token": token,
                "class": word,
                "colour": name,
                "camera": camera,
                "region": region,
                "description": description,
            }
        )
        stats[f"class:{word}"] += 1
        stats[f"colour:{name}"] += 1
        t, xy = times[mask], track[mask, :2]
        status = acceleration_status(t, xy, rules)
        direction = relative_direction(t, xy, rules)
        stats[f"acceleration:{status}"] += 1
        stats[f"direction:{direction}"] += 1
        ask(
            "object_speed",
            OBJECT_TEMPLATES["object_speed"].format(obj=description),
            _speed_answer(average_speed(t, xy)),
            slot,
        )
        ask(
            "object_acceleration",
            OBJECT_TEMPLATES["object_acceleration"].format(obj=description),
            ACCELERATION_ANSWERS[status],
            slot,
        )
        ask(
            "object_direction",
            OBJECT_TEMPLATES["object_direction"].format(obj=description),
            DIRECTION_ANSWERS[direction],
            slot,
        )
        ask(
            "object_prediction",
            OBJECT_TEMPLATES["object_prediction"].format(obj=description),
            _position_answer(predict_position(t, xy, rules)),
            slot,
        )
    t, xy = times[ego_mask], ego_track[ego_mask, :2]
    ask("ego_speed", EGO_TEMPLATES["ego_speed"], _speed_answer(average_speed(t, xy)), "ego")
    status = acceleration_status(t, xy, rules)
    stats[f"ego_acceleration:{status}"] += 1
    ask("ego_acceleration", EGO_TEMPLATES["ego_acceleration"], ACCELERATION_ANSWERS[status], "ego")
    ask("ego_prediction", EGO_TEMPLATES["ego_prediction"], _position_answer(predict_position(t, xy, rules)), "ego")
    stats["samples"] += 1

    images = [nusc.get("sample_data", sample["data"][camera])["filename"] for camera in CAMERAS]
    return {
        "id": sample_token,
        "sample_token": sample_token,
        "scene_token": sample["scene_token"],
        "image": images,
        "ego_track": np.round(ego_track, 3).tolist(),
        "ego_mask": ego_mask.tolist(),
        "object_tracks": [np.round(tr, 3).tolist() for tr in tracks],
        "object_mask": [m.tolist() for m in masks],
        "objects": objects,
        "conversations": turns,
        "qa": qa,
    }


def annotate_scene(nusc, scene_token: str, settings: Annotation) -> tuple[list[dict], Counter]:
    stats: Counter = Counter()
    records = []
    token = nusc.get("scene", scene_token)["first_sample_token"]
    while token:
        record = annotate_sample(nusc, token, settings, stats)
        if record is not None:
            records.append(record)
        token = nusc.get("sample", token)["next"]
    return records, stats


_WORKER_STATE: dict = {}


def _scene_job(scene_token: str):
    return annotate_scene(_WORKER_STATE["nusc"], scene_token, _WORKER_STATE["settings"])


def annotate(
    nusc, scene_tokens: list[str], settings: Annotation, workers: int, progress: bool = True
) -> tuple[list[dict], Counter]:
    """All scenes, in order. workers > 1 forks a process pool that shares the devkit's tables."""
    results = []
    bar = tqdm(
        total=len(scene_tokens), desc="annotation scenes", disable=None if progress else True
    )  # None: bars only on a terminal
    if workers <= 1:
        for token in scene_tokens:
            results.append(annotate_scene(nusc, token, settings))
            bar.update()
    else:
        # An executor, not multiprocessing.Pool: a worker that dies fails the stage here (Pool's
        # imap would wait for its result forever), and its shutdown waits for clean worker exits.
        _WORKER_STATE.update(nusc=nusc, settings=settings)
        try:
            with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("fork")) as pool:
                for result in pool.map(_scene_job, scene_tokens):
                    results.append(result)
                    bar.update()
        except BrokenProcessPool as err:
            raise StageFailure(
                f"an annotation worker process died ({err}); nothing was written. "
                "annotation.workers: 1 runs the scenes in this process"
            ) from err
        finally:
            _WORKER_STATE.clear()
    bar.close()
    records = [record for scene_records, _ in results for record in scene_records]
    stats = sum((scene_stats for _, scene_stats in results), Counter())
    return records, stats
