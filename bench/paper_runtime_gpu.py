"""Benchmark for a GPU machine (not a test): per-prompt generation time at the `paper` preset with
random weights in bf16, for the image, video and tracks variants, to set beside the paper's
3.72 / 7.44 / 3.80 s on an A6000. Needs one ~80 GB card; finishes in a few minutes.

    python bench/paper_runtime_gpu.py --prompt-tokens 128 --new-tokens 64 --repeats 3

Weights are random (timing only); CLIP runs on every call (no cache), as at deployment.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))

from tracklmm import env  # noqa: E402

env.configure()

import torch  # noqa: E402

from tracklmm.model.config import load_preset  # noqa: E402
from tracklmm.model.flops import example_batch  # noqa: E402
from tracklmm.model.lmm import TrackLMM  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--prompt-tokens", type=int, default=128)
    parser.add_argument("--new-tokens", type=int, default=64)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    if not torch.cuda.is_available():
        raise SystemExit("needs a CUDA GPU")
    results = {"device": torch.cuda.get_device_name(0), "prompt_tokens": args.prompt_tokens, "new_tokens": args.new_tokens}
    for variant in ("image", "tracks", "video"):
        cfg = load_preset("paper").with_changes(variant=variant)
        with torch.device("cuda"):
            model = TrackLMM(cfg).to(torch.bfloat16).eval()
        batch = {k: (v.to("cuda").to(torch.bfloat16) if v.is_floating_point() else v.to("cuda"))
                 for k, v in example_batch(cfg, args.prompt_tokens, device="cpu").items()}
        batch["input_ids"] = torch.randint(3, cfg.llm.vocab_size, batch["input_ids"].shape, device="cuda")
        times = []
        for _ in range(args.repeats + 1):  # the first run warms up kernels and allocations
            torch.cuda.synchronize()
            start = time.perf_counter()
            model.generate(batch, max_new_tokens=args.new_tokens, eos_token_id=None, pad_token_id=0)
            torch.cuda.synchronize()
            times.append(time.perf_counter() - start)
        results[f"{variant}_s_per_prompt"] = sorted(times[1:])[len(times[1:]) // 2]
        del model
        torch.cuda.empty_cache()
    results["tracks_over_image"] = results["tracks_s_per_prompt"] / results["image_s_per_prompt"]
    results["video_over_image"] = results["video_s_per_prompt"] / results["image_s_per_prompt"]
    print(json.dumps(results))


if __name__ == "__main__":
    main()
