"""Boxes of one sample as arrays, and the nuScenes result-file records they come from / go to."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import shapely
from pyquaternion import Quaternion

DETECTION_CLASSES = (
    "car",
    "truck",
    "bus",
    "trailer",
    "construction_vehicle",
    "pedestrian",
    "motorcycle",
    "bicycle",
    "barrier",
    "traffic_cone",
)
TRACKING_CLASSES = ("bicycle", "bus", "car", "motorcycle", "pedestrian", "trailer", "truck")
MAX_BOXES_PER_SAMPLE = 500


@dataclass
class FrameBoxes:
    """N boxes in global coordinates: centres (N, 3), sizes [w, l, h] (N, 3), yaw (N,),
    velocity (N, 2), class names (N,), scores (N,), and tracking ids when they are tracks."""

    translation: np.ndarray
    size: np.ndarray
    yaw: np.ndarray
    velocity: np.ndarray
    name: np.ndarray
    score: np.ndarray
    track_id: np.ndarray | None = None

    @classmethod
    def empty(cls) -> FrameBoxes:
        return cls(
            np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), np.zeros((0, 2)), np.array([], dtype=object), np.zeros(0)
        )

    def __len__(self) -> int:
        return len(self.score)

    def subset(self, keep) -> FrameBoxes:
        return FrameBoxes(
            self.translation[keep],
            self.size[keep],
            self.yaw[keep],
            self.velocity[keep],
            self.name[keep],
            self.score[keep],
            None if self.track_id is None else self.track_id[keep],
        )

    def of_tracking_classes(self) -> FrameBoxes:
        """The boxes of the classes nuScenes tracks (a detector's barriers and cones go)."""
        return self.subset(np.isin(self.name.astype(str), TRACKING_CLASSES))

    @classmethod
    def from_records(cls, records: list[dict], name_key: str, score_key: str, id_key: str | None = None) -> FrameBoxes:
        if not records:
            out = cls.empty()
            if id_key:
                out.track_id = np.array([], dtype=object)
            return out
        return cls(
            translation=np.array([r["translation"] for r in records], dtype=float),
            size=np.array([r["size"] for r in records], dtype=float),
            yaw=np.array([Quaternion(r["rotation"]).yaw_pitch_roll[0] for r in records]),
            velocity=np.array([r["velocity"][:2] for r in records], dtype=float),
            name=np.array([r[name_key] for r in records], dtype=object),
            score=np.array([r[score_key] for r in records], dtype=float),
            track_id=np.array([r[id_key] for r in records], dtype=object) if id_key else None,
        )

    def records(self, sample_token: str, tracking: bool) -> list[dict]:
        out = []
        for i in range(len(self)):
            record = {
                "sample_token": sample_token,
                "translation": [round(float(v), 4) for v in self.translation[i]],
                "size": [round(float(v), 4) for v in self.size[i]],
                "rotation": [round(float(v), 6) for v in Quaternion(axis=[0, 0, 1], angle=float(self.yaw[i])).elements],
                "velocity": [round(float(v), 4) for v in self.velocity[i]],
            }
            if tracking:
                record.update(
                    tracking_id=str(self.track_id[i]),
                    tracking_name=str(self.name[i]),
                    tracking_score=round(float(self.score[i]), 4),
                )
            else:
                record.update(
                    detection_name=str(self.name[i]), detection_score=round(float(self.score[i]), 4), attribute_name=""
                )
            out.append(record)
        return out


def bev_corners(translation: np.ndarray, size: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """Bird's-eye-view box corners (N, 4, 2)."""
    half_l, half_w = size[:, 1] / 2, size[:, 0] / 2
    local = np.stack(
        [
            np.stack([half_l, half_w], -1),
            np.stack([-half_l, half_w], -1),
            np.stack([-half_l, -half_w], -1),
            np.stack([half_l, -half_w], -1),
        ],
        1,
    )
    c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    x = local[..., 0] * c - local[..., 1] * s + translation[:, None, 0]
    y = local[..., 0] * s + local[..., 1] * c + translation[:, None, 1]
    return np.stack([x, y], -1)


def bev_iou(boxes: FrameBoxes) -> np.ndarray:
    """Pairwise bird's-eye-view IoU of rotated boxes (N, N), through shapely's vectorised ops."""

    polygons = shapely.polygons(bev_corners(boxes.translation, boxes.size, boxes.yaw))
    inter = shapely.area(shapely.intersection(polygons[:, None], polygons[None, :]))
    areas = shapely.area(polygons)
    union = areas[:, None] + areas[None, :] - inter
    return np.where(union > 0, inter / np.maximum(union, 1e-12), 0.0)


def nms_bev(boxes: FrameBoxes, iou_threshold: float) -> np.ndarray:
    """Class-agnostic greedy NMS in bird's-eye view: indices kept, highest score first."""
    if len(boxes) == 0:
        return np.zeros(0, dtype=int)
    order = np.argsort(-boxes.score, kind="stable")
    iou = bev_iou(boxes)
    suppressed = np.zeros(len(boxes), dtype=bool)
    kept = []
    for i in order:  # one pass per kept box; each suppresses its overlaps at once
        if suppressed[i]:
            continue
        kept.append(i)
        suppressed |= iou[i] > iou_threshold
    return np.array(kept, dtype=int)
