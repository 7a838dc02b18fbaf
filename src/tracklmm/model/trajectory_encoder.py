"""Trajectory encoder: a small pre-LN transformer over one token per track.

token_i = Linear(window*5 -> d)(flattened track i) -> LayerNorm (the released code's Linear has no
bias, which makes the token blind to a track's scale: see TrajectoryEncoderConfig); a learnable class token
is prepended, learnable positional embeddings added, pre-LN blocks (timm's, with drop-path), and the head
(LayerNorm -> class token -> dropout -> Linear(d -> out)) gives one L2-normalised vector. ``readout:
cls_first`` (ours) feeds the head the class token and the first slot's token, concatenated: the first
slot holds the object the question names.
Unlike the released code, every object slot is used and padded slots are masked out of the
attention, so they cannot change the output.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from timm.models.vision_transformer import Block
from torch import nn

from tracklmm.model.config import TrajectoryEncoderConfig


class TrajectoryEncoder(nn.Module):
    def __init__(self, cfg: TrajectoryEncoderConfig, window: int, max_tokens: int):
        super().__init__()
        self.embed = nn.Linear(window * 5, cfg.dim, bias=cfg.embed_bias)
        self.embed_norm = nn.LayerNorm(cfg.dim)
        self.cls_token = nn.Parameter(torch.zeros(1, 1, cfg.dim))
        self.pos_embed = nn.Parameter(torch.zeros(1, max_tokens + 1, cfg.dim))
        rates = [cfg.drop_path * i / max(cfg.depth - 1, 1) for i in range(cfg.depth)]  # linear from 0
        self.blocks = nn.ModuleList(
            Block(cfg.dim, cfg.heads, cfg.mlp_ratio, qkv_bias=True, drop_path=rate) for rate in rates
        )
        self.norm = nn.LayerNorm(cfg.dim)
        self.head_dropout = nn.Dropout(cfg.head_dropout)
        self.readout = cfg.readout
        self.head = nn.Linear(cfg.dim * (2 if cfg.readout == "cls_first" else 1), cfg.out_dim)
        self.output_norm = cfg.output_norm
        nn.init.trunc_normal_(self.pos_embed, std=0.02)
        nn.init.trunc_normal_(self.cls_token, std=0.02)

    def tokens(self, tracks: torch.Tensor, frame_mask: torch.Tensor) -> torch.Tensor:
        """tracks (B, N, window, 5) already scaled, frame_mask (B, N, window) -> (B, N+1, dim), the
        class token first, after the final LayerNorm."""
        b, n = tracks.shape[:2]
        tokens = self.embed_norm(self.embed((tracks * frame_mask[..., None]).flatten(2)))
        x = torch.cat([self.cls_token.expand(b, -1, -1), tokens], 1) + self.pos_embed[:, : n + 1]
        keep = torch.cat([torch.ones(b, 1, dtype=torch.bool, device=x.device), frame_mask.any(-1)], 1)  # (B, N+1)
        for block in self.blocks:
            x = block(x, attn_mask=keep[:, None, None, :])  # every query sees the class token and real tracks
        return self.norm(x)

    def read(self, tokens: torch.Tensor) -> torch.Tensor:
        """(B, N+1, dim) -> (B, out_dim): the class token, or it and the first slot's token concatenated."""
        read = tokens[:, 0] if self.readout == "cls" else tokens[:, :2].flatten(1)  # (B, dim) or (B, 2 dim)
        unit = F.normalize(self.head(self.head_dropout(read)), dim=-1)
        return unit * unit.shape[-1] ** 0.5 if self.output_norm == "rms" else unit

    def forward(self, tracks: torch.Tensor, frame_mask: torch.Tensor) -> torch.Tensor:
        """tracks (B, N, window, 5) already scaled, frame_mask (B, N, window) -> (B, out_dim)."""
        return self.read(self.tokens(tracks, frame_mask))
