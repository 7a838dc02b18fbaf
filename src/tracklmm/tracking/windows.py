"""Track windows in the model's input convention (DESIGN.md, "Tracks as model input").

Per frame (x, y, z, vx, vy) in the *current* ego frame (metres, m/s; velocity is the ground-frame
velocity expressed in ego axes, not relative to the moving ego), frames oldest first, the last
frame being the question's; frames without data are zero with mask False.
"""

from __future__ import annotations

import numpy as np

from tracklmm.data.geometry import matmul, rotation_matrix

FEATURES = 5  # x, y, z, vx, vy


class EgoFrame:
    """Global -> ego transform at one sample (the LIDAR_TOP key-frame ego pose, nuScenes' habit)."""

    def __init__(self, nusc, sample_token: str):
        sample = nusc.get("sample", sample_token)
        pose = nusc.get("ego_pose", nusc.get("sample_data", sample["data"]["LIDAR_TOP"])["ego_pose_token"])
        self.rotation = rotation_matrix(pose["rotation"])
        self.translation = np.asarray(pose["translation"], dtype=float)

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
    """Ego positions over the window with velocities from finite differences of the poses."""
    track = np.zeros((len(history), FEATURES))
    mask = np.array([token is not None for token in history])
    times, positions = [], []
    for token in history:
        if token is None:
            continue
        sample = nusc.get("sample", token)
        pose = nusc.get("ego_pose", nusc.get("sample_data", sample["data"]["LIDAR_TOP"])["ego_pose_token"])
        times.append(sample["timestamp"] / 1e6)
        positions.append(pose["translation"])
    local = frame.points(np.array(positions))
    track[mask, :3] = local
    if len(times) >= 2:
        track[mask, 3:5] = np.gradient(local[:, :2], np.array(times), axis=0)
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
