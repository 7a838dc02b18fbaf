"""Benchmark (not a test): Algorithm-1 annotation rate, key samples / s, with 1 and 2 workers.

    python bench/annotation_rate.py --world /tmp/world_scale_x    (metadata-only world from world_scale.py)
    python bench/annotation_rate.py --world data/prepared --colour  (a world with images: the colour step)

Annotates every scene of the world with the params.yaml rules (no colour unless --colour: a
metadata-only world has no images) and prints one JSON line: key samples / s per worker count,
the devkit load time apart, and the whole-trainval estimate (850 x 40 key samples).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))

from tracklmm import env

env.configure()

from tracklmm.annotation.generate import annotate  # noqa: E402
from tracklmm.config import load_params  # noqa: E402
from tracklmm.data.nuscenes_db import open_nuscenes  # noqa: E402

TRAINVAL_KEY_SAMPLES = 850 * 40


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--world", required=True, help="a prepare out_dir (holds nuscenes/<version>)")
    parser.add_argument("--colour", action="store_true", help="with the colour step (needs the camera images)")
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    args = parser.parse_args()
    params = load_params(Path(__file__).resolve().parents[1] / "params.yaml")
    version = params.prepare.synthetic.version
    start = time.perf_counter()
    nusc = open_nuscenes(Path(args.world) / "nuscenes", version)
    result = {
        "world": args.world,
        "colour": args.colour,
        "scenes": len(nusc.scene),
        "key_samples": len(nusc.sample),
        "devkit_load_s": round(time.perf_counter() - start, 1),
    }
    annotation = params.annotation
    settings = annotation.model_copy(update={"colour": annotation.colour.model_copy(update={"enabled": args.colour})})
    for workers in args.workers:
        start = time.perf_counter()
        annotate(nusc, [s["token"] for s in nusc.scene], settings, workers, progress=False)
        rate = len(nusc.sample) / (time.perf_counter() - start)
        result[f"workers_{workers}_key_samples_per_s"] = round(rate, 1)
        result[f"workers_{workers}_trainval_estimate_s"] = round(TRAINVAL_KEY_SAMPLES / rate, 1)
    print(json.dumps(result))


if __name__ == "__main__":
    main()
