"""The user's weight files, read by rule: a Hugging Face Llama directory, the LLaMA-Adapter-V2
checkpoint, and CLIP (the adapter checkpoint's ``clip.*`` tensors or an open_clip file).

Every reader returns the tensors it maps onto TrackLMM names, the source tensors it ignores
(each with the explicit rule that ignores it) and the ones no rule covers: those are an error,
never silently dropped. Files are recorded by path and content hash (``fingerprint``); a later
load checks them (size and modification time, and the hash again if those changed).
Pickles are never loaded: safetensors, or ``torch.load(weights_only=True)`` for ``.pth`` files.
"""

from __future__ import annotations

import hashlib
import math
import os
import re
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import torch

from tracklmm.errors import InputError
from tracklmm.io import read_json
from tracklmm.model.tensorfiles import load_safetensors, open_safetensors, read_tensor, require_finite

# A model's config files are a few KB: anything far larger is not one (and is refused unparsed).
SMALL_JSON_BYTES = 16 << 20

# ------------------------------------------------------------------------------ fingerprints


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 24), b""):
            digest.update(block)
    return digest.hexdigest()


def fingerprint(paths: list[Path]) -> dict[str, dict]:
    """{absolute path: {size, mtime_ns, sha256}} of the files a model is built from."""
    out = {}
    for path in paths:
        stat = Path(path).stat()
        out[str(Path(path).resolve())] = {
            "size": stat.st_size,
            "mtime_ns": stat.st_mtime_ns,
            "sha256": _sha256(Path(path)),
        }
    return out


USER_FILES = "TRACKLMM_USER_FILES"


def relocated(path: str | Path) -> Path:
    """Where a user's file a model records at ``path`` lies on this machine. A model converted
    elsewhere names the folders it was converted from; ``TRACKLMM_USER_FILES=OLD=NEW`` (pairs
    separated by ':') says where each is here. The file must still be the one recorded (``verify``)."""
    path = Path(path)
    for pair in filter(None, os.environ.get(USER_FILES, "").split(os.pathsep)):
        old, mapped, new = pair.partition("=")
        if mapped and path.is_relative_to(old):
            return Path(new) / path.relative_to(old)
    return path


def verify(files: dict[str, dict], *, where: str) -> None:
    """The user's files are the ones converted: same size and time, or else the same hash."""
    for name, recorded in files.items():
        path = relocated(name)
        if not path.is_file():
            raise InputError(
                f"a weight file this model is built from is gone (recorded in {where}); where the files lie "
                f"elsewhere on this machine, map their folder: {USER_FILES}=<recorded folder>=<folder here>",
                file=path,
            )
        stat = path.stat()
        if (stat.st_size, stat.st_mtime_ns) == (recorded["size"], recorded["mtime_ns"]):
            continue
        if stat.st_size != recorded["size"] or _sha256(path) != recorded["sha256"]:
            raise InputError(
                f"this file changed since the model was converted (recorded in {where}); rerun the base stage",
                file=path,
            )


@dataclass
class Mapped:
    """One source file's tensors, by our name; the ignored ones with their rule; the unknown."""

    source: str
    tensors: dict[str, Callable[[], torch.Tensor]] = field(default_factory=dict)  # loaded on demand
    shapes: dict[str, tuple] = field(default_factory=dict)
    ignored: dict[str, str] = field(default_factory=dict)
    unknown: list[str] = field(default_factory=list)

    def refuse_unknown(self) -> None:
        if self.unknown:
            listed = ", ".join(sorted(self.unknown)[:10]) + (" ..." if len(self.unknown) > 10 else "")
            raise InputError(
                f"{len(self.unknown)} tensor(s) that no rule maps or ignores (their weights would be "
                f"dropped): {listed}",
                file=self.source,
            )


# -------------------------------------------------------------------------- Hugging Face Llama
LLM_ARCHITECTURE = (
    "vocab_size",
    "hidden_size",
    "intermediate_size",
    "num_hidden_layers",
    "num_attention_heads",
    "num_key_value_heads",
    "max_position_embeddings",
    "rms_norm_eps",
    "rope_theta",
)


def read_hf_config(directory: Path) -> dict:
    """The LLM sizes from a Hugging Face Llama ``config.json``; what we cannot build is refused."""
    path = Path(directory) / "config.json"
    if not path.is_file():
        raise InputError(
            "not a Hugging Face model directory (no config.json)", file=directory, field="training.base.llm_path"
        )
    raw = read_json(path, what="model config", max_bytes=SMALL_JSON_BYTES)
    if not isinstance(raw, dict):
        raise InputError("must be a JSON object (a Hugging Face model config)", file=path)
    if raw.get("model_type") != "llama":
        raise InputError(
            f"model_type {raw.get('model_type')!r}: only Llama checkpoints are supported", file=path, field="model_type"
        )
    rope = raw.get("rope_parameters") or {}
    scaling = raw.get("rope_scaling") or ({k: v for k, v in rope.items() if k != "rope_theta"} if rope else None)
    if scaling and (scaling.get("rope_type") or scaling.get("type")) not in (None, "default"):
        raise InputError(f"RoPE scaling {scaling} is not supported", file=path, field="rope_scaling")
    for key, wanted in (
        ("hidden_act", "silu"),
        ("tie_word_embeddings", False),
        ("attention_bias", False),
        ("mlp_bias", False),
    ):
        if key in raw and raw[key] != wanted:
            raise InputError(
                f"{raw[key]!r} is not supported (LLaMA-Adapter builds on {wanted!r})", file=path, field=key
            )
    values = {
        "rope_theta": rope.get("rope_theta", raw.get("rope_theta", 10000.0)),
        "num_key_value_heads": raw.get("num_key_value_heads", raw.get("num_attention_heads")),
    }
    for key in LLM_ARCHITECTURE:
        if key not in values:
            if key not in raw:
                raise InputError("missing", file=path, field=key)
            values[key] = raw[key]
    for key, value in values.items():
        whole = key not in ("rms_norm_eps", "rope_theta")
        kind = int if whole else (int, float)
        if isinstance(value, bool) or not isinstance(value, kind) or not math.isfinite(value) or value <= 0:
            raise InputError(f"{value!r} must be a {'whole number' if whole else 'number'} > 0", file=path, field=key)
    for heads, divides in (("num_attention_heads", "hidden_size"), ("num_key_value_heads", "num_attention_heads")):
        if values[divides] % values[heads]:
            raise InputError(f"{values[heads]} does not divide {divides} {values[divides]}", file=path, field=heads)
    if raw.get("head_dim") not in (None, values["hidden_size"] // values["num_attention_heads"]):
        raise InputError(
            "head_dim other than hidden_size / num_attention_heads is not supported", file=path, field="head_dim"
        )
    return values


SHARD_INDEX = "model.safetensors.index.json"


def hf_weight_files(directory: Path) -> list[Path]:
    """The files that hold the model: the shards ``model.safetensors.index.json`` names, or the one
    ``*.safetensors`` file of an unsharded directory. Other safetensors files beside an index (a
    stray copy, another export) are never read."""
    directory = Path(directory)
    index = directory / SHARD_INDEX
    if index.is_file():
        return sorted({directory / shard for shard in shard_map(directory).values()})
    files = sorted(directory.glob("*.safetensors"))
    if not files:
        pickled = sorted(p.name for p in directory.glob("*.bin")) + sorted(p.name for p in directory.glob("*.pth"))
        why = (
            f" (only {pickled[:2]}: pickles are never loaded; save it with safe_serialization=True)" if pickled else ""
        )
        raise InputError(f"no *.safetensors weights{why}", file=directory, field="training.base.llm_path")
    if len(files) > 1:
        raise InputError(
            f"{len(files)} safetensors files ({', '.join(p.name for p in files[:4])}) and no {SHARD_INDEX} "
            "saying which hold the model: keep the model's own files only, or add its shard index",
            file=directory,
            field="training.base.llm_path",
        )
    return files


def shard_map(directory: Path) -> dict[str, str]:
    """{tensor name: shard file name} from a sharded directory's index, checked: every shard a
    plain file name present in the directory."""
    index = Path(directory) / SHARD_INDEX
    raw = read_json(index, what="shard index")
    weight_map = raw.get("weight_map") if isinstance(raw, dict) else None
    if not isinstance(weight_map, dict) or not weight_map:
        raise InputError("needs a non-empty 'weight_map' {tensor name: shard file}", file=index, field="weight_map")
    for name, shard in weight_map.items():
        if not isinstance(shard, str) or Path(shard).name != shard or not (Path(directory) / shard).is_file():
            raise InputError(
                f"names {shard!r}, which is not a file in {directory}", file=index, field=f"weight_map.{name}"
            )
    return weight_map


def hf_llama_tensors(directory: Path) -> Mapped:
    """HF names -> ours (``llm.`` + name); the rotary ``inv_freq`` buffers some files carry are
    recomputed from the config, so they are ignored by rule. In a sharded directory each tensor is
    read from the shard its index names, and a shard tensor the index does not list is an error."""

    directory = Path(directory)
    mapped = Mapped(str(directory))
    index = shard_map(directory) if (directory / SHARD_INDEX).is_file() else None
    for stray in sorted(set(directory.glob("*.safetensors")) - set(hf_weight_files(directory))):
        mapped.ignored[stray.name] = f"not a shard of {SHARD_INDEX}: never read"
    found: set[str] = set()
    for file in hf_weight_files(directory):
        with open_safetensors(file, field="training.base.llm_path") as handle:
            for name in handle.keys():
                found.add(name)
                if index is not None and index.get(name) != file.name:
                    raise InputError(
                        f"tensor {name!r} is in this shard, but {SHARD_INDEX} puts it in {index.get(name)!r}",
                        file=file,
                    )
                if name.endswith("rotary_emb.inv_freq"):
                    mapped.ignored[name] = "rotary frequencies: recomputed from config.json"
                elif re.fullmatch(r"model\.(embed_tokens|norm|layers\.\d+\.[\w.]+)\.weight|lm_head\.weight", name):
                    mapped.shapes[f"llm.{name}"] = tuple(handle.get_slice(name).get_shape())
                    mapped.tensors[f"llm.{name}"] = _lazy_safetensor(file, name)
                else:
                    mapped.unknown.append(name)
    absent = sorted(set(index or ()) - found)
    if absent:
        raise InputError(
            f"{len(absent)} tensor(s) the index lists are in none of its shards: {', '.join(absent[:5])}",
            file=directory / SHARD_INDEX,
            field="weight_map",
        )
    return mapped


def _lazy_safetensor(file: Path, name: str) -> Callable[[], torch.Tensor]:
    def load() -> torch.Tensor:
        with open_safetensors(file) as handle:
            tensor = read_tensor(handle, name, file=file)
        require_finite({name: tensor}, file=file)
        return tensor

    return load


# ------------------------------------------------------------------------- LLaMA-Adapter V2
def read_torch_checkpoint(path: str | Path) -> dict:
    path = Path(path)
    if not path.is_file():
        raise InputError("checkpoint not found", file=path)
    try:
        return torch.load(path, map_location="cpu", weights_only=True, mmap=True)
    except Exception as err:  # UnpicklingError for foreign objects, RuntimeError for corrupt archives
        try:  # an old-format (non-zip) file cannot be memory-mapped
            return torch.load(path, map_location="cpu", weights_only=True)
        except Exception:
            raise InputError(
                f"refused: not a tensors-only checkpoint ({type(err).__name__}); pickled code is never loaded",
                file=path,
            ) from None


def read_adapter(path: str | Path) -> tuple[dict, dict[str, torch.Tensor]]:
    """(config, state) of a LLaMA-Adapter checkpoint: nested {"config", "model"} or a flat state."""
    raw = read_torch_checkpoint(path)
    nested = isinstance(raw, dict) and isinstance(raw.get("model"), dict)
    state = raw["model"] if nested else raw
    config = raw.get("config", {}) if nested and isinstance(raw.get("config"), dict) else {}
    if not isinstance(state, dict) or not state or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise InputError(
            "expected {'config': ..., 'model': {name: tensor}} or {name: tensor}", file=path, field="model"
        )
    if config.get("w_lora"):
        raise InputError(
            "a LoRA-BIAS checkpoint (config w_lora: true): its lora_* tensors have no place in this model; "
            "use the BIAS-7B checkpoint",
            file=path,
            field="config.w_lora",
        )
    return config, state


def permute_rotary(vector: torch.Tensor, n_heads: int) -> torch.Tensor:
    """Meta's interleaved rotary layout -> Hugging Face's half-split layout, along dim 0 (the
    permutation HF's conversion applies to wq / wk rows; wq's bias needs the same)."""
    dim = vector.shape[0]
    rest = vector.shape[1:]
    return vector.reshape(n_heads, dim // n_heads // 2, 2, *rest).transpose(1, 2).reshape(dim, *rest)


_ADAPTER_NAMES = {
    "clip_proj.weight": "query_former.clip_proj.weight",
    "clip_proj.bias": "query_former.clip_proj.bias",
    "clip_proj_norm.weight": "query_former.clip_proj_norm.weight",
    "clip_proj_norm.bias": "query_former.clip_proj_norm.bias",
    "visual_proj.weight": "query_former.visual_proj.weight",
    "visual_proj.bias": "query_former.visual_proj.bias",
    "visual_proj_norm.weight": "query_former.visual_proj_norm.weight",
    "visual_proj_norm.bias": "query_former.visual_proj_norm.bias",
    "visual_query.weight": "query_former.visual_query.weight",
    "adapter_query.weight": "llm.adapter_query.weight",
    "llama.norm.weight": "llm.model.norm.weight",
}
_ADAPTER_LAYER = {
    "attention.gate": "self_attn.gate",
    "attention.wq.bias": "self_attn.q_proj.bias",
    "attention.wo.bias": "self_attn.o_proj.bias",
    "feed_forward.w1.bias": "mlp.gate_proj.bias",
    "feed_forward.w2.bias": "mlp.down_proj.bias",
    "feed_forward.w3.bias": "mlp.up_proj.bias",
    "attention_norm.weight": "input_layernorm.weight",
    "ffn_norm.weight": "post_attention_layernorm.weight",
}
_BLOCK = r"(norm1|attn\.qkv|attn\.proj|norm2|mlp\.fc1|mlp\.fc2)\.(weight|bias)"


def map_adapter(
    state: dict[str, torch.Tensor],
    source: str,
    *,
    n_layers: int,
    adapter_layers: int,
    n_heads: int,
    depth: int,
    clip_from_adapter: bool,
) -> Mapped:
    """LLaMA-Adapter names -> ours, by rule. Ignored by rule: the gates of layers without adapter
    prompts (the checkpoint keeps one per layer, the model uses the last ``adapter_layers``), the
    CLIP text tower, and the adapter's CLIP when ``clip_from_adapter`` is False (another file
    gives CLIP). Anything else unmapped (LoRA tensors, a layer or block beyond the config) is
    ``unknown``."""
    mapped = Mapped(source)
    first_adapter = n_layers - adapter_layers

    def put(ours: str, tensor: torch.Tensor) -> None:
        mapped.tensors[ours] = lambda: tensor
        mapped.shapes[ours] = tuple(tensor.shape)

    for name, tensor in state.items():
        layer = re.fullmatch(r"llama\.layers\.(\d+)\.(.+)", name)
        block = re.fullmatch(rf"visual_blocks\.(\d+)\.{_BLOCK}", name)
        if name in _ADAPTER_NAMES:
            put(_ADAPTER_NAMES[name], tensor)
        elif block and int(block.group(1)) < depth:
            put(f"query_former.blocks.{name.removeprefix('visual_blocks.')}", tensor)
        elif layer and int(layer.group(1)) < n_layers and layer.group(2) in _ADAPTER_LAYER:
            index, rest = int(layer.group(1)), layer.group(2)
            if rest == "attention.gate" and index < first_adapter:
                mapped.ignored[name] = f"gates of the first {first_adapter} layer(s), which have no adapter prompt"
                continue
            if rest == "attention.wq.bias":
                tensor = permute_rotary(tensor, n_heads)
            put(f"llm.model.layers.{index}.{_ADAPTER_LAYER[rest]}", tensor)
        elif name.startswith("clip.") and not name.startswith("clip.visual."):
            mapped.ignored[name] = "CLIP text tower: never used"
        elif name.startswith("clip.visual.") and not clip_from_adapter:
            mapped.ignored[name] = "the adapter's CLIP: replaced by training.base.clip_checkpoint"
        elif name.startswith("clip.visual."):
            continue  # CLIP's own reader takes these (clip_tensors)
        else:
            mapped.unknown.append(name)
    return mapped


# --------------------------------------------------------------------------------------- CLIP
def clip_state(path: str | Path, prefix: str = "") -> dict[str, torch.Tensor]:
    """The tensors of a CLIP checkpoint (safetensors, or a tensors-only torch file, maybe wrapped
    in {"state_dict": ...} with DataParallel's ``module.``), keys without ``prefix``."""
    path = Path(path)
    if not path.is_file():
        raise InputError("CLIP checkpoint not found", file=path, field="model.clip.checkpoint")
    if path.suffix == ".safetensors":
        state = load_safetensors(path, field="model.clip.checkpoint")
    else:
        raw = read_torch_checkpoint(path)
        state = raw.get("model", raw) if prefix else raw.get("state_dict", raw)
        if not isinstance(state, dict):
            raise InputError("expected a mapping of tensors", file=path)
    state = {(k[len("module.") :] if k.startswith("module.") else k): v for k, v in state.items()}
    return {k[len(prefix) :]: v for k, v in state.items() if k.startswith(prefix) and isinstance(v, torch.Tensor)}


def clip_tensors(path: str | Path, prefix: str, visual_names: dict[str, tuple]) -> Mapped:
    """CLIP file tensors onto ``visual.*`` (open_clip and OpenAI use the same visual names); the
    text tower is ignored by rule, anything else is unknown."""
    mapped = Mapped(str(path))
    state = clip_state(path, prefix)
    require_finite(
        {k: v for k, v in state.items() if k.startswith("visual.")}, file=path, field="model.clip.checkpoint"
    )
    for name, tensor in state.items():
        if name.startswith("visual."):
            ours = name
            if ours.removeprefix("visual.") in visual_names:
                mapped.tensors[ours] = (lambda t: lambda: t)(tensor)
                mapped.shapes[ours] = tuple(tensor.shape)
            else:
                mapped.unknown.append(prefix + name)
        elif re.fullmatch(
            r"(transformer\..*|token_embedding\.weight|positional_embedding|ln_final\.(weight|bias)|"
            r"text_projection|logit_scale|attn_mask)",
            name,
        ):
            mapped.ignored[prefix + name] = "CLIP text tower: never used"
        else:
            mapped.unknown.append(prefix + name)
    return mapped


def open_clip_sidecar(path: str | Path) -> dict | None:
    """The ``open_clip_config.json`` open_clip ships beside its weight files (its model_cfg)."""
    sidecar = Path(path).parent / "open_clip_config.json"
    if not sidecar.is_file():
        return None
    raw = read_json(sidecar, what="open_clip config", max_bytes=SMALL_JSON_BYTES)
    if not isinstance(raw, dict) or not isinstance(raw.get("model_cfg", {}), dict):
        raise InputError("must be an object with a 'model_cfg' object", file=sidecar, field="model_cfg")
    return raw.get("model_cfg")
