"""Benchmark (not a test): training memory at a model preset, per phase, from the meta-device model.

    python bench/model_memory.py --preset paper --batch-size 4 --seq 256 --gpus 2 --gpu-gb 48

Per GPU under data parallelism (every GPU holds the whole model), bf16 autocast training:
frozen weights in bf16 (2 B / parameter); trainable weights fp32 + fp32 gradients + AdamW's two
fp32 moments (16 B / parameter); activations of the LLM from Korthikanti et al. (2022), no
recomputation: per layer s*b*h*(34 + 5*a*s/h) bytes, plus the answer-position logits; the CLIP
tower runs without gradients (its activations are freed). An estimate, stated as one.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))

from tracklmm import env  # noqa: E402

env.configure()

from tracklmm.model.config import load_preset  # noqa: E402
from tracklmm.model.flops import build_on_meta  # noqa: E402

GB = 1e9


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--preset", default="paper")
    parser.add_argument("--batch-size", type=int, default=4, help="per GPU (params/real-nuscenes.yaml)")
    parser.add_argument("--seq", type=int, default=256, help="max_length")
    parser.add_argument("--gpus", type=int, default=2)
    parser.add_argument("--gpu-gb", type=float, default=48.0, help="the paper's RTX A6000")
    args = parser.parse_args()
    cfg = load_preset(args.preset).with_changes(variant="tracks")
    model = build_on_meta(cfg)
    total = sum(p.numel() for p in model.parameters())
    llm = cfg.llm
    s, b, h, a = args.seq + llm.adapter_len, args.batch_size, llm.hidden_size, llm.num_attention_heads
    activations = llm.num_hidden_layers * s * b * h * (34 + 5 * a * s / h)
    logits = b * args.seq * llm.vocab_size * 4  # upper bound: every position an answer token, fp32
    phases = {}
    for phase in ("pretraining", "finetuning", "base", "all"):
        names = set(model.phase_parameter_names(phase))
        trainable = sum(p.numel() for n, p in model.named_parameters() if n in names and not n.startswith("visual."))
        weights = 2 * (total - trainable) + 4 * trainable
        optimizer = 12 * trainable  # fp32 gradient + two AdamW moments
        per_gpu = weights + optimizer + activations + logits
        phases[phase] = {"trainable_params": trainable, "weights_gb": round(weights / GB, 2),
                         "grads_and_adamw_gb": round(optimizer / GB, 2), "activations_gb": round((activations + logits) / GB, 2),
                         "per_gpu_gb": round(per_gpu / GB, 2), "fits": per_gpu <= args.gpu_gb * GB}
    print(json.dumps({"preset": args.preset, "parameters": total, "batch_size_per_gpu": args.batch_size, "seq": args.seq,
                      "gpus": args.gpus, "gpu_gb": args.gpu_gb, "phases": phases}))


if __name__ == "__main__":
    main()
