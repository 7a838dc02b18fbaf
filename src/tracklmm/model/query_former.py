"""Fusion query former: CLIP tokens fused with trajectory embeddings -> visual queries.

F_fused = w_clip F_clip + w_traj F_traj + w_ego F_ego, with F_traj / F_ego one vector per branch:
``add`` broadcast-adds them to every CLIP token (the released code), ``tokens`` appends them as two
extra tokens instead. [visual_query ; F_fused] runs through ViT blocks (timm's Block, whose
parameter names are the LLaMA-Adapter checkpoint's); the first n_query outputs, projected to the
LLM width and normalised, are the visual queries. ``late`` (ours, not the paper's) skips the
blocks for the tracks: each branch is projected straight to the LLM width and added to every
visual query after the final LayerNorm, where a small model's query former cannot average it
away (issue 20: in the tiny default the blocks' output varies ~1 % across inputs).
"""

from __future__ import annotations

import torch
from timm.models.vision_transformer import Block
from torch import nn

from tracklmm.model.config import QueryFormerConfig


class QueryFormer(nn.Module):
    def __init__(self, cfg: QueryFormerConfig, clip_dim: int, traj_dim: int | None, llm_dim: int):
        super().__init__()
        self.cfg = cfg
        self.clip_proj = nn.Linear(clip_dim, cfg.dim)
        self.clip_proj_norm = nn.LayerNorm(cfg.dim)
        track_width = llm_dim if cfg.fusion == "late" else cfg.dim
        self.traj_proj = nn.Linear(traj_dim, track_width) if traj_dim else None
        self.ego_proj = nn.Linear(traj_dim, track_width) if traj_dim else None
        self.visual_query = nn.Embedding(cfg.n_query, cfg.dim)
        self.blocks = nn.ModuleList(Block(cfg.dim, cfg.heads, cfg.mlp_ratio, qkv_bias=True) for _ in range(cfg.depth))
        self.visual_proj = nn.Linear(cfg.dim, llm_dim)
        self.visual_proj_norm = nn.LayerNorm(llm_dim)
        if cfg.zero_init_tracks and traj_dim:
            for proj in (self.traj_proj, self.ego_proj):
                nn.init.zeros_(proj.weight)
                nn.init.zeros_(proj.bias)

    def forward(
        self, clip_tokens: torch.Tensor, traj: torch.Tensor | None = None, ego: torch.Tensor | None = None
    ) -> torch.Tensor:
        """clip_tokens (B, T, clip_dim); traj / ego (B, traj_dim) or None -> (B, n_query, llm_dim)."""
        cfg = self.cfg
        fused = cfg.w_clip * self.clip_proj_norm(self.clip_proj(clip_tokens))
        tokens, late = [], []
        for vector, proj, weight in ((traj, self.traj_proj, cfg.w_traj), (ego, self.ego_proj, cfg.w_ego)):
            if vector is None or proj is None:
                continue
            term = weight * proj(vector)[:, None, :]  # (B, 1, dim), (B, 1, llm_dim) for late
            if cfg.fusion == "add":
                fused = fused + term
            elif cfg.fusion == "tokens":
                tokens.append(term)
            else:
                late.append(term)
        queries = self.visual_query.weight[None].expand(clip_tokens.shape[0], -1, -1)
        x = torch.cat([queries, fused, *tokens], 1)
        for block in self.blocks:
            x = block(x)
        out = self.visual_proj_norm(self.visual_proj(x[:, : cfg.n_query]))  # (B, n_query, llm_dim)
        for term in late:
            out = out + term
        return out
