"""Benchmark (not a test): parameter counts and exact FLOPs per prompt at a model preset.

    python bench/model_flops.py --preset paper --prompt-tokens 128

Builds the model on the meta device (no weights, no memory) and counts one prompt's prefill
with torch's FlopCounterMode for the image, video and tracks variants; prints one JSON line.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))

from tracklmm import env

env.configure()

from tracklmm.model.config import load_preset  # noqa: E402
from tracklmm.model.flops import build_on_meta, prompt_flops  # noqa: E402
from tracklmm.model.lmm import parameter_counts  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--preset", default="paper")
    parser.add_argument("--prompt-tokens", type=int, default=128)
    args = parser.parse_args()
    cfg = load_preset(args.preset)
    model = build_on_meta(cfg)
    trainable = {}
    for phase in ("pretraining", "finetuning", "base"):
        names = set(model.phase_parameter_names(phase))
        trainable[phase] = sum(p.numel() for n, p in model.named_parameters() if n in names)
    flops = {
        variant: prompt_flops(cfg.with_changes(variant=variant), args.prompt_tokens)
        for variant in ("image", "video", "tracks")
    }
    print(
        json.dumps(
            {
                "preset": args.preset,
                "prompt_tokens": args.prompt_tokens,
                "parameters": parameter_counts(model),
                "trainable": trainable,
                "flops": flops,
                "tracks_over_image": flops["tracks"]["total"] / flops["image"]["total"],
                "video_over_image": flops["video"]["total"] / flops["image"]["total"],
            }
        )
    )


if __name__ == "__main__":
    main()
