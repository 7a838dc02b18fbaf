"""Track windows in the model's input convention (DESIGN.md, "Tracks as model input").

Per frame (x, y, z, vx, vy) in the *current* ego frame (metres, m/s; velocity is the ground-frame
velocity expressed in ego axes, not relative to the moving ego), frames oldest first, the last
frame being the question's; frames without data are zero with mask False.
"""

from __future__ import annotations

import numpy as np

from tracklmm.data.geometry import matmul, rotation_matrix

FEATURES = 5  # x, y, z, vx, vy


def sample_ego_pose(nusc, sample_token: str) -> dict:
    """A key frame's ego pose record: its LIDAR_TOP sample's, nuScenes' habit."""
    sample = nusc.get("sample", sample_token)
    return nusc.get("ego_pose", nusc.get("sample_data", sample["data"]["LIDAR_TOP"])["ego_pose_token"])


class EgoFrame:
    """Global -> ego transform of one ego pose record ({translation, rotation})."""

    def __init__(self, pose: dict):
        self.rotation = rotation_matrix(pose["rotation"])
        self.translation = np.asarray(pose["translation"], dtype=float)

    @classmethod
    def at_sample(cls, nusc, sample_token: str) -> EgoFrame:
        return cls(sample_ego_pose(nusc, sample_token))

    def points(self, xyz: np.ndarray) -> np.ndarray:
        return matmul(np.asarray(xyz, dtype=float) - self.translation, self.rotation)

    def vectors(self, vxy: np.ndarray) -> np.ndarray:
        v = np.zeros((len(vxy), 3))
        v[:, :2] = vxy
        return matmul(v, self.rotation)[:, :2]


def sample_history(nusc, sample_token: str, length: int) -> list[str | None]:
    """The sample tokens of the window ending at sample_token, oldest first (None before the scene)."""
    tokens: list[str | None] = [sample_token]
    while len(tokens) < length:
        prev = nusc.get("sample", tokens[0])["prev"] if tokens[0] else ""
        tokens.insert(0, prev or None)
    return tokens


def ego_window(nusc, history: list[str | None], frame: EgoFrame) -> tuple[np.ndarray, np.ndarray]:
    """The ego over the window of key frames ``history`` (see ``ego_track``)."""
    poses = [
        (nusc.get("sample", token)["timestamp"], sample_ego_pose(nusc, token)) if token else None for token in history
    ]
    return ego_track(poses, frame)


def ego_track(poses: list[tuple[int, dict] | None], frame: EgoFrame) -> tuple[np.ndarray, np.ndarray]:
    """Ego positions over a window of (timestamp in microseconds, ego pose record), oldest first
    (None: no frame), with velocities from finite differences of the poses."""
    track = np.zeros((len(poses), FEATURES))
    mask = np.array([pose is not None for pose in poses])
    present = [pose for pose in poses if pose is not None]
    times = np.array([timestamp / 1e6 for timestamp, _ in present])
    local = frame.points(np.array([pose["translation"] for _, pose in present]))
    track[mask, :3] = local
    if len(times) >= 2:
        track[mask, 3:5] = np.gradient(local[:, :2], times, axis=0)
    return track, mask


def annotation_window(
    nusc, instance_annotations: dict[str, str], history: list[str | None], frame: EgoFrame
) -> tuple[np.ndarray, np.ndarray]:
    """One GT object over the window: instance_annotations maps sample token -> annotation token."""
    track = np.zeros((len(history), FEATURES))
    mask = np.zeros(len(history), dtype=bool)
    for slot, token in enumerate(history):
        ann_token = instance_annotations.get(token) if token else None
        if ann_token is None:
            continue
        ann = nusc.get("sample_annotation", ann_token)
        track[slot, :3] = frame.points(np.array([ann["translation"]]))[0]
        track[slot, 3:5] = frame.vectors(np.nan_to_num(nusc.box_velocity(ann_token)[:2])[None])[0]
        mask[slot] = True
    return track, mask


def instance_history(nusc, ann_token: str, length: int) -> dict[str, str]:
    """sample token -> annotation token for an instance, walking `prev` from ann_token."""
    out = {}
    token = ann_token
    while token and len(out) < length:
        ann = nusc.get("sample_annotation", token)
        out[ann["sample_token"]] = token
        token = ann["prev"]
    return out
