"""Benchmark (not a test): training memory at a model preset, per phase, from the meta-device model.

    python bench/model_memory.py --preset paper --batch-size 4 --seq 256 --gpus 2 --gpu-gb 48

Per GPU under data parallelism (every GPU holds the whole model), as the train loop holds it on
a GPU: frozen weights in bf16, trainable ones in fp32 with fp32 gradients and AdamW's two fp32
moments; activations from tracklmm.model.memory, which follows our forward op by op under bf16
autocast (tests/test_memory.py checks it against saved-tensor hooks at reduced width). CLIP runs
on cached features, so it is not in the training model. An estimate, stated as one.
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
from tracklmm.model.flops import build_on_meta  # noqa: E402
from tracklmm.model.memory import GB, Batch, training_memory  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--preset", default="paper")
    parser.add_argument("--batch-size", type=int, default=4, help="per GPU (params/real-nuscenes.yaml)")
    parser.add_argument("--seq", type=int, default=256, help="max_length")
    parser.add_argument("--answer-tokens", type=int, default=32, help="answer positions per example (the LM head)")
    parser.add_argument("--gpus", type=int, default=2)
    parser.add_argument("--gpu-gb", type=float, default=48.0, help="the paper's RTX A6000")
    args = parser.parse_args()
    phases = {}
    for phase, variant in (
        ("pretraining", "tracks"),
        ("finetuning", "tracks"),
        ("finetuning", "image"),
        ("finetuning", "video"),
    ):
        model = build_on_meta(load_preset(args.preset).with_changes(variant=variant))
        memory = training_memory(model, phase, Batch(args.batch_size, args.seq, args.answer_tokens), device="cuda")
        phases[f"{phase} ({variant})"] = {
            "trainable_params": memory["trainable_params"],
            "weights_gb": round(memory["weights"] / GB, 2),
            "grads_and_adamw_gb": round(memory["grads_and_adamw"] / GB, 2),
            "activations_gb": round(memory["activations"] / GB, 2),
            "per_gpu_gb": round(memory["total"] / GB, 2),
            "fits": memory["total"] <= args.gpu_gb * GB,
        }
    print(
        json.dumps(
            {
                "preset": args.preset,
                "batch_size_per_gpu": args.batch_size,
                "seq": args.seq,
                "gpus": args.gpus,
                "gpu_gb": args.gpu_gb,
                "phases": phases,
            }
        )
    )


if __name__ == "__main__":
    main()
