"""The GPU check (issue 18): the paper preset on one GPU, random bf16 weights, one JSON line.

    bench/gpu_check.sh                         # on one ~80 GB GPU, in a few minutes
    python bench/gpu_check.py --device cpu --preset tiny    # the same code path, small (smoke test)

- generation latency per prompt, batch 1 and 8, image / video / tracks (the paper: 3.72 / 7.44 /
  3.80 s on an RTX A6000): the visual queries from cached CLIP tokens + KV-cached greedy decoding,
  and CLIP's own time per image beside it (deployment runs it, the evaluation stage caches it);
- one fine-tuning step (tracks, the released trainable set) at batch 4: its time and the peak
  GPU memory, beside the estimate of tracklmm.model.memory;
- the CLIP feature-cache fill rate (images per second, 1600 x 900 JPEGs, decode included).
Weights are random: timing and memory only.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))

from tracklmm import env

env.configure()

import torch  # noqa: E402

from tracklmm.model.checkpoint import default_dtype  # noqa: E402
from tracklmm.model.clip_encoder import tokens_per_image  # noqa: E402
from tracklmm.model.config import load_preset  # noqa: E402
from tracklmm.model.flops import example_batch  # noqa: E402
from tracklmm.model.lmm import TrackLMM  # noqa: E402
from tracklmm.model.memory import GB, Batch, training_memory  # noqa: E402
from tracklmm.training.loop import keep_trainable_fp32  # noqa: E402


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


def _timed(fn, device, repeats: int) -> float:
    fn()  # warm-up: kernels, allocator
    times = []
    for _ in range(repeats):
        _sync(device)
        start = time.perf_counter()
        fn()
        _sync(device)
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def _config(preset: str, variant: str):
    cfg = load_preset(preset).with_changes(variant=variant)
    return cfg.with_changes(clip=dataclasses.asdict(dataclasses.replace(cfg.clip, random_init=True)))  # timing only


def _batch(cfg, size: int, prompt: int, device) -> dict:
    batch = {k: v.to(device) for k, v in example_batch(cfg, prompt, device="cpu").items()}
    batch["input_ids"] = torch.randint(3, cfg.llm.vocab_size, (1, prompt), device=device)
    batch = {k: v.expand(size, *v.shape[1:]).contiguous() for k, v in batch.items()}
    images = batch.pop("images")
    batch["clip_tokens"] = torch.randn(
        size, images.shape[1], tokens_per_image(cfg.clip), cfg.clip.token_dim, device=device
    )
    batch["attention_mask"] = torch.ones_like(batch["input_ids"])
    return batch


def generation(args, device, dtype) -> dict:
    out = {}
    for variant in ("image", "video", "tracks"):
        cfg = _config(args.preset, variant)
        with default_dtype(dtype), torch.device(device):
            model = TrackLMM(cfg, with_clip=variant == "image").eval()
        for size in (1, 8):
            batch = _batch(cfg, size, args.prompt_tokens, device)
            with torch.no_grad(), torch.autocast(device.type, dtype=torch.bfloat16, enabled=device.type == "cuda"):
                seconds = _timed(
                    lambda model=model, batch=batch: model.generate(
                        batch, max_new_tokens=args.new_tokens, eos_token_id=None, pad_token_id=0
                    ),
                    device,
                    args.repeats,
                )
            out[f"{variant}_batch{size}_s_per_prompt"] = round(seconds / size, 4)
        if variant == "image":
            images = torch.randn(
                8, 3, cfg.clip.image_size, cfg.clip.image_size, device=device, dtype=dtype or torch.float32
            )
            with torch.no_grad():
                from tracklmm.model.clip_encoder import encode_tokens

                out["clip_s_per_image"] = round(
                    _timed(lambda model=model, images=images: encode_tokens(model.visual, images), device, args.repeats)
                    / 8,
                    5,
                )
        model = None  # freed before the next variant is built
        if device.type == "cuda":
            torch.cuda.empty_cache()
    out["paper_s_per_prompt_a6000"] = {"image": 3.72, "video": 7.44, "tracks": 3.80}
    return out


def finetuning_step(args, device, dtype) -> dict:
    cfg = _config(args.preset, "tracks")
    with default_dtype(dtype), torch.device(device):
        model = TrackLMM(cfg, with_clip=False)
    model.set_phase("finetuning")
    keep_trainable_fp32(model)
    model.train()
    batch = _batch(cfg, args.train_batch, args.train_seq, device)
    labels = batch["input_ids"].clone()
    labels[:, : args.train_seq - args.answer_tokens - 1] = -100
    batch["labels"] = labels
    optimizer = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-5)

    def step():
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=device.type == "cuda"):
            loss = model(batch)["loss"]
        loss.backward()
        optimizer.step()
        optimizer.zero_grad(set_to_none=True)

    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats()
    seconds = _timed(step, device, args.repeats)
    estimate = training_memory(
        model, "finetuning", Batch(args.train_batch, args.train_seq, args.answer_tokens), device=device.type
    )
    out = {
        "batch": args.train_batch,
        "seq": args.train_seq,
        "step_s": round(seconds, 3),
        "estimate_gb": round(estimate["total"] / GB, 2),
    }
    if device.type == "cuda":
        out["peak_memory_gb"] = round(torch.cuda.max_memory_allocated() / GB, 2)
    model = optimizer = None  # freed before the cache fill
    return out


def cache_fill(args, device) -> dict:
    from PIL import Image

    from tracklmm.model.clip_encoder import FeatureCache

    cfg = _config(args.preset, "image").clip
    with tempfile.TemporaryDirectory() as tmp:
        paths = []
        for n in range(args.images):
            path = Path(tmp) / f"{n}.jpg"
            Image.effect_noise((1600, 900), 64).convert("RGB").save(path, quality=90)
            paths.append(path)
        cache = FeatureCache(Path(tmp) / "cache", cfg, device=device)
        start = time.perf_counter()
        cache.fill(paths, batch_size=32)
        _sync(device)
        return {"images": len(paths), "images_per_s": round(len(paths) / (time.perf_counter() - start), 1)}


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--preset", default="paper")
    parser.add_argument("--device", default="cuda")
    parser.add_argument("--prompt-tokens", type=int, default=128)
    parser.add_argument("--new-tokens", type=int, default=48)
    parser.add_argument("--train-batch", type=int, default=4)
    parser.add_argument("--train-seq", type=int, default=256)
    parser.add_argument("--answer-tokens", type=int, default=32)
    parser.add_argument("--images", type=int, default=128)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    device = torch.device(args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise SystemExit("gpu_check: no CUDA GPU here")
    dtype = torch.bfloat16 if device.type == "cuda" else None
    started = time.perf_counter()
    result = {
        "device": torch.cuda.get_device_name(0) if device.type == "cuda" else "cpu",
        "preset": args.preset,
        "generation": generation(args, device, dtype),
        "finetuning_step": finetuning_step(args, device, dtype),
        "clip_cache_fill": cache_fill(args, device),
    }
    result["wall_s"] = round(time.perf_counter() - started, 1)
    print(json.dumps(result))


if __name__ == "__main__":
    main()
