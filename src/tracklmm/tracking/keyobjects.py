"""Per-question key-object trajectories, from GT annotations and from tracker tracks.

For a question at key frame s: the candidate pool of a source is every object of s within range
(tracker tracks: score >= ``min_score``, then class-agnostic bird's-eye-view NMS at ``nms_iou``)
with its window of ``window`` frames ending at s. A question keeps up to ``max_objects`` of them:
those its c-tags name, first and in the order named (a tag's camera and pixel are matched to the pool
object whose 3-D centre projects nearest to it inside that camera's image, within ``ctag_max_px``:
a tag on an object no tracker tracks names none), then, to fill up, the nearest to the ego.

The file stores each frame's pools once and, per QA id, the chosen pool indices for GT and for
the tracker, so training can mix the two per sample without rerunning this stage.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from tracklmm.config import KeyObjects
from tracklmm.data.ctag import CTag
from tracklmm.data.geometry import matmul, rotation_matrix
from tracklmm.errors import InputError
from tracklmm.io import read_json
from tracklmm.tracking.boxes import FrameBoxes, nms_bev
from tracklmm.tracking.windows import (
    FEATURES,
    EgoFrame,
    annotation_window,
    ego_window,
    instance_history,
    sample_history,
)


@dataclass
class Pool:
    ids: list[str]  # instance tokens (GT) or tracking ids (tracker)
    tracks: np.ndarray  # (N, window, 5), current ego frame
    mask: np.ndarray  # (N, window)
    centers: np.ndarray  # (N, 3) global, at the question's frame

    @property
    def distance(self) -> np.ndarray:
        return np.hypot(self.tracks[:, -1, 0], self.tracks[:, -1, 1])

    def as_json(self) -> dict:
        return {
            "ids": self.ids,
            "tracks": np.round(self.tracks, 3).tolist(),
            "mask": self.mask.tolist(),
            "centers": np.round(self.centers, 3).tolist(),
        }


def _empty_pool(window: int) -> Pool:
    return Pool([], np.zeros((0, window, FEATURES)), np.zeros((0, window), dtype=bool), np.zeros((0, 3)))


def gt_pool(nusc, sample_token: str, history: list, frame: EgoFrame, cfg: KeyObjects) -> Pool:
    # the devkit (matplotlib, cv2: ~1.5 s) only where its tables or evaluations are used
    from nuscenes.eval.detection.utils import category_to_detection_name

    pool = _empty_pool(cfg.window)
    items = []
    for ann_token in nusc.get("sample", sample_token)["anns"]:
        ann = nusc.get("sample_annotation", ann_token)
        if category_to_detection_name(ann["category_name"]) is None:
            continue
        if np.hypot(*frame.points(np.array([ann["translation"]]))[0, :2]) > cfg.max_range_m:
            continue
        track, mask = annotation_window(nusc, instance_history(nusc, ann_token, cfg.window), history, frame)
        items.append((ann["instance_token"], track, mask, ann["translation"]))
    if items:
        pool = Pool(
            [i[0] for i in items],
            np.stack([i[1] for i in items]),
            np.stack([i[2] for i in items]),
            np.array([i[3] for i in items], dtype=float),
        )
    return pool


def tracker_pool(
    tracks_by_sample: dict[str, FrameBoxes], sample_token: str, history: list, frame: EgoFrame, cfg: KeyObjects
) -> Pool:
    current = tracks_by_sample[sample_token]
    current = current.subset(current.score >= cfg.min_score)
    current = current.subset(nms_bev(current, cfg.nms_iou))
    near = (
        np.hypot(*frame.points(current.translation)[:, :2].T) <= cfg.max_range_m if len(current) else np.zeros(0, bool)
    )
    current = current.subset(near)
    if len(current) == 0:
        return _empty_pool(cfg.window)
    tracks = np.zeros((len(current), cfg.window, FEATURES))
    mask = np.zeros((len(current), cfg.window), dtype=bool)
    row_of = {str(tid): n for n, tid in enumerate(current.track_id)}
    for slot, token in enumerate(history):
        if token is None:
            continue
        boxes = tracks_by_sample.get(token)
        if boxes is None or len(boxes) == 0:
            continue
        for index, tid in enumerate(boxes.track_id):
            n = row_of.get(str(tid))
            if n is None:
                continue
            tracks[n, slot, :3] = frame.points(boxes.translation[index][None])[0]
            tracks[n, slot, 3:5] = frame.vectors(boxes.velocity[index][None])[0]
            mask[n, slot] = True
    return Pool([str(t) for t in current.track_id], tracks, mask, current.translation.copy())


@dataclass(frozen=True)
class CameraView:
    """One camera at one frame, as projecting into it needs: the ego pose at its capture, its
    calibration (sensor -> ego: translation, rotation, camera_intrinsic) and its image size."""

    ego_pose: dict
    calibration: dict
    width: int
    height: int

    def project(self, centers: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixel coordinates (N, 2) of global points, and whether each lies in front."""
        pose, calib = self.ego_pose, self.calibration
        ego = matmul(centers - np.array(pose["translation"]), rotation_matrix(pose["rotation"]))
        cam = matmul(ego - np.array(calib["translation"]), rotation_matrix(calib["rotation"]))
        K = np.array(calib["camera_intrinsic"])
        depth = cam[:, 2]
        uv = matmul(cam, K.T)[:, :2] / np.maximum(depth, 1e-6)[:, None]
        return uv, depth > 0.1


def camera_view(nusc, sample_token: str, camera: str) -> CameraView:
    sd = nusc.get("sample_data", nusc.get("sample", sample_token)["data"][camera])
    return CameraView(
        nusc.get("ego_pose", sd["ego_pose_token"]),
        nusc.get("calibrated_sensor", sd["calibrated_sensor_token"]),
        sd["width"],
        sd["height"],
    )


def project_to_camera(nusc, sample_token: str, camera: str, centers: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates (N, 2) of global points in a camera of the sample, and whether each lies in front."""
    return camera_view(nusc, sample_token, camera).project(centers)


def match_ctags(views: Callable[[str], CameraView], pool: Pool, tags: list[CTag], max_px: float) -> list[int | None]:
    """For each tag, the pool object whose centre projects nearest to the tag's pixel, if it lies in
    front of that camera (``views(camera)``), inside its image, and within ``max_px`` of the tag;
    else None: a tag on something no tracker tracks (a traffic light, a sign) names no object
    rather than a far one."""
    matches: list[int | None] = []
    for tag in tags:
        if len(pool.ids) == 0:
            matches.append(None)
            continue
        view = views(tag.camera)
        uv, in_front = view.project(pool.centers)
        inside = in_front & (uv[:, 0] >= 0) & (uv[:, 0] < view.width) & (uv[:, 1] >= 0) & (uv[:, 1] < view.height)
        distance = np.where(inside, np.hypot(uv[:, 0] - tag.u, uv[:, 1] - tag.v), np.inf)
        best = int(distance.argmin())
        matches.append(best if distance[best] <= max_px else None)
    return matches


def sample_views(nusc, sample_token: str) -> Callable[[str], CameraView]:
    """``match_ctags``' views of a dataset sample."""
    return lambda camera: camera_view(nusc, sample_token, camera)


def select(pool: Pool, forced: list[int | None], max_objects: int) -> list[int]:
    """Forced objects first, in the order named (c-tags, a question's target), then the nearest
    others, nearest first. The first slot is then the object the question asks about, which a
    pooled trajectory embedding can single out by position. More forced objects than room: the
    first named are kept."""
    chosen = list(dict.fromkeys(i for i in forced if i is not None))[:max_objects]
    for i in np.argsort(pool.distance, kind="stable"):
        if len(chosen) >= max_objects:
            break
        if int(i) not in chosen:
            chosen.append(int(i))
    return chosen


class TrackWindows:
    """Read side of the windows file: padded model inputs per QA id and source."""

    def __init__(self, content: dict, path: str = "track windows"):
        if not (
            isinstance(content, dict)
            and isinstance(content.get("frames"), dict)
            and isinstance(content.get("questions"), dict)
            and all(isinstance(content.get(k), int) and content[k] > 0 for k in ("window", "max_objects"))
        ):
            raise InputError(
                "not a track-windows file (window, max_objects, frames, questions): rerun the tracking stage", file=path
            )
        self.content, self.path = content, path
        self.max_objects = content["max_objects"]
        self.window = content["window"]

    @classmethod
    def load(cls, path: str | Path) -> TrackWindows:
        return cls(read_json(path, what="track windows"), str(path))

    def __contains__(self, qa_id: str) -> bool:
        return qa_id in self.content["questions"]

    def example(self, qa_id: str, source: str) -> dict[str, np.ndarray]:
        """ego (window, 5), ego_mask (window,), objects (max_objects, window, 5), object_mask (max_objects, window)."""
        if qa_id not in self.content["questions"]:
            raise InputError(f"no track windows for QA {qa_id!r}", file=self.path)
        try:
            question = self.content["questions"][qa_id]
            frame = self.content["frames"][question["sample_token"]]
            pool = frame[source]
            if isinstance(pool, str):  # a GT-only split's "tracker" tracks are its GT (tracking.gt_only_splits)
                pool = frame[pool]
            return self._arrays(question[source], frame, pool)
        except (KeyError, IndexError, TypeError, ValueError) as err:
            raise InputError(
                f"broken track windows for this QA ({type(err).__name__}: {err}); rerun the tracking stage",
                file=self.path,
                field=qa_id,
            ) from None

    def _arrays(self, chosen: list[int], frame: dict, pool: dict) -> dict[str, np.ndarray]:
        objects = np.zeros((self.max_objects, self.window, FEATURES), dtype=np.float32)
        mask = np.zeros((self.max_objects, self.window), dtype=bool)
        for slot, index in enumerate(chosen):
            objects[slot] = pool["tracks"][index]
            mask[slot] = pool["mask"][index]
        return {
            "ego": np.array(frame["ego"], dtype=np.float32),
            "ego_mask": np.array(frame["ego_mask"], dtype=bool),
            "objects": objects,
            "object_mask": mask,
        }


def build_frame(
    nusc, sample_token: str, tracks_by_sample: dict[str, FrameBoxes] | None, cfg: KeyObjects
) -> tuple[dict, dict[str, Pool]]:
    history = sample_history(nusc, sample_token, cfg.window)
    frame = EgoFrame.at_sample(nusc, sample_token)
    ego, ego_mask = ego_window(nusc, history, frame)
    pools = {"gt": gt_pool(nusc, sample_token, history, frame, cfg)}
    if tracks_by_sample is not None:
        pools["tracker"] = tracker_pool(tracks_by_sample, sample_token, history, frame, cfg)
    return frame_entry(ego, ego_mask, pools), pools


def frame_entry(ego: np.ndarray, ego_mask: np.ndarray, pools: dict[str, Pool]) -> dict:
    """A frame as the windows file stores it: the ego's window and each source's pool."""
    return {
        "ego": np.round(ego, 3).tolist(),
        "ego_mask": ego_mask.tolist(),
        **{source: pool.as_json() for source, pool in pools.items()},
    }


def question_inputs(
    entry: dict, pool: Pool, source: str, forced: list[int | None], cfg: KeyObjects
) -> tuple[dict[str, np.ndarray], list[str]]:
    """One question's track inputs at a frame (``entry``, ``pool``: ``build_frame``'s) and the
    ids of the objects they hold, slot by slot: as training and evaluation read them."""
    chosen = select(pool, forced, cfg.max_objects)
    question = "question"
    windows = TrackWindows(
        {
            "window": cfg.window,
            "max_objects": cfg.max_objects,
            "frames": {question: entry},
            "questions": {question: {"sample_token": question, source: chosen}},
        }
    )
    return windows.example(question, source), [pool.ids[i] for i in chosen]
