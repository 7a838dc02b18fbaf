"""Benchmark (not a test): CPU wall time per prompt at the tiny preset, image / video / tracks.

    python bench/model_wall.py --prompts 16 --new-tokens 16 --repeats 5

Random weights (time does not depend on them); each prompt's 6 (video: 30) images go through
the frozen CLIP tower, as at inference without the feature cache; greedy generation with the KV
cache. Prints the median seconds per prompt of each variant and the ratios measured in this run.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))

from tracklmm import env

env.configure()

from tracklmm.model.config import load_preset  # noqa: E402
from tracklmm.model.flops import example_batch  # noqa: E402
from tracklmm.model.lmm import TrackLMM  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--preset", default="tiny")
    parser.add_argument("--prompts", type=int, default=16)
    parser.add_argument("--prompt-tokens", type=int, default=128)
    parser.add_argument("--new-tokens", type=int, default=16)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    torch.manual_seed(0)
    seconds = {}
    for variant in ("image", "video", "tracks"):
        cfg = load_preset(args.preset).with_changes(variant=variant)
        model = TrackLMM(cfg).eval()
        one = example_batch(cfg, args.prompt_tokens, device="cpu")
        batch = {k: v.expand(args.prompts, *v.shape[1:]).clone() for k, v in one.items()}
        batch["input_ids"] = torch.randint(4, cfg.llm.vocab_size, batch["input_ids"].shape)
        runs = []
        for _ in range(args.repeats + 1):  # the first run warms up
            start = time.perf_counter()
            model.generate(batch, max_new_tokens=args.new_tokens, eos_token_id=None, pad_token_id=0)
            runs.append((time.perf_counter() - start) / args.prompts)
        seconds[variant] = statistics.median(runs[1:])
    print(
        json.dumps(
            {
                "preset": args.preset,
                "prompts": args.prompts,
                "new_tokens": args.new_tokens,
                "s_per_prompt": {k: round(v, 5) for k, v in seconds.items()},
                "tracks_over_image": round(seconds["tracks"] / seconds["image"], 3),
                "video_over_image": round(seconds["video"] / seconds["image"], 3),
            }
        )
    )


if __name__ == "__main__":
    main()
