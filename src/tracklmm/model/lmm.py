"""The assembled model: frozen CLIP -> (fused with tracks) query former -> LLaMA-Adapter V2.

One code path for the three input variants: ``image`` (the DriveLM baseline: the 6 current
views), ``video`` (5 frames x 6 views, the paper's second baseline) and ``tracks`` (the paper's
method: the current views fused with object and ego trajectory embeddings).
"""

from __future__ import annotations

import re

import torch
import torch.nn.functional as F
from torch import nn

from tracklmm.model.adapter import adapter_prompts, build_llm
from tracklmm.model.clip_encoder import build_visual, encode_tokens
from tracklmm.model.config import ModelConfig
from tracklmm.model.prompt import IGNORE
from tracklmm.model.query_former import QueryFormer
from tracklmm.model.trajectory_encoder import TrajectoryEncoder

# Which parameters train in each phase, as name patterns over TrackLMM.named_parameters().
_LLM_NORMS_AND_BIASES = (
    r"llm\.model\.layers\.\d+\.(input_layernorm|post_attention_layernorm)\.weight",
    r"llm\.model\.norm\.weight",
    r"llm\.model\.layers\.\d+\.(self_attn\.(q|o)_proj|mlp\.\w+_proj)\.bias",
)
# The track parts: what a tracks model adds to the base (what a stage without pretraining starts afresh).
TRACK_PARTS = (r"object_encoder\..*", r"ego_encoder\..*", r"query_former\.(traj|ego)_proj\..*")
PHASES: dict[str, tuple[str, ...]] = {
    # trajectory encoders and their projections, everything else frozen (paper: pretraining)
    "pretraining": TRACK_PARTS,
    # the object (trajectory) encoder alone: the paper's "trajectory encoder pretrained" ablation
    "pretraining_objects": (r"object_encoder\..*", r"query_former\.traj_proj\..*"),
    # the released fine-tuning set: trajectory encoders + LLM norms and biases
    "finetuning": TRACK_PARTS + _LLM_NORMS_AND_BIASES,
    # LLaMA-Adapter V2's own trainable set (visual instruction tuning of the base LMM)
    "base": (
        r"query_former\.(clip_proj|clip_proj_norm|visual_query|blocks|visual_proj|visual_proj_norm)\..*",
        r"llm\.adapter_query\.weight",
        r"llm\.model\.layers\.\d+\.self_attn\.gate",
    )
    + _LLM_NORMS_AND_BIASES,
    # everything but CLIP: the tiny embedded base is trained from scratch
    "all": (r"(?!visual\.).*",),
}


class TrackLMM(nn.Module):
    def __init__(self, cfg: ModelConfig, *, with_clip: bool = True):
        super().__init__()
        self.cfg = cfg
        self.visual = build_visual(cfg.clip) if with_clip else None
        tracks = cfg.variant == "tracks"
        traj = cfg.trajectory
        self.object_encoder = TrajectoryEncoder(traj, cfg.window, cfg.max_objects) if tracks else None
        self.ego_encoder = (
            TrajectoryEncoder(traj, cfg.window, 1) if tracks and cfg.use_ego and not cfg.share_encoders else None
        )
        self.query_former = QueryFormer(
            cfg.query_former, cfg.clip.token_dim, traj.out_dim if tracks else None, cfg.llm.hidden_size
        )
        self.llm = build_llm(cfg.llm)

    # -------------------------------------------------------------------------------- inputs
    def clip_tokens(self, batch: dict) -> torch.Tensor:
        """(B, views, T, C) cached tokens, or images (B, views, 3, H, W) through frozen CLIP."""
        if "clip_tokens" in batch:
            return batch["clip_tokens"]
        images = batch["images"]
        with torch.no_grad():
            tokens = encode_tokens(self.visual, images.flatten(0, 1))
        return tokens.view(*images.shape[:2], *tokens.shape[1:])

    def scale_tracks(self, tracks: torch.Tensor) -> torch.Tensor:
        scale = torch.tensor(
            [self.cfg.position_scale] * 3 + [self.cfg.velocity_scale] * 2, device=tracks.device, dtype=tracks.dtype
        )
        return (tracks / scale).to(self.object_encoder.embed.weight.dtype)

    def track_embeddings(self, batch: dict) -> tuple[torch.Tensor | None, torch.Tensor | None]:
        if self.object_encoder is None:
            return None, None
        objects = self.object_encoder(self.scale_tracks(batch["objects"]), batch["object_mask"])
        if not self.cfg.use_ego:
            return objects, None
        ego_encoder = self.ego_encoder or self.object_encoder
        ego = ego_encoder(self.scale_tracks(batch["ego"])[:, None], batch["ego_mask"][:, None])
        return objects, ego

    def visual_queries(self, batch: dict) -> torch.Tensor:
        tokens = self.clip_tokens(batch).to(self.query_former.clip_proj.weight.dtype)  # the cache is fp32
        traj, ego = self.track_embeddings(batch)
        return self.query_former(tokens.flatten(1, 2), traj, ego)

    # ------------------------------------------------------------------------------ use
    def forward(self, batch: dict) -> dict[str, torch.Tensor]:
        """Teacher-forced loss over the answer tokens (labels -100 elsewhere).

        With labels, the LM head runs only where a token is predicted (the answer): the same loss
        as LlamaForCausalLM's, without a vocabulary-wide projection of every prompt token (the
        head is ~40 % of the tiny model's FLOPs per token and MCQ answers are one letter). The
        returned logits are then those positions' only, (n_answer_tokens, vocab)."""
        prompts = adapter_prompts(self.llm, self.visual_queries(batch), self.cfg.llm)
        inputs = {
            "input_ids": batch["input_ids"],
            "attention_mask": batch["attention_mask"],
            "adapter_prompts": prompts,
        }
        labels = batch.get("labels")
        if labels is None:
            return {"loss": None, "logits": self.llm(**inputs).logits}
        hidden = self.llm.model(**inputs).last_hidden_state
        targets = labels[:, 1:]
        predicted = targets != IGNORE
        logits = self.llm.lm_head(hidden[:, :-1][predicted])
        return {"loss": F.cross_entropy(logits.float(), targets[predicted]), "logits": logits}

    @torch.no_grad()
    def generate(
        self,
        batch: dict,
        *,
        max_new_tokens: int,
        do_sample: bool = False,
        top_p: float = 0.9,
        temperature: float = 1.0,
        eos_token_id: int | None = None,
        pad_token_id: int | None = None,
        max_time: float | None = None,
    ) -> torch.Tensor:
        """Batched generation with the KV cache; prompts left-padded. Returns only the new tokens.
        ``max_time``: seconds after which generation stops (a served request's time limit)."""
        options = {
            "do_sample": do_sample,
            "max_new_tokens": max_new_tokens,
            "eos_token_id": eos_token_id,
            "pad_token_id": pad_token_id,
            "max_time": max_time,
        }
        if do_sample:
            options.update(top_p=top_p, temperature=temperature)
        out = self.llm.generate(
            input_ids=batch["input_ids"],
            attention_mask=batch["attention_mask"],
            adapter_prompts=adapter_prompts(self.llm, self.visual_queries(batch), self.cfg.llm),  # every step's
            **options,
        )
        return out[:, batch["input_ids"].shape[1] :]

    # ------------------------------------------------------------------------ parameters
    def phase_parameter_names(self, phase: str) -> list[str]:
        if phase not in PHASES:
            raise ValueError(f"unknown phase {phase!r}; known: {sorted(PHASES)}")
        patterns = [re.compile(p) for p in PHASES[phase]]
        return [name for name, _ in self.named_parameters() if any(p.fullmatch(name) for p in patterns)]

    def set_phase(self, phase: str) -> list[str]:
        """Freeze everything, then unfreeze the phase's parameters; CLIP stays frozen always."""
        names = set(self.phase_parameter_names(phase))
        for name, param in self.named_parameters():
            param.requires_grad_(name in names and not name.startswith("visual."))
        return sorted(names)


def parameter_counts(model: TrackLMM) -> dict[str, int]:
    parts = {
        "clip": model.visual,
        "object_encoder": model.object_encoder,
        "ego_encoder": model.ego_encoder,
        "query_former": model.query_former,
        "llm": model.llm,
    }
    return {name: sum(p.numel() for p in part.parameters()) if part is not None else 0 for name, part in parts.items()}
