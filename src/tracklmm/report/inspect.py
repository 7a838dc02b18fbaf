"""Pictures of one key frame for notebooks/inspect_tracks.ipynb: the six cameras with projected GT
and tracker boxes and the questions' c-tags, and a bird's-eye view of the key-object windows.

Projection is the devkit's (Box.translate / rotate / render with the camera intrinsic).
"""

from __future__ import annotations

import numpy as np
from pyquaternion import Quaternion

from tracklmm.data.ctag import parse_ctags
from tracklmm.data.geometry import CAMERAS
from tracklmm.images import open_image


def _to_camera(nusc, sample_data: dict, box):
    """A devkit Box in global coordinates -> the camera's frame (in place)."""
    pose = nusc.get("ego_pose", sample_data["ego_pose_token"])
    calib = nusc.get("calibrated_sensor", sample_data["calibrated_sensor_token"])
    box.translate(-np.array(pose["translation"]))
    box.rotate(Quaternion(pose["rotation"]).inverse)
    box.translate(-np.array(calib["translation"]))
    box.rotate(Quaternion(calib["rotation"]).inverse)
    return box, np.array(calib["camera_intrinsic"])


def tracker_boxes(frame_boxes):
    """FrameBoxes (global) -> devkit Boxes named by tracking id."""
    # the devkit (matplotlib, cv2: ~1.5 s) only where its tables or evaluations are used
    from nuscenes.utils.data_classes import Box

    return [
        Box(
            frame_boxes.translation[i],
            frame_boxes.size[i],
            Quaternion(axis=[0, 0, 1], angle=float(frame_boxes.yaw[i])),
            name=str(frame_boxes.track_id[i]) if frame_boxes.track_id is not None else str(frame_boxes.name[i]),
        )
        for i in range(len(frame_boxes))
    ]


def camera_figure(nusc, sample_token: str, tracks=None, questions: list[str] = (), dataroot=None):
    """2 x 3 grid: GT boxes green, tracker boxes orange, c-tags of the questions as red crosses."""
    # matplotlib only where a figure is drawn
    import matplotlib.pyplot as plt
    from nuscenes.utils.geometry_utils import BoxVisibility, box_in_image

    sample = nusc.get("sample", sample_token)
    tags = [tag for q in questions for tag in parse_ctags(q)]
    fig, axes = plt.subplots(2, 3, figsize=(15, 6))
    for ax, camera in zip(axes.flat, CAMERAS):
        sd = nusc.get("sample_data", sample["data"][camera])
        with open_image(f"{dataroot or nusc.dataroot}/{sd['filename']}") as image:
            ax.imshow(image.convert("RGB"))
            size = (image.width, image.height)
        for ann in sample["anns"]:
            box, K = _to_camera(nusc, sd, nusc.get_box(ann))
            if box_in_image(box, K, size, vis_level=BoxVisibility.ANY):
                box.render(ax, view=K, normalize=True, colors=("g", "g", "g"), linewidth=1)
        for box in tracker_boxes(tracks) if tracks is not None else []:
            box, K = _to_camera(nusc, sd, box)
            if box_in_image(box, K, size, vis_level=BoxVisibility.ANY):
                box.render(ax, view=K, normalize=True, colors=("orange", "orange", "orange"), linewidth=1)
        for tag in tags:
            if tag.camera == camera:
                ax.plot(tag.u, tag.v, "rx", markersize=10, mew=2)
                ax.text(tag.u + 10, tag.v - 10, f"c{tag.object_id}", color="red", fontsize=9)
        ax.set_xlim(0, size[0])
        ax.set_ylim(size[1], 0)
        ax.set_title(camera, fontsize=9)
        ax.axis("off")
    fig.tight_layout()
    return fig


def bev_figure(windows, qa_id: str):
    """Ego and key-object trajectories over the window, GT and tracker side by side (ego frame,
    x forward, y left; the question's first slot, its named object, drawn thicker)."""
    # matplotlib only where a figure is drawn
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 5), sharex=True, sharey=True)
    for ax, source in zip(axes, ("gt", "tracker")):
        arrays = windows.example(qa_id, source)
        ego = arrays["ego"][arrays["ego_mask"]]
        ax.plot(-ego[:, 1], ego[:, 0], "k.-", label="ego")
        for slot, (track, mask) in enumerate(zip(arrays["objects"], arrays["object_mask"])):
            if mask.any():
                points = track[mask]
                ax.plot(-points[:, 1], points[:, 0], ".-", linewidth=3 if slot == 0 else 1, label=f"slot {slot}")
                ax.annotate(str(slot), (-points[-1, 1], points[-1, 0]))
        ax.set_title(f"{source} tracks", fontsize=10)
        ax.set_xlabel("-y (m, right)")
        ax.set_aspect("equal", adjustable="box")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("x (m, forward)")
    axes[1].legend(fontsize=7, loc="best")
    fig.tight_layout()
    return fig
