"""Benchmark (not a test): write nuScenes-trainval-scale synthetic metadata and time it.

    python bench/world_scale.py --scenes 850 --samples 40 [--lidar] [--out /tmp/world]

Writes the tables, splits, DriveLM QAs and truth without camera images (the --no-images path of
the prepare stage), then loads the result with the devkit, and prints one JSON line of timings.
"""

from __future__ import annotations

import argparse
import json
import resource
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))

from tracklmm import env

env.configure()

from tracklmm.config import load_params  # noqa: E402
from tracklmm.data.nuscenes_db import open_nuscenes  # noqa: E402
from tracklmm.synthetic.world import generate_world  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--scenes", type=int, default=850)
    parser.add_argument("--samples", type=int, default=40)
    parser.add_argument("--lidar", action="store_true", help="also write the .pcd.bin files")
    parser.add_argument("--out", default=None)
    args = parser.parse_args()
    params = load_params(Path(__file__).resolve().parents[1] / "params.yaml")
    train = max(1, round(args.scenes * 0.82))
    val = max(1, round(args.scenes * 0.18))
    world = params.prepare.synthetic.model_copy(
        update={
            "scenes": params.prepare.synthetic.scenes.model_copy(
                update={"train": train, "val": val, "test": args.scenes - train - val, "base": 0}
            ),
            "samples_per_scene": args.samples,
            "write_images": False,
            "write_lidar": args.lidar,
        }
    )
    out = Path(args.out or tempfile.mkdtemp(prefix="world_scale_"))
    start = time.perf_counter()
    counts = generate_world(world, params.seed, out, progress=False)
    generated = time.perf_counter() - start
    start = time.perf_counter()
    open_nuscenes(out / "nuscenes", world.version)
    loaded = time.perf_counter() - start
    print(
        json.dumps(
            {
                "scenes": args.scenes,
                "samples_per_scene": args.samples,
                **counts,
                "generate_s": round(generated, 1),
                "devkit_load_s": round(loaded, 1),
                "key_samples_per_s": round(counts["samples"] / generated, 1),
                "peak_rss_gb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20, 2),
                "out": str(out),
            }
        )
    )


if __name__ == "__main__":
    main()
