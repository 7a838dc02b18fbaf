"""Answers for test-format questions: batched greedy generation with the KV cache, on the
model's device (a GPU in bf16 when there is one: ``checkpoint.inference_device``).

Tracks at test time come from the tracker (``track_source``), as in the paper; the batch size
is a param (never a hard-coded 32). Timing per prompt is split into the encoders (trajectory
encoders + query former; CLIP is cached) and the LMM, to sit beside the tracking stage's
per-frame detection and tracking times.
"""

from __future__ import annotations

import contextlib
import json
import time
from pathlib import Path

import torch

from tracklmm.errors import InputError
from tracklmm.inputs.collate import Collator
from tracklmm.inputs.examples import Example
from tracklmm.model.clip_encoder import FeatureCache
from tracklmm.model.tokenizer import load_tokenizer


def to_device(batch: dict, device: torch.device) -> dict:
    return {k: v.to(device) if isinstance(v, torch.Tensor) else v for k, v in batch.items()}


def generate_answers(
    model,
    tokenizer,
    examples: list[Example],
    *,
    features: dict,
    windows,
    batch_size: int,
    max_new_tokens: int,
    max_length: int,
    track_source: str,
) -> tuple[list[str], dict]:
    collate = Collator(
        tokenizer,
        features,
        windows,
        max_length=max_length,
        track_source=track_source,
        with_tracks=model.cfg.variant == "tracks",
    )
    answers: list[str] = []
    encoder_s = lmm_s = 0.0
    order = sorted(range(len(examples)), key=lambda i: len(examples[i].question))  # less padding
    by_index: dict[int, str] = {}
    device = next(model.parameters()).device
    # bf16 weights on a GPU: autocast runs each op in the precision it needs (norms in fp32)
    autocast = torch.autocast("cuda", dtype=torch.bfloat16) if device.type == "cuda" else contextlib.nullcontext()
    for start in range(0, len(order), batch_size):
        chunk = [examples[i] for i in order[start : start + batch_size]]
        batch = to_device(collate.prompts(chunk), device)
        with torch.no_grad(), autocast:
            t0 = time.perf_counter()
            model.visual_queries(batch)  # timed alone: what the tracks add beside the LMM
            t1 = time.perf_counter()
            new = model.generate(
                batch,
                max_new_tokens=max_new_tokens,
                eos_token_id=tokenizer.eos_token_id,
                pad_token_id=tokenizer.pad_token_id,
            )
            t2 = time.perf_counter()
        encoder_s += t1 - t0
        lmm_s += (t2 - t1) - (t1 - t0)  # generate recomputes the visual queries once
        for index, tokens in zip(order[start : start + batch_size], new):
            text = tokenizer.decode(
                [t for t in tokens.tolist() if t not in (tokenizer.pad_token_id,)], skip_special_tokens=True
            )
            by_index[index] = text.strip()
    answers = [by_index[i] for i in range(len(examples))]
    n = max(len(examples), 1)
    return answers, {"prompts": len(examples), "encoders_s_per_prompt": encoder_s / n, "lmm_s_per_prompt": lmm_s / n}


def cached_features(cache_dir: str, dataroot, clip_cfg, examples: list[Example], *, device="cpu"):
    """The examples' CLIP tokens (computed on ``device`` where the cache lacks them), read lazily."""
    paths = sorted({p for e in examples for p in e.images})
    cache = FeatureCache(cache_dir, clip_cfg, device=device)
    cache.fill([dataroot / p for p in paths])
    return cache.features({p: dataroot / p for p in paths})


def load_bundle_tokenizer(checkpoint_dir):
    config = Path(checkpoint_dir) / "config.json"
    meta = json.loads(config.read_text())
    if "tokenizer" not in meta:
        raise InputError(
            "the checkpoint names no tokenizer (a fine-tuned checkpoint records its base's)",
            file=config,
            field="tokenizer",
        )
    return load_tokenizer((Path(checkpoint_dir) / meta["tokenizer"]).resolve())
