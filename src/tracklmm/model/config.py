"""Model configurations as data: a dataclass per part, presets as JSON files, one factory.

Every size is a config value. ``tiny`` is the embedded default (a few million parameters,
trains on a 2-core CPU); ``paper`` is LLaMA-2-7B + CLIP ViT-L/14 + d=512 x 6-block encoders.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path

from tracklmm.errors import InputError

PRESET_DIR = Path(__file__).parent / "presets"
VARIANTS = ("image", "video", "tracks")


@dataclass
class ClipConfig:
    model_name: str  # open_clip architecture, e.g. ViT-L-14-quickgelu, or a config registered from config_file
    config_file: str | None = None  # an open_clip model-config JSON shipped in this repo (tiny)
    checkpoint: str | None = None  # user-supplied weights (never a hub name); the base stage sets it
    checkpoint_format: str | None = None  # open_clip (visual.* + text tower) | llama_adapter (clip.visual.* inside)
    checkpoint_sha256: str | None = None  # the weights' content hash: part of the feature-cache key
    random_init: bool = False  # a random frozen encoder on purpose (tiny); otherwise weights are required
    image_size: int = 224
    token_dim: int = 768  # width of the projected tokens (open_clip embed_dim)


@dataclass
class TrajectoryEncoderConfig:
    # The released code embeds tracks with Linear(bias=False) then LayerNorm, and LN(W(c x)) =
    # LN(W x) for every c > 0: a straight track at 5 m/s and at 10 m/s give the same token, so
    # the ego's speed is lost. A bias breaks that; False reproduces the released code.
    embed_bias: bool = True
    dim: int = 512
    depth: int = 6
    heads: int = 8
    mlp_ratio: float = 4.0
    drop_path: float = 0.7  # the last block's rate; linearly from 0
    head_dropout: float = 0.5
    out_dim: int = 1024


@dataclass
class QueryFormerConfig:
    dim: int = 768
    depth: int = 8
    heads: int = 16
    mlp_ratio: float = 4.0
    n_query: int = 10
    fusion: str = "add"  # add: broadcast-add one vector per branch; tokens: append them as extra tokens
    w_traj: float = 1.0
    w_ego: float = 1.0
    w_clip: float = 1.0
    # Start the track projections at zero, so adding tracks to a trained LMM begins as a no-op
    # (LLaMA-Adapter's zero-init idea). The released code initialises them like any Linear.
    zero_init_tracks: bool = False


@dataclass
class LLMConfig:
    vocab_size: int = 32000
    hidden_size: int = 4096
    intermediate_size: int = 11008
    num_hidden_layers: int = 32
    num_attention_heads: int = 32
    num_key_value_heads: int = 32
    max_position_embeddings: int = 4096
    rms_norm_eps: float = 1e-5
    rope_theta: float = 10000.0
    adapter_layers: int = 31  # the last L layers get adapter prompts
    adapter_len: int = 10  # prompt tokens per adapter layer (= the number of visual queries)
    # LLaMA-Adapter zero-initialises the gates to leave a pretrained LLaMA untouched at the start;
    # a base trained from scratch can open them from the start instead.
    gate_init: float = 0.0


@dataclass
class ModelConfig:
    name: str
    variant: str = "tracks"  # image | video | tracks
    views: int = 6
    video_frames: int = 5
    window: int = 5  # frames per track
    max_objects: int = 6
    share_encoders: bool = False  # the paper's ablation: one encoder for objects and ego
    use_ego: bool = True
    position_scale: float = 50.0  # metres -> ~unit inputs for the trajectory encoders
    velocity_scale: float = 15.0  # m/s
    clip: ClipConfig = field(default_factory=lambda: ClipConfig("ViT-L-14"))
    trajectory: TrajectoryEncoderConfig = field(default_factory=TrajectoryEncoderConfig)
    query_former: QueryFormerConfig = field(default_factory=QueryFormerConfig)
    llm: LLMConfig = field(default_factory=LLMConfig)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, raw: dict, *, source: str = "model config") -> "ModelConfig":
        parts = {"clip": ClipConfig, "trajectory": TrajectoryEncoderConfig, "query_former": QueryFormerConfig,
                 "llm": LLMConfig}
        try:
            values = {key: parts[key](**value) if key in parts else value for key, value in raw.items()}
            config = cls(**values)
        except TypeError as err:
            raise InputError(f"bad model config ({err})", file=source) from None
        if config.variant not in VARIANTS:
            raise InputError(f"variant must be one of {VARIANTS}", file=source, field="variant")
        if config.query_former.fusion not in ("add", "tokens"):
            raise InputError("fusion must be 'add' or 'tokens'", file=source, field="query_former.fusion")
        if config.llm.adapter_layers > config.llm.num_hidden_layers:
            raise InputError("adapter_layers exceeds the LLM's layers", file=source, field="llm.adapter_layers")
        return config

    def with_changes(self, **changes) -> "ModelConfig":
        """A copy with top-level fields or 'part.field' keys replaced."""
        raw = self.to_dict()
        for key, value in changes.items():
            part, _, name = key.partition(".")
            if name:
                raw[part][name] = value
            else:
                raw[part] = value
        return ModelConfig.from_dict(raw)


def load_preset(name: str) -> ModelConfig:
    path = PRESET_DIR / f"{name}.json"
    if not path.is_file():
        known = sorted(p.stem for p in PRESET_DIR.glob("*.json") if not p.stem.startswith("openclip"))
        raise InputError(f"unknown model preset {name!r} (known: {known})", field="model.preset")
    return ModelConfig.from_dict(json.loads(path.read_text()), source=str(path))
