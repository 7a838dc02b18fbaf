"""LLaMA-Adapter V2 as a small extension of transformers' LlamaForCausalLM.

What it adds to the plain model:
- adapter prompts: ``adapter_len`` learnable tokens for each of the last ``adapter_layers``
  layers; the visual queries are added to each layer's prompt;
- one overridden attention (``AdapterAttention``): the layer's own rotated queries attend to the
  prompt through the layer's own k / v projections (no RoPE on the prompt), with a separate
  softmax, scaled per head by tanh(gate), gate zero-initialised, added before o_proj;
- bias tuning: zero-initialised biases on q_proj, o_proj and the three MLP projections.
With gates and biases at zero the model computes exactly what the plain Llama computes.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn
from transformers import LlamaConfig, LlamaForCausalLM
from transformers.models.llama.modeling_llama import LlamaAttention, apply_rotary_pos_emb

from tracklmm.model.config import LLMConfig

BIAS_TUNED = ("self_attn.q_proj", "self_attn.o_proj", "mlp.gate_proj", "mlp.up_proj", "mlp.down_proj")


class AdapterAttention(LlamaAttention):
    """LlamaAttention plus gated attention over the layer's adapter prompt (set per forward)."""

    prompt: torch.Tensor | None = None  # (B, adapter_len, hidden) for the current forward
    _queries: torch.Tensor | None = None

    def _keep_queries(self, module, inputs, output) -> None:
        self._queries = output

    def forward(self, hidden_states: torch.Tensor, *args, **kwargs):
        out, weights = super().forward(hidden_states, *args, **kwargs)
        if self.prompt is None:
            return out, weights
        cos, sin = kwargs.get("position_embeddings") or args[0]
        b, s = hidden_states.shape[:2]
        q = self._queries.view(b, s, -1, self.head_dim).transpose(1, 2)
        q, _ = apply_rotary_pos_emb(q, q, cos, sin)
        prompt = self.prompt.to(hidden_states.dtype)
        k = self.k_proj(prompt).view(b, prompt.shape[1], -1, self.head_dim).transpose(1, 2)
        v = self.v_proj(prompt).view(b, prompt.shape[1], -1, self.head_dim).transpose(1, 2)
        k = k.repeat_interleave(self.num_key_value_groups, dim=1)
        v = v.repeat_interleave(self.num_key_value_groups, dim=1)
        scores = F.softmax(torch.matmul(q, k.transpose(2, 3)).float() * self.scaling, dim=-1).to(q.dtype)
        adapted = torch.matmul(torch.tanh(self.gate).to(q.dtype) * scores, v)
        adapted = adapted.transpose(1, 2).reshape(b, s, -1)
        return out + F.linear(adapted, self.o_proj.weight), weights


def llama_config(cfg: LLMConfig) -> LlamaConfig:
    return LlamaConfig(
        vocab_size=cfg.vocab_size,
        hidden_size=cfg.hidden_size,
        intermediate_size=cfg.intermediate_size,
        num_hidden_layers=cfg.num_hidden_layers,
        num_attention_heads=cfg.num_attention_heads,
        num_key_value_heads=cfg.num_key_value_heads,
        max_position_embeddings=cfg.max_position_embeddings,
        rms_norm_eps=cfg.rms_norm_eps,
        rope_theta=cfg.rope_theta,
        tie_word_embeddings=False,
        bos_token_id=1,
        eos_token_id=2,
        pad_token_id=0,
        attn_implementation="sdpa",
    )


def add_adapter(model: LlamaForCausalLM, cfg: LLMConfig) -> LlamaForCausalLM:
    """Turn a plain Llama into LLaMA-Adapter V2 in place (biases, prompts, gated attention)."""
    layers = model.model.layers
    for layer in layers:
        for name in BIAS_TUNED:
            linear = layer.get_submodule(name)
            if linear.bias is None:
                linear.bias = nn.Parameter(
                    torch.zeros(linear.out_features, device=linear.weight.device, dtype=linear.weight.dtype)
                )
    for layer in layers[len(layers) - cfg.adapter_layers :]:
        attention = layer.self_attn
        attention.__class__ = AdapterAttention
        attention.gate = nn.Parameter(
            torch.full(
                (1, attention.config.num_attention_heads, 1, 1), cfg.gate_init, device=attention.q_proj.weight.device
            )
        )
        attention.q_proj.register_forward_hook(attention._keep_queries)
    model.adapter_query = nn.Embedding(
        cfg.adapter_len * cfg.adapter_layers, cfg.hidden_size, device=model.model.embed_tokens.weight.device
    )
    nn.init.normal_(model.adapter_query.weight, std=0.02)
    return model


def adapter_layers(model: LlamaForCausalLM) -> list[AdapterAttention]:
    return [layer.self_attn for layer in model.model.layers if isinstance(layer.self_attn, AdapterAttention)]


def set_prompts(model: LlamaForCausalLM, visual_queries: torch.Tensor | None, cfg: LLMConfig) -> None:
    """Give each adapter layer its prompt for the next forward / generate (None: plain Llama)."""
    layers = adapter_layers(model)
    if visual_queries is None:
        for attention in layers:
            attention.prompt = None
        return
    prompts = model.adapter_query.weight.view(cfg.adapter_layers, cfg.adapter_len, cfg.hidden_size)
    for attention, prompt in zip(layers, prompts):
        attention.prompt = prompt[None] + visual_queries


def build_llm(cfg: LLMConfig) -> LlamaForCausalLM:
    return add_adapter(LlamaForCausalLM(llama_config(cfg)), cfg)
