"""One key frame of the prepared data as an observation, the served model's input:
``python -m tracklmm.observe --scene scene-0003 --frame 6 --out frame.json``.

The observation (tracklmm/inputs/observation.py) holds the frame's six images, the rig, the ego
poses of the track window before it and, per frame, the tracking stage's detections (our
tracker then runs inside the model) or its tracks. Send it as ``{"question": ...,
"observation": <the file's text>}`` to ``mlflow models serve``, or ask with ``python -m
tracklmm.ask --observation frame.json``. An existing ``--out`` is never overwritten.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from tracklmm import env
from tracklmm.cli import guarded
from tracklmm.config import load_params
from tracklmm.data.index import load_index
from tracklmm.errors import InputError
from tracklmm.inputs.observation import BOX_KINDS, observation_from_dataset
from tracklmm.io import write_json
from tracklmm.layout import upstream
from tracklmm.tracking.detections import read_results


def main(argv: list[str] | None = None) -> int:
    env.configure()
    parser = argparse.ArgumentParser(prog="python -m tracklmm.observe", description=__doc__.splitlines()[0])
    parser.add_argument("--scene", required=True, help="scene name (scene-0003) or token")
    parser.add_argument("--frame", required=True, help="0-based key-frame number in the scene, or a sample token")
    parser.add_argument("--out", required=True, help="the observation JSON to write (never overwritten)")
    parser.add_argument("--boxes", choices=BOX_KINDS, default="detections", help="per frame (default detections)")
    parser.add_argument("--frames", type=int, help="key frames ending at --frame (default: the track window)")
    parser.add_argument("--params", default="params.yaml")
    parser.add_argument("--debug", action="store_true", help="show the traceback of an error")
    args = parser.parse_args(argv)

    def body():
        out = Path(args.out)
        if out.exists():
            raise InputError("exists: give another --out (nothing is overwritten)", file=out)
        params = load_params(args.params)
        frames = params.tracking.key_objects.window if args.frames is None else args.frames
        if frames < 1:
            raise InputError("must be at least 1", field="--frames")
        paths = upstream(params)
        index = load_index(paths.index)
        nusc = index.open_nuscenes()
        sample = index.find_sample(nusc, args.scene, args.frame)
        boxes_file = paths.tracking_dir / f"{args.boxes}.json"
        if not boxes_file.is_file():
            raise InputError(f"no {args.boxes} here (run the tracking stage first)", file=boxes_file)
        boxes = read_results(boxes_file, tracking=args.boxes == "tracks")["results"]
        write_json(
            out,
            observation_from_dataset(nusc, index.dataroot, sample, frames=frames, boxes=boxes, box_kind=args.boxes),
        )
        print(f"{out}: {args.scene} frame {args.frame}, {frames} key frames at most, {args.boxes}")

    return guarded("observe", body, debug=args.debug)


if __name__ == "__main__":
    sys.exit(main())
