"""Converters from the public weight layouts onto TrackLMM.

- a Hugging Face Llama-2 directory (``from_pretrained(local path)``, offline) -> ``model.llm``;
- an open_clip ViT-L-14 checkpoint file -> ``model.visual`` (see clip_encoder.build_visual);
- the public LLaMA-Adapter-V2 multimodal checkpoint (``*_BIAS-7B.pth``: {"config", "model"}) ->
  query former, adapter prompts, gates, biases and norms. It is read with
  ``torch.load(weights_only=True)``: a file that needs arbitrary unpickling is refused.
"""

from __future__ import annotations

import re
from pathlib import Path

import torch

from tracklmm.errors import InputError


def permute_rotary(vector: torch.Tensor, n_heads: int) -> torch.Tensor:
    """Meta's interleaved rotary layout -> Hugging Face's half-split layout, along dim 0 (the
    permutation HF's conversion applies to wq / wk rows; wq's bias needs the same)."""
    dim = vector.shape[0]
    rest = vector.shape[1:]
    return vector.reshape(n_heads, dim // n_heads // 2, 2, *rest).transpose(1, 2).reshape(dim, *rest)


def load_hf_llama(model, directory: str | Path) -> list[str]:
    """Copy a local HF Llama checkpoint into model.llm; returns the model's tensors it did not set
    (only the adapter's own: prompts, gates, the added biases)."""
    from transformers import LlamaForCausalLM

    directory = Path(directory)
    if not directory.is_dir():
        raise InputError("Llama checkpoint directory not found", file=directory, field="model.llm_path")
    try:
        source = LlamaForCausalLM.from_pretrained(str(directory), local_files_only=True, dtype=torch.float32)
    except (OSError, ValueError) as err:
        raise InputError(f"not a loadable Hugging Face Llama directory ({str(err)[:200]})", file=directory) from None
    state = source.state_dict()
    target = model.llm.state_dict()
    wrong = [k for k in state if k in target and state[k].shape != target[k].shape]
    unknown = [k for k in state if k not in target and "rotary_emb" not in k]
    if wrong or unknown:
        raise InputError(f"checkpoint does not fit the configured LLM (wrong shape: {wrong[:4]}, unknown: {unknown[:4]})",
                         file=directory)
    result = model.llm.load_state_dict(state, strict=False)
    return sorted(result.missing_keys)


def adapter_key_map(name: str, n_layers: int) -> str | None:
    """A LLaMA-Adapter-V2 checkpoint key -> our parameter name (None: a tensor we do not use)."""
    simple = {"clip_proj.weight": "query_former.clip_proj.weight", "clip_proj.bias": "query_former.clip_proj.bias",
              "clip_proj_norm.weight": "query_former.clip_proj_norm.weight",
              "clip_proj_norm.bias": "query_former.clip_proj_norm.bias",
              "visual_proj.weight": "query_former.visual_proj.weight", "visual_proj.bias": "query_former.visual_proj.bias",
              "visual_proj_norm.weight": "query_former.visual_proj_norm.weight",
              "visual_proj_norm.bias": "query_former.visual_proj_norm.bias",
              "visual_query.weight": "query_former.visual_query.weight",
              "adapter_query.weight": "llm.adapter_query.weight", "llama.norm.weight": "llm.model.norm.weight"}
    if name in simple:
        return simple[name]
    match = re.fullmatch(r"visual_blocks\.(\d+)\.(.+)", name)
    if match:
        return f"query_former.blocks.{match.group(1)}.{match.group(2)}"
    match = re.fullmatch(r"llama\.layers\.(\d+)\.(.+)", name)
    if match:
        layer, rest = match.groups()
        ours = {"attention.gate": "self_attn.gate", "attention.wq.bias": "self_attn.q_proj.bias",
                "attention.wo.bias": "self_attn.o_proj.bias", "feed_forward.w1.bias": "mlp.gate_proj.bias",
                "feed_forward.w2.bias": "mlp.down_proj.bias", "feed_forward.w3.bias": "mlp.up_proj.bias",
                "attention_norm.weight": "input_layernorm.weight", "ffn_norm.weight": "post_attention_layernorm.weight"}
        if rest in ours and int(layer) < n_layers:
            return f"llm.model.layers.{layer}.{ours[rest]}"
    return None


def read_torch_checkpoint(path: str | Path) -> dict:
    path = Path(path)
    if not path.is_file():
        raise InputError("checkpoint not found", file=path)
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # UnpicklingError for foreign objects, RuntimeError for corrupt archives
        raise InputError(f"refused: not a tensors-only checkpoint ({type(err).__name__}); "
                         "pickled code is never loaded", file=path) from None


def load_llama_adapter(model, path: str | Path) -> dict[str, list[str]]:
    """Map a LLaMA-Adapter-V2 multimodal checkpoint onto model; returns what was loaded / skipped."""
    raw = read_torch_checkpoint(path)
    state = raw.get("model", raw) if isinstance(raw, dict) else None
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise InputError("expected {'config': ..., 'model': {name: tensor}}", file=path, field="model")
    params = dict(model.named_parameters())
    n_layers = model.cfg.llm.num_hidden_layers
    n_heads = model.cfg.llm.num_attention_heads
    loaded, skipped, problems = [], [], []
    with torch.no_grad():
        for name, tensor in state.items():
            ours = adapter_key_map(name, n_layers)
            if ours is None or ours not in params:
                skipped.append(name)  # e.g. the gate of layer 0, which carries no adapter
                continue
            if name.endswith("attention.wq.bias"):
                tensor = permute_rotary(tensor, n_heads)
            if tensor.shape != params[ours].shape:
                problems.append(f"{name} {tuple(tensor.shape)} -> {ours} {tuple(params[ours].shape)}")
                continue
            params[ours].copy_(tensor.to(params[ours].dtype))
            loaded.append(ours)
    if problems:
        raise InputError("LLaMA-Adapter checkpoint does not fit the model (" + "; ".join(problems[:5]) + ")", file=path)
    if not loaded:
        raise InputError("no LLaMA-Adapter tensor names found", file=path, field="model")
    return {"loaded": loaded, "skipped": skipped}
