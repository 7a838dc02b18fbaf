"""Model configurations as data: a dataclass per part, presets as JSON files, one factory.

Every size is a config value. ``tiny`` is the embedded default (a few million parameters,
trains on a 2-core CPU); ``paper`` is LLaMA-2-7B + CLIP ViT-L/14 + d=512 x 6-block encoders.
"""

from __future__ import annotations

import dataclasses
import json
import math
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
    # The released code hands the query former an L2-normalised vector (RMS 1/sqrt(out_dim) per
    # component) to add to LayerNormed CLIP tokens (RMS 1): at init the track term is a few
    # percent of a token, too faint for a small model to pick up. "rms" scales it to RMS 1.
    output_norm: str = "l2"
    # The released code reads the class token alone. Trained only through the LLM, it pools the six
    # slots without favouring any: in the tiny default a linear probe on it tells the asked object's
    # moving status no better than the answer prior, while the first slot's token (the object the
    # question names, keyobjects.select) tells it (issue 20). "cls_first" reads both, concatenated.
    readout: str = "cls"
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
    # add: broadcast-add one vector per branch; tokens: append them as extra tokens; late: add them after the blocks
    fusion: str = "add"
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
    def from_dict(cls, raw: dict, *, source: str = "model config") -> ModelConfig:
        if not isinstance(raw, dict):
            raise InputError("a model config is a JSON object", file=source)
        parts = {
            "clip": ClipConfig,
            "trajectory": TrajectoryEncoderConfig,
            "query_former": QueryFormerConfig,
            "llm": LLMConfig,
        }
        known = {f.name for f in dataclasses.fields(cls)}
        for key, value in raw.items():
            if key not in known:
                raise InputError("unknown key", file=source, field=key)
            if key in parts:
                if not isinstance(value, dict):
                    raise InputError("must be an object", file=source, field=key)
                fields = {f.name for f in dataclasses.fields(parts[key])}
                for name in value:
                    if name not in fields:
                        raise InputError("unknown key", file=source, field=f"{key}.{name}")
        try:
            values = {key: parts[key](**value) if key in parts else value for key, value in raw.items()}
            config = cls(**values)
        except TypeError as err:
            raise InputError(f"bad model config ({err})", file=source) from None
        _validate(config, source)
        return config

    def with_changes(self, **changes) -> ModelConfig:
        """A copy with top-level fields or 'part.field' keys replaced (unknown keys refused)."""
        raw = self.to_dict()
        for key, value in changes.items():
            part, _, name = key.partition(".")
            if part not in raw or (name and not isinstance(raw[part], dict)):
                raise InputError("unknown key", field=key)
            if name:
                if name not in raw[part]:
                    raise InputError("unknown key", field=key)
                raw[part][name] = value
            else:
                raw[part] = value
        return ModelConfig.from_dict(raw)


# (part, field): (kind, low, high): sizes are whole numbers >= low; rates and scales real, finite.
_RANGES = {
    ("", "views"): (int, 1, 64),
    ("", "video_frames"): (int, 1, 64),
    ("", "window"): (int, 1, 64),
    ("", "max_objects"): (int, 1, 64),
    ("", "position_scale"): (float, 1e-6, 1e6),
    ("", "velocity_scale"): (float, 1e-6, 1e6),
    ("clip", "image_size"): (int, 16, 4096),
    ("clip", "token_dim"): (int, 1, 65536),
    ("trajectory", "dim"): (int, 1, 65536),
    ("trajectory", "depth"): (int, 1, 256),
    ("trajectory", "heads"): (int, 1, 1024),
    ("trajectory", "mlp_ratio"): (float, 1e-3, 64),
    ("trajectory", "drop_path"): (float, 0, 0.999),
    ("trajectory", "head_dropout"): (float, 0, 0.999),
    ("trajectory", "out_dim"): (int, 1, 65536),
    ("query_former", "dim"): (int, 1, 65536),
    ("query_former", "depth"): (int, 1, 256),
    ("query_former", "heads"): (int, 1, 1024),
    ("query_former", "mlp_ratio"): (float, 1e-3, 64),
    ("query_former", "n_query"): (int, 1, 4096),
    ("query_former", "w_traj"): (float, -1e6, 1e6),
    ("query_former", "w_ego"): (float, -1e6, 1e6),
    ("query_former", "w_clip"): (float, -1e6, 1e6),
    ("llm", "vocab_size"): (int, 4, 10**7),
    ("llm", "hidden_size"): (int, 2, 10**6),
    ("llm", "intermediate_size"): (int, 1, 10**7),
    ("llm", "num_hidden_layers"): (int, 1, 1024),
    ("llm", "num_attention_heads"): (int, 1, 4096),
    ("llm", "num_key_value_heads"): (int, 1, 4096),
    ("llm", "max_position_embeddings"): (int, 16, 10**7),
    ("llm", "rms_norm_eps"): (float, 1e-12, 1),
    ("llm", "rope_theta"): (float, 1, 1e9),
    ("llm", "adapter_layers"): (int, 0, 1024),
    ("llm", "adapter_len"): (int, 1, 4096),
    ("llm", "gate_init"): (float, -1e3, 1e3),
}


def _validate(config: ModelConfig, source: str) -> None:
    """Every size a positive whole number, every rate and scale a finite number in range, and the
    parts consistent: the model is buildable, or one error naming the field."""

    def refuse(field: str, message: str) -> None:
        raise InputError(message, file=source, field=field)

    for (part, name), (kind, low, high) in _RANGES.items():
        value = getattr(getattr(config, part) if part else config, name)
        field = f"{part}.{name}" if part else name
        numeric = isinstance(value, int) if kind is int else isinstance(value, (int, float))
        if isinstance(value, bool) or not numeric or (kind is float and not math.isfinite(value)):
            refuse(field, f"must be {'a whole number' if kind is int else 'a finite number'} (got {value!r})")
        if not low <= value <= high:
            refuse(field, f"{value!r} is outside [{low}, {high}]")
    if config.variant not in VARIANTS:
        refuse("variant", f"must be one of {VARIANTS}")
    if config.trajectory.output_norm not in ("l2", "rms"):
        refuse("trajectory.output_norm", "must be 'l2' or 'rms'")
    if config.trajectory.readout not in ("cls", "cls_first"):
        refuse("trajectory.readout", "must be 'cls' or 'cls_first'")
    if config.query_former.fusion not in ("add", "tokens", "late"):
        refuse("query_former.fusion", "must be 'add', 'tokens' or 'late'")
    llm, qf, traj = config.llm, config.query_former, config.trajectory
    if llm.adapter_layers > llm.num_hidden_layers:
        refuse("llm.adapter_layers", "exceeds the LLM's layers")
    if llm.hidden_size % llm.num_attention_heads or (llm.hidden_size // llm.num_attention_heads) % 2:
        refuse("llm.num_attention_heads", "must divide llm.hidden_size into heads of even width (rotary pairs)")
    if llm.num_attention_heads % llm.num_key_value_heads:
        refuse("llm.num_key_value_heads", "must divide llm.num_attention_heads")
    if llm.adapter_len != qf.n_query:
        refuse(
            "llm.adapter_len",
            f"{llm.adapter_len} prompt tokens per layer, but query_former.n_query is {qf.n_query}: "
            "the visual queries are added to the prompts one for one",
        )
    for part, cfg in (("query_former", qf), ("trajectory", traj)):
        if cfg.dim % cfg.heads:
            refuse(f"{part}.heads", f"must divide {part}.dim ({cfg.dim})")


def flatten_overrides(overrides: dict) -> dict:
    """{part: {field: v}} and {"part.field": v} alike -> {"part.field": v} (`dvc exp run -S
    +training.track_overrides.query_former.fusion=tokens` writes the nested form)."""
    out = {}
    for key, value in overrides.items():
        if isinstance(value, dict):
            out.update({f"{key}.{field}": item for field, item in value.items()})
        else:
            out[key] = value
    return out


def load_preset(name: str) -> ModelConfig:
    path = PRESET_DIR / f"{name}.json"
    if not path.is_file():
        known = sorted(p.stem for p in PRESET_DIR.glob("*.json") if not p.stem.startswith("openclip"))
        raise InputError(f"unknown model preset {name!r} (known: {known})", field="model.preset")
    return ModelConfig.from_dict(json.loads(path.read_text()), source=str(path))
