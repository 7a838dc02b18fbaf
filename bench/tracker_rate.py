"""Benchmark (not a test): tracker frames / s at a given number of detections per frame.

    python bench/tracker_rate.py --detections 200 --frames 200

Objects move on straight lines at nuScenes-like density around the ego; each frame's detections
carry position and velocity noise and a few misses. One process, one scene, greedy and
Hungarian, CenterPoint and Kalman motion; prints one JSON line with the median of 3 runs.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))

from tracklmm.config import TrackerSettings
from tracklmm.tracking.boxes import TRACKING_CLASSES, FrameBoxes
from tracklmm.tracking.tracker import track_scene

GATES = {"car": 4.0, "truck": 4.0, "bus": 5.5, "trailer": 3.0, "pedestrian": 1.0, "motorcycle": 13.0, "bicycle": 3.0}


def scene(n_objects: int, n_frames: int, rng: np.random.Generator) -> list[tuple[float, FrameBoxes]]:
    start = rng.uniform(-60, 60, (n_objects, 2))
    velocity = rng.normal(0, 4, (n_objects, 2))
    names = np.array(rng.choice(TRACKING_CLASSES, n_objects), dtype=object)
    frames = []
    for k in range(n_frames):
        t = 0.5 * k
        seen = rng.random(n_objects) > 0.05
        xy = start + velocity * t + rng.normal(0, 0.15, (n_objects, 2))
        frames.append(
            (
                t,
                FrameBoxes(
                    np.column_stack([xy, np.ones(n_objects)])[seen],
                    np.tile([1.9, 4.5, 1.6], (seen.sum(), 1)),
                    np.zeros(seen.sum()),
                    (velocity + rng.normal(0, 0.3, velocity.shape))[seen],
                    names[seen],
                    rng.uniform(0.3, 1.0, n_objects)[seen],
                ),
            )
        )
    return frames


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--detections", type=int, default=200)
    parser.add_argument("--frames", type=int, default=200)
    args = parser.parse_args()
    frames = scene(args.detections, args.frames, np.random.default_rng(0))
    result = {"detections_per_frame": args.detections, "frames": args.frames}
    for matching in ("greedy", "hungarian"):
        for motion in ("centerpoint", "kalman"):
            config = TrackerSettings(gates=GATES, max_age=3, matching=matching, motion=motion)
            times = []
            for _ in range(3):
                start = time.perf_counter()
                track_scene(frames, config)
                times.append(time.perf_counter() - start)
            result[f"{matching}_{motion}_frames_per_s"] = round(args.frames / float(np.median(times)), 1)
    print(json.dumps(result))


if __name__ == "__main__":
    main()
