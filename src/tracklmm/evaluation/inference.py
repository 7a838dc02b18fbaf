"""Answers for test-format questions: batched greedy generation with the KV cache.

Tracks at test time come from the tracker (``track_source``), as in the paper; the batch size
is a param (never a hard-coded 32). Timing per prompt is split into the encoders (trajectory
encoders + query former; CLIP is cached) and the LMM, to sit beside the tracking stage's
per-frame detection and tracking times.
"""

from __future__ import annotations

import time

import torch

from tracklmm.model.clip_encoder import FeatureCache
from tracklmm.model.tokenizer import load_tokenizer
from tracklmm.training.collate import Collator
from tracklmm.training.examples import Example


def generate_answers(model, tokenizer, examples: list[Example], *, features: dict, windows, batch_size: int,
                     max_new_tokens: int, max_length: int, track_source: str) -> tuple[list[str], dict]:
    mix = 1.0 if track_source == "tracker" else 0.0
    collate = Collator(tokenizer, features, windows, max_length=max_length, mix_p=mix, seed=0,
                       with_tracks=model.cfg.variant == "tracks")
    answers: list[str] = []
    encoder_s = lmm_s = 0.0
    order = sorted(range(len(examples)), key=lambda i: len(examples[i].question))  # less padding
    by_index: dict[int, str] = {}
    for start in range(0, len(order), batch_size):
        chunk = [examples[i] for i in order[start:start + batch_size]]
        batch = collate.prompts(chunk)
        with torch.no_grad():
            t0 = time.perf_counter()
            model.visual_queries(batch)  # timed alone: what the tracks add beside the LMM
            t1 = time.perf_counter()
            new = model.generate(batch, max_new_tokens=max_new_tokens, eos_token_id=tokenizer.eos_token_id,
                                 pad_token_id=tokenizer.pad_token_id)
            t2 = time.perf_counter()
        encoder_s += t1 - t0
        lmm_s += (t2 - t1) - (t1 - t0)  # generate recomputes the visual queries once
        for index, tokens in zip(order[start:start + batch_size], new):
            text = tokenizer.decode([t for t in tokens.tolist() if t not in (tokenizer.pad_token_id,)],
                                    skip_special_tokens=True)
            by_index[index] = text.strip()
    answers = [by_index[i] for i in range(len(examples))]
    n = max(len(examples), 1)
    return answers, {"prompts": len(examples), "encoders_s_per_prompt": encoder_s / n, "lmm_s_per_prompt": lmm_s / n}


def cached_features(cache_dir: str, dataroot, clip_cfg, examples: list[Example], visual=None) -> dict:
    paths = sorted({p for e in examples for p in e.images})
    tokens = FeatureCache(cache_dir, visual, clip_cfg).tokens([dataroot / p for p in paths])
    return dict(zip(paths, tokens))


def load_bundle_tokenizer(checkpoint_dir):
    import json
    from pathlib import Path

    from tracklmm.errors import InputError

    config = Path(checkpoint_dir) / "config.json"
    meta = json.loads(config.read_text())
    if "tokenizer" not in meta:
        raise InputError("the checkpoint names no tokenizer (a fine-tuned checkpoint records its base's)", file=config,
                         field="tokenizer")
    return load_tokenizer((Path(checkpoint_dir) / meta["tokenizer"]).resolve())
