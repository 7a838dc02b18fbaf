"""Exact FLOPs and parameter counts of the paper-size model, without allocating it.

The model is built on the meta device and one prompt's forward is run under torch's
FlopCounterMode, which counts every matmul / attention the dispatcher sees (2 FLOPs per
multiply-add). No weights, no memory, a few seconds on a CPU.
"""

from __future__ import annotations

import torch
from torch.utils.flop_counter import FlopCounterMode

from tracklmm.model.adapter import adapter_prompts
from tracklmm.model.config import ModelConfig
from tracklmm.model.lmm import TrackLMM


def build_on_meta(cfg: ModelConfig) -> TrackLMM:
    with torch.device("meta"):
        return TrackLMM(cfg)


def example_batch(cfg: ModelConfig, prompt_tokens: int, device: str = "meta") -> dict:
    views = cfg.views * (cfg.video_frames if cfg.variant == "video" else 1)
    size = cfg.clip.image_size
    return {
        "images": torch.zeros(1, views, 3, size, size, device=device),
        "objects": torch.zeros(1, cfg.max_objects, cfg.window, 5, device=device),
        "object_mask": torch.ones(1, cfg.max_objects, cfg.window, dtype=torch.bool, device=device),
        "ego": torch.zeros(1, cfg.window, 5, device=device),
        "ego_mask": torch.ones(1, cfg.window, dtype=torch.bool, device=device),
        "input_ids": torch.zeros(1, prompt_tokens, dtype=torch.long, device=device),
        "attention_mask": torch.ones(1, prompt_tokens, dtype=torch.long, device=device),
    }


def prompt_flops(cfg: ModelConfig, prompt_tokens: int = 128) -> dict[str, int]:
    """FLOPs of one prompt's prefill forward, split into CLIP, trajectory encoders, query former, LLM."""
    model = build_on_meta(cfg)
    batch = example_batch(cfg, prompt_tokens)
    parts = {}
    with FlopCounterMode(display=False) as counter:
        tokens = model.clip_tokens(batch)
    parts["clip"] = counter.get_total_flops()
    with FlopCounterMode(display=False) as counter:
        traj, ego = model.track_embeddings(batch)
    parts["trajectory_encoders"] = counter.get_total_flops()
    with FlopCounterMode(display=False) as counter:
        queries = model.query_former(tokens.flatten(1, 2), traj, ego)
    parts["query_former"] = counter.get_total_flops()

    with FlopCounterMode(display=False) as counter:  # no padding: a mask would need data on meta tensors
        model.llm(input_ids=batch["input_ids"], adapter_prompts=adapter_prompts(model.llm, queries, cfg.llm))
    parts["llm"] = counter.get_total_flops()
    parts["total"] = sum(parts.values())
    return parts
