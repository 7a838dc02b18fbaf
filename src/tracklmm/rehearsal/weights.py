"""Stand-ins for the user's weight files, in their exact public layouts, at any width.

- ``write_hf_llama``: a Hugging Face Llama directory (config.json, safetensors, tokenizer files)
  saved by transformers itself; with ``hub_layout`` as Llama-2-7b-hf ships (fp16 shards and their
  index, pickled .bin shards beside them, a Llama tokenizer without a pad token);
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
from safetensors.torch import load_file, save_file
from tokenizers import Tokenizer, decoders, models, normalizers, trainers

from tracklmm.model.tokenizer import train_bpe


def _random(generator: torch.Generator, *shape: int) -> torch.Tensor:
    return torch.randn(*shape, generator=generator) * 0.05


def write_hf_llama(
    directory: Path,
    *,
    vocab_size: int,
    hidden_size: int,
    intermediate_size: int,
    layers: int,
    heads: int,
    max_positions: int,
    rms_norm_eps: float = 1e-5,
    rope_theta: float = 10000.0,
    tokenizer_corpus: list[str],
    seed: int = 0,
    hub_layout: bool = False,
) -> Path:
    """A tiny Llama saved by transformers (safetensors) with a byte-level BPE tokenizer beside it.
    ``hub_layout``: as meta-llama/Llama-2-7b-hf ships: fp16 safetensors shards with their index,
    the pickled ``pytorch_model-*.bin`` shards and their index beside them (never to be read), and
    a Llama tokenizer (byte-fallback BPE on "▁"-joined words, <unk> 0 <s> 1 </s> 2, no pad token)."""
    # transformers only where a tokenizer, model or scheduler is built
    from transformers import LlamaConfig, LlamaForCausalLM

    directory = Path(directory)
    config = LlamaConfig(
        vocab_size=vocab_size,
        hidden_size=hidden_size,
        intermediate_size=intermediate_size,
        num_hidden_layers=layers,
        num_attention_heads=heads,
        num_key_value_heads=heads,
        max_position_embeddings=max_positions,
        rms_norm_eps=rms_norm_eps,
        rope_theta=rope_theta,
        bos_token_id=1,
        eos_token_id=2,
        tie_word_embeddings=False,
    )
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        model = LlamaForCausalLM(config)
        with torch.no_grad():  # norms away from 1 so that a norm left unloaded would show
            for name, param in model.named_parameters():
                if "norm" in name:
                    param.uniform_(0.5, 1.5)
    if not hub_layout:
        model.save_pretrained(directory)
        tokenizer = train_bpe(tokenizer_corpus, vocab_size, directory / "bpe")
        tokenizer.save_pretrained(directory)
        for leftover in (directory / "bpe").iterdir():
            leftover.unlink()
        (directory / "bpe").rmdir()
        return directory
    model.half().save_pretrained(directory, max_shard_size="1MB")
    shards = json.loads((directory / "model.safetensors.index.json").read_text())["weight_map"]
    pickled = {
        name: f"pytorch_model-{shard.split('-', 1)[1].removesuffix('.safetensors')}.bin"
        for name, shard in shards.items()
    }
    state = model.state_dict()
    for shard in sorted(set(pickled.values())):
        torch.save({n: state[n] for n, s in pickled.items() if s == shard}, directory / shard)
    (directory / "pytorch_model.bin.index.json").write_text(json.dumps({"metadata": {}, "weight_map": pickled}))
    write_llama_tokenizer(directory, tokenizer_corpus, vocab_size)
    return directory


def write_llama_tokenizer(directory: Path, corpus: list[str], vocab_size: int) -> None:
    """tokenizer.json, tokenizer_config.json and special_tokens_map.json as Llama-2's hub folder
    has them: byte-fallback BPE over "▁"-joined words, <unk> 0, <s> 1, </s> 2, no pad token."""

    tokenizer = Tokenizer(models.BPE(unk_token="<unk>", byte_fallback=True, fuse_unk=True))
    tokenizer.normalizer = normalizers.Sequence([normalizers.Prepend("▁"), normalizers.Replace(" ", "▁")])
    tokenizer.decoder = decoders.Sequence(
        [decoders.Replace("▁", " "), decoders.ByteFallback(), decoders.Fuse(), decoders.Strip(" ", 1, 0)]
    )
    byte_tokens = [f"<0x{b:02X}>" for b in range(256)]
    trainer = trainers.BpeTrainer(
        vocab_size=vocab_size, special_tokens=["<unk>", "<s>", "</s>", *byte_tokens], show_progress=False
    )
    tokenizer.train_from_iterator(corpus, trainer=trainer)
    tokenizer.save(str(directory / "tokenizer.json"))
    specials = {"bos_token": "<s>", "eos_token": "</s>", "unk_token": "<unk>"}
    (directory / "special_tokens_map.json").write_text(json.dumps(specials))
    (directory / "tokenizer_config.json").write_text(
        json.dumps(
            {
                "tokenizer_class": "LlamaTokenizer",
                "add_bos_token": True,
                "add_eos_token": False,
                "legacy": False,
                "model_max_length": 1_000_000_000_000_000_019_884_624_838_656,
                **specials,
            }
        )
    )


def adapter_state(
    *,
    hidden_size: int,
    intermediate_size: int,
    layers: int,
    heads: int,
    adapter_len: int,
    adapter_layers: int,
    v_dim: int,
    v_depth: int,
    clip_dim: int,
    n_query: int,
    seed: int = 0,
) -> dict:
    """The BIAS-7B tensors (the trainable subset of LLaMA-Adapter V2), Meta names, random values."""
    g = torch.Generator().manual_seed(seed)
    state = {
        "clip_proj.weight": _random(g, v_dim, clip_dim),
        "clip_proj.bias": _random(g, v_dim),
        "clip_proj_norm.weight": 1 + _random(g, v_dim),
        "clip_proj_norm.bias": _random(g, v_dim),
        "visual_query.weight": _random(g, n_query, v_dim),
        "visual_proj.weight": _random(g, hidden_size, v_dim),
        "visual_proj.bias": _random(g, hidden_size),
        "visual_proj_norm.weight": 1 + _random(g, hidden_size),
        "visual_proj_norm.bias": _random(g, hidden_size),
        "adapter_query.weight": _random(g, adapter_len * adapter_layers, hidden_size),
        "llama.norm.weight": 1 + _random(g, hidden_size),
    }
    for block in range(v_depth):
        p = f"visual_blocks.{block}."
        state.update(
            {
                p + "norm1.weight": 1 + _random(g, v_dim),
                p + "norm1.bias": _random(g, v_dim),
                p + "attn.qkv.weight": _random(g, 3 * v_dim, v_dim),
                p + "attn.qkv.bias": _random(g, 3 * v_dim),
                p + "attn.proj.weight": _random(g, v_dim, v_dim),
                p + "attn.proj.bias": _random(g, v_dim),
                p + "norm2.weight": 1 + _random(g, v_dim),
                p + "norm2.bias": _random(g, v_dim),
                p + "mlp.fc1.weight": _random(g, 4 * v_dim, v_dim),
                p + "mlp.fc1.bias": _random(g, 4 * v_dim),
                p + "mlp.fc2.weight": _random(g, v_dim, 4 * v_dim),
                p + "mlp.fc2.bias": _random(g, v_dim),
            }
        )
    for layer in range(layers):  # one gate per layer, as the release has; only the last adapter_layers are used
        p = f"llama.layers.{layer}."
        state.update(
            {
                p + "attention.gate": _random(g, 1, heads, 1, 1),
                p + "attention.wq.bias": _random(g, hidden_size),
                p + "attention.wo.bias": _random(g, hidden_size),
                p + "feed_forward.w1.bias": _random(g, intermediate_size),
                p + "feed_forward.w2.bias": _random(g, hidden_size),
                p + "feed_forward.w3.bias": _random(g, intermediate_size),
                p + "attention_norm.weight": 1 + _random(g, hidden_size),
                p + "ffn_norm.weight": 1 + _random(g, hidden_size),
            }
        )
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
    # open_clip (timm, torchvision: ~2.6 s) only where a CLIP tower is built
    import open_clip

    if config_file:
        open_clip.add_model_config(config_file)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        model = open_clip.create_model(model_name)
    return {name: tensor.detach().clone() for name, tensor in model.state_dict().items()}


def write_open_clip(path: Path, state: dict, model_cfg: dict) -> Path:
    """open_clip's own file layout: safetensors weights and ``open_clip_config.json`` beside them."""

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    save_file({k: v.contiguous() for k, v in state.items()}, str(path))
    (path.parent / "open_clip_config.json").write_text(json.dumps({"model_cfg": model_cfg}, indent=1))
    return path


def meta_to_hf_rows(head_dim: int) -> list[int]:
    """HF's half-split rotary layout: row i of a head holds Meta's interleaved row j, the first
    half the even rows (the real parts), the second half the odd rows (the imaginary parts)."""
    half = head_dim // 2
    return [2 * i for i in range(half)] + [2 * i + 1 for i in range(half)]


def expected_base_tensors(llama_dir: Path, adapter: dict, clip: dict, llm) -> dict[str, torch.Tensor]:
    """Every tensor of the converted image model, worked out from the stand-in files by the public
    layouts alone (not by the converter): the HF Llama as saved, the adapter's Meta names mapped
    by hand (w1 the gate, w3 the up projection, the wq bias re-ordered for HF's rotary layout, the
    adapter's trained norms over the Llama's), CLIP's visual tower."""

    index = Path(llama_dir) / "model.safetensors.index.json"
    files = (
        sorted({Path(llama_dir) / f for f in json.loads(index.read_text())["weight_map"].values()})
        if index.is_file()
        else [Path(llama_dir) / "model.safetensors"]
    )
    out = {f"llm.{name}": tensor for file in files for name, tensor in load_file(str(file)).items()}
    head = llm.hidden_size // llm.num_attention_heads
    rows = torch.tensor([h * head + r for h in range(llm.num_attention_heads) for r in meta_to_hf_rows(head)])
    first_adapter = llm.num_hidden_layers - llm.adapter_layers
    for layer in range(llm.num_hidden_layers):
        meta, ours = f"llama.layers.{layer}.", f"llm.model.layers.{layer}."
        out[ours + "self_attn.q_proj.bias"] = adapter[meta + "attention.wq.bias"][rows]
        out[ours + "self_attn.o_proj.bias"] = adapter[meta + "attention.wo.bias"]
        out[ours + "mlp.gate_proj.bias"] = adapter[meta + "feed_forward.w1.bias"]
        out[ours + "mlp.up_proj.bias"] = adapter[meta + "feed_forward.w3.bias"]
        out[ours + "mlp.down_proj.bias"] = adapter[meta + "feed_forward.w2.bias"]
        out[ours + "input_layernorm.weight"] = adapter[meta + "attention_norm.weight"]
        out[ours + "post_attention_layernorm.weight"] = adapter[meta + "ffn_norm.weight"]
        if layer >= first_adapter:
            out[ours + "self_attn.gate"] = adapter[meta + "attention.gate"]
    out["llm.model.norm.weight"] = adapter["llama.norm.weight"]
    out["llm.adapter_query.weight"] = adapter["adapter_query.weight"]
    for name in (
        "clip_proj.weight",
        "clip_proj.bias",
        "clip_proj_norm.weight",
        "clip_proj_norm.bias",
        "visual_query.weight",
        "visual_proj.weight",
        "visual_proj.bias",
        "visual_proj_norm.weight",
        "visual_proj_norm.bias",
    ):
        out[f"query_former.{name}"] = adapter[name]
    for name, tensor in adapter.items():
        if name.startswith("visual_blocks."):
            out["query_former.blocks." + name.removeprefix("visual_blocks.")] = tensor
    out.update({name: tensor for name, tensor in clip.items() if name.startswith("visual.")})
    return out
