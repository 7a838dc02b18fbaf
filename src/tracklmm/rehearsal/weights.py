"""Stand-ins for the user's weight files, in their exact public layouts, at any width.

- ``write_hf_llama``: a Hugging Face Llama directory (config.json, model.safetensors, tokenizer
  files) saved by transformers itself, as Llama-2-7b-hf ships;
- ``write_adapter_checkpoint``: a LLaMA-Adapter-V2 ``BIAS-7B.pth`` ({"config", "model"}, Meta
  names, one gate per layer, the wq bias in Meta's interleaved rotary layout), optionally with
  OpenAI CLIP's tensors under ``clip.`` or LoRA tensors (a LORA-BIAS file);
- ``write_open_clip``: an open_clip weights file with its ``open_clip_config.json``.
The names are spelled out here from the public layouts (reference/PAPER.md), not taken from the
converter's key map, so the converter's tests check it against an independent account.
"""

from __future__ import annotations

import json
from pathlib import Path

import torch


def _random(generator: torch.Generator, *shape: int) -> torch.Tensor:
    return torch.randn(*shape, generator=generator) * 0.05


def write_hf_llama(directory: Path, *, vocab_size: int, hidden_size: int, intermediate_size: int, layers: int,
                   heads: int, max_positions: int, rms_norm_eps: float = 1e-5, rope_theta: float = 10000.0,
                   tokenizer_corpus: list[str], seed: int = 0) -> Path:
    """A tiny Llama saved by transformers (safetensors) with a byte-level BPE tokenizer beside it."""
    from transformers import LlamaConfig, LlamaForCausalLM

    from tracklmm.model.tokenizer import train_bpe

    directory = Path(directory)
    config = LlamaConfig(vocab_size=vocab_size, hidden_size=hidden_size, intermediate_size=intermediate_size,
                         num_hidden_layers=layers, num_attention_heads=heads, num_key_value_heads=heads,
                         max_position_embeddings=max_positions, rms_norm_eps=rms_norm_eps, rope_theta=rope_theta,
                         bos_token_id=1, eos_token_id=2, tie_word_embeddings=False)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        model = LlamaForCausalLM(config)
        with torch.no_grad():  # norms away from 1 so that a norm left unloaded would show
            for name, param in model.named_parameters():
                if "norm" in name:
                    param.uniform_(0.5, 1.5)
    model.save_pretrained(directory, safe_serialization=True)
    tokenizer = train_bpe(tokenizer_corpus, vocab_size, directory / "bpe")
    tokenizer.save_pretrained(directory)
    for leftover in (directory / "bpe").iterdir():
        leftover.unlink()
    (directory / "bpe").rmdir()
    return directory


def adapter_state(*, hidden_size: int, intermediate_size: int, layers: int, heads: int, adapter_len: int,
                  adapter_layers: int, v_dim: int, v_depth: int, clip_dim: int, n_query: int, seed: int = 0) -> dict:
    """The BIAS-7B tensors (the trainable subset of LLaMA-Adapter V2), Meta names, random values."""
    g = torch.Generator().manual_seed(seed)
    state = {"clip_proj.weight": _random(g, v_dim, clip_dim), "clip_proj.bias": _random(g, v_dim),
             "clip_proj_norm.weight": 1 + _random(g, v_dim), "clip_proj_norm.bias": _random(g, v_dim),
             "visual_query.weight": _random(g, n_query, v_dim),
             "visual_proj.weight": _random(g, hidden_size, v_dim), "visual_proj.bias": _random(g, hidden_size),
             "visual_proj_norm.weight": 1 + _random(g, hidden_size), "visual_proj_norm.bias": _random(g, hidden_size),
             "adapter_query.weight": _random(g, adapter_len * adapter_layers, hidden_size),
             "llama.norm.weight": 1 + _random(g, hidden_size)}
    for block in range(v_depth):
        p = f"visual_blocks.{block}."
        state.update({p + "norm1.weight": 1 + _random(g, v_dim), p + "norm1.bias": _random(g, v_dim),
                      p + "attn.qkv.weight": _random(g, 3 * v_dim, v_dim), p + "attn.qkv.bias": _random(g, 3 * v_dim),
                      p + "attn.proj.weight": _random(g, v_dim, v_dim), p + "attn.proj.bias": _random(g, v_dim),
                      p + "norm2.weight": 1 + _random(g, v_dim), p + "norm2.bias": _random(g, v_dim),
                      p + "mlp.fc1.weight": _random(g, 4 * v_dim, v_dim), p + "mlp.fc1.bias": _random(g, 4 * v_dim),
                      p + "mlp.fc2.weight": _random(g, v_dim, 4 * v_dim), p + "mlp.fc2.bias": _random(g, v_dim)})
    for layer in range(layers):  # one gate per layer, as the release has; only the last adapter_layers are used
        p = f"llama.layers.{layer}."
        state.update({p + "attention.gate": _random(g, 1, heads, 1, 1), p + "attention.wq.bias": _random(g, hidden_size),
                      p + "attention.wo.bias": _random(g, hidden_size),
                      p + "feed_forward.w1.bias": _random(g, intermediate_size),
                      p + "feed_forward.w2.bias": _random(g, hidden_size),
                      p + "feed_forward.w3.bias": _random(g, intermediate_size),
                      p + "attention_norm.weight": 1 + _random(g, hidden_size),
                      p + "ffn_norm.weight": 1 + _random(g, hidden_size)})
    return state


def write_adapter_checkpoint(path: Path, state: dict, *, clip_state: dict | None = None, lora_rank: int = 0) -> Path:
    """``{"config", "model"}`` as ``torch.save`` writes it (tensors and plain types only)."""
    model = dict(state)
    if clip_state:
        model.update({f"clip.{name}": tensor for name, tensor in clip_state.items()})
    if lora_rank:
        hidden = state["llama.norm.weight"].shape[0]
        model["llama.layers.0.attention.lora_wq_l1.weight"] = torch.zeros(lora_rank, hidden)
        model["llama.layers.0.attention.lora_wq_l2.weight"] = torch.zeros(hidden, lora_rank)
    config = {"w_bias": True, "w_lora": False, "lora_rank": 16, "max_seq_len": 512, "max_batch_size": 1}
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save({"config": config, "model": model}, path)
    return path


def clip_model_state(model_name: str, config_file: Path | None = None, seed: int = 0) -> dict:
    """A whole open_clip CLIP's state (vision and text towers), random, as OpenAI's layout names it."""
    import open_clip

    if config_file:
        open_clip.add_model_config(config_file)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        model = open_clip.create_model(model_name)
    return {name: tensor.detach().clone() for name, tensor in model.state_dict().items()}


def write_open_clip(path: Path, state: dict, model_cfg: dict) -> Path:
    """open_clip's own file layout: safetensors weights and ``open_clip_config.json`` beside them."""
    from safetensors.torch import save_file

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    save_file({k: v.contiguous() for k, v in state.items()}, str(path))
    (path.parent / "open_clip_config.json").write_text(json.dumps({"model_cfg": model_cfg}, indent=1))
    return path
