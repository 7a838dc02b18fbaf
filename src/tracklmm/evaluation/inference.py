"""Answers for test-format questions: batched greedy generation with the KV cache, on the
model's device (a GPU in bf16 when there is one: ``checkpoint.inference_device``).

Tracks at test time come from the tracker (``track_source``), as in the paper; the batch size
is a param (never a hard-coded 32). ``mcq="likelihood"`` answers multiple-choice questions by
scoring their options instead of generating a letter (``choose_options``). Timing per prompt is
split into the encoders (trajectory encoders + query former; CLIP is cached) and the LMM, to sit
beside the tracking stage's per-frame detection and tracking times.
"""

from __future__ import annotations

import contextlib
import json
import time
from pathlib import Path

import torch

from tracklmm.data.drivelm_format import MCQ_SUFFIX
from tracklmm.errors import InputError
from tracklmm.evaluation.breakdown import options
from tracklmm.inputs.collate import Collator
from tracklmm.inputs.examples import Example
from tracklmm.model.clip_encoder import FeatureCache
from tracklmm.model.prompt import IGNORE
from tracklmm.model.tokenizer import load_tokenizer

MCQ_ANSWERING = ("generate", "likelihood")


def autocast(device: torch.device):
    """bf16 weights on a GPU: autocast runs each op in the precision it needs (norms in fp32)."""
    return torch.autocast("cuda", dtype=torch.bfloat16) if device.type == "cuda" else contextlib.nullcontext()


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
    mcq: str = "generate",
) -> tuple[list[str], dict]:
    if mcq not in MCQ_ANSWERING:
        raise ValueError(f"mcq must be one of {MCQ_ANSWERING}, not {mcq!r}")
    collate = Collator(
        tokenizer,
        features,
        windows,
        max_length=max_length,
        track_source=track_source,
        with_tracks=model.cfg.variant == "tracks",
    )
    encoder_s = lmm_s = 0.0
    by_index: dict[int, str] = {}
    device = next(model.parameters()).device
    if mcq == "likelihood":
        t0 = time.perf_counter()
        by_index.update(choose_options(model, collate, examples, batch_size=batch_size, device=device))
        lmm_s += time.perf_counter() - t0
    order = sorted(
        (i for i in range(len(examples)) if i not in by_index), key=lambda i: len(examples[i].question)
    )  # less padding
    for start in range(0, len(order), batch_size):
        chunk = [examples[i] for i in order[start : start + batch_size]]
        batch = to_device(collate.prompts(chunk), device)
        with torch.no_grad(), autocast(device):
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
    timing = {"prompts": len(examples), "encoders_s_per_prompt": encoder_s / n, "lmm_s_per_prompt": lmm_s / n}
    return answers, timing | {"mcq_answer": mcq, "mcqs_by_likelihood": len(examples) - len(order)}


def mcq_stem(question: str) -> tuple[str, dict[str, str]] | None:
    """A test-format multiple-choice question's stem (the question without its options) and its
    options (letter -> text); None for any other question."""
    stem, found, _ = question.partition(MCQ_SUFFIX)
    choices = options(question)
    return (stem, choices) if found and choices else None


def choose_options(model, collate: Collator, examples: list[Example], *, batch_size: int, device) -> dict[int, str]:
    """The multiple-choice questions among ``examples`` answered by likelihood: each option's text
    is scored as the answer to the question's stem (the sum of its tokens' log-probabilities,
    teacher forced, as lm-evaluation-harness scores multiple choice), and the answer is the best
    option's letter. Ours, not the challenge's: its baseline generates the letter, which the tiny model
    trained from scratch on a few thousand QAs does not learn to bind to the option it means.
    Returns example index -> letter."""
    candidates = []  # (example index, letter, the stem -> option-text example)
    for index, example in enumerate(examples):
        parsed = mcq_stem(example.question)
        if parsed is None:
            continue
        stem, choices = parsed
        for letter, text in choices.items():
            candidates.append((index, letter, Example(example.qa_id, example.sample_token, stem, text, example.images)))
    scores: list[float] = []
    for start in range(0, len(candidates), batch_size):
        batch = to_device(collate([c[2] for c in candidates[start : start + batch_size]]), device)
        with torch.no_grad(), autocast(device):
            logits = model(batch)["logits"]  # (answer tokens of the batch, vocab), row by row
        targets = batch["labels"][:, 1:]
        predicted = targets != IGNORE  # (B, S-1)
        token_logp = torch.log_softmax(logits.float(), -1).gather(-1, targets[predicted][:, None])[:, 0]
        rows = predicted.nonzero()[:, 0]
        per_option = torch.zeros(predicted.shape[0], device=token_logp.device).index_add_(0, rows, token_logp)
        scores += per_option.tolist()
    best: dict[int, tuple[float, str]] = {}
    for (index, letter, _), score in zip(candidates, scores):
        if index not in best or score > best[index][0]:
            best[index] = (score, letter)
    return {index: letter for index, (_, letter) in best.items()}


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
