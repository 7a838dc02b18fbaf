"""LLaMA-Adapter V2 as a small extension of transformers' LlamaForCausalLM.

What it adds to the plain model:
- adapter prompts: ``adapter_len`` learnable tokens for each of the last ``adapter_layers``
  layers; the visual queries are added to each layer's prompt;
- one overridden attention (``AdapterAttention``, in the last ``adapter_layers`` layers): the
  layer's own rotated queries attend to the prompt through the layer's own k / v projections (no
  RoPE on the prompt), with a separate softmax, scaled per head by tanh(gate), projected by o_proj's
  weight and added to the attention output; the prompts are an argument of each forward;
- bias tuning: zero-initialised biases on q_proj, o_proj and the three MLP projections.
With gates and biases at zero the model computes exactly what the plain Llama computes.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn
from transformers import LlamaConfig, LlamaForCausalLM
from transformers.modeling_utils import ALL_ATTENTION_FUNCTIONS
from transformers.models.llama.modeling_llama import LlamaAttention, apply_rotary_pos_emb, eager_attention_forward

from tracklmm.model.config import LLMConfig

BIAS_TUNED = ("self_attn.q_proj", "self_attn.o_proj", "mlp.gate_proj", "mlp.up_proj", "mlp.down_proj")


class AdapterAttention(LlamaAttention):
    """LlamaAttention plus gated attention over this layer's adapter prompt, which comes with each
    forward (``adapter_prompts``: one (B, adapter_len, hidden) per adapter layer): nothing is kept
    on the module between calls."""

    def __init__(self, config: LlamaConfig, layer_idx: int, prompt_index: int, gate_init: float):
        super().__init__(config, layer_idx)
        self.prompt_index = prompt_index  # this layer's prompt is adapter_prompts[prompt_index]
        self.gate = nn.Parameter(torch.full((1, config.num_attention_heads, 1, 1), gate_init))

    def forward(
        self,
        hidden_states: torch.Tensor,
        position_embeddings: tuple[torch.Tensor, torch.Tensor],
        attention_mask: torch.Tensor | None = None,
        cache=None,
        adapter_prompts: tuple[torch.Tensor, ...] | None = None,
        **kwargs,
    ):
        b, s = hidden_states.shape[:2]
        shape = (b, s, -1, self.head_dim)
        queries = self.q_proj(hidden_states)  # (B, S, heads * head_dim)
        q = queries.view(shape).transpose(1, 2)  # (B, heads, S, head_dim)
        k = self.k_proj(hidden_states).view(shape).transpose(1, 2)  # (B, kv_heads, S, head_dim)
        v = self.v_proj(hidden_states).view(shape).transpose(1, 2)
        cos, sin = position_embeddings
        q, k = apply_rotary_pos_emb(q, k, cos, sin)
        if cache is not None:
            k, v = cache.update(k, v, self.layer_idx, kwargs=kwargs)
        attend = ALL_ATTENTION_FUNCTIONS.get_interface(self.config._attn_implementation, eager_attention_forward)
        out, weights = attend(
            self,
            q,
            k,
            v,
            attention_mask,
            dropout=0.0 if not self.training else self.attention_dropout,
            scaling=self.scaling,
            **kwargs,
        )
        out = self.o_proj(out.reshape(b, s, -1).contiguous())  # (B, S, hidden)
        if adapter_prompts is None:
            return out, weights
        # The prompt's queries: the same projection, rotated on a branch of their own (one graph
        # node fewer changes the gradients' summation order, so trained numbers by a float bit).
        own = queries.view(shape).transpose(1, 2)
        rotated, _ = apply_rotary_pos_emb(own, own, cos, sin)
        adapted = self.prompt_attention(rotated, adapter_prompts[self.prompt_index])
        return out + F.linear(adapted, self.o_proj.weight), weights

    def prompt_attention(self, q: torch.Tensor, prompt: torch.Tensor) -> torch.Tensor:
        """The rotated queries (B, heads, S, head_dim) attend to the prompt (B, adapter_len, hidden)
        through the layer's own k / v (no RoPE on the prompt), with their own softmax, per head
        scaled by tanh(gate) -> (B, S, heads * head_dim), before o_proj."""
        b, s = q.shape[0], q.shape[2]
        prompt = prompt.to(q.dtype)
        k = self.k_proj(prompt).view(b, prompt.shape[1], -1, self.head_dim).transpose(1, 2)  # (B, kv_heads, L, hd)
        v = self.v_proj(prompt).view(b, prompt.shape[1], -1, self.head_dim).transpose(1, 2)
        k = k.repeat_interleave(self.num_key_value_groups, dim=1)  # (B, heads, L, head_dim)
        v = v.repeat_interleave(self.num_key_value_groups, dim=1)
        scores = F.softmax(torch.matmul(q, k.transpose(2, 3)).float() * self.scaling, dim=-1).to(q.dtype)
        adapted = torch.matmul(torch.tanh(self.gate).to(q.dtype) * scores, v)  # (B, heads, S, head_dim)
        return adapted.transpose(1, 2).reshape(b, s, -1)


class AdapterLlamaForCausalLM(LlamaForCausalLM):
    """LlamaForCausalLM whose forward takes ``adapter_prompts`` and hands them down to every layer
    (generate passes them to each step's forward)."""

    def forward(
        self,
        input_ids: torch.LongTensor | None = None,
        attention_mask: torch.Tensor | None = None,
        position_ids: torch.LongTensor | None = None,
        cache=None,
        inputs_embeds: torch.Tensor | None = None,
        labels: torch.LongTensor | None = None,
        use_cache: bool | None = None,
        logits_to_keep: int | torch.Tensor = 0,
        adapter_prompts: tuple[torch.Tensor, ...] | None = None,
        **kwargs,
    ):
        # The parent's parameters spelled out: generate inspects this signature to decide which
        # inputs to build (position ids from a left-padded attention mask among them).
        return super().forward(
            input_ids=input_ids,
            attention_mask=attention_mask,
            position_ids=position_ids,
            cache=cache,
            inputs_embeds=inputs_embeds,
            labels=labels,
            use_cache=use_cache,
            logits_to_keep=logits_to_keep,
            adapter_prompts=adapter_prompts,
            **kwargs,
        )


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


def add_adapter(model: AdapterLlamaForCausalLM, cfg: LLMConfig) -> AdapterLlamaForCausalLM:
    """Give the Llama its adapter parts in place: the gated prompt attention in the last
    ``adapter_layers`` layers, the prompts, the tuned biases."""
    layers = model.model.layers
    first = len(layers) - cfg.adapter_layers
    for index, layer in enumerate(layers[first:]):
        plain = layer.self_attn
        with torch.device("meta"):  # its own projections are the plain layer's: nothing to initialise
            adapted = AdapterAttention(plain.config, plain.layer_idx, index, cfg.gate_init)
        for name in ("q_proj", "k_proj", "v_proj", "o_proj"):
            setattr(adapted, name, getattr(plain, name))
        device = plain.q_proj.weight.device
        adapted.gate = nn.Parameter(torch.full_like(adapted.gate, cfg.gate_init, device=device))
        layer.self_attn = adapted
    for layer in layers:
        for name in BIAS_TUNED:
            linear = layer.get_submodule(name)
            if linear.bias is None:
                linear.bias = nn.Parameter(
                    torch.zeros(linear.out_features, device=linear.weight.device, dtype=linear.weight.dtype)
                )
    model.adapter_query = nn.Embedding(
        cfg.adapter_len * cfg.adapter_layers, cfg.hidden_size, device=model.model.embed_tokens.weight.device
    )
    nn.init.normal_(model.adapter_query.weight, std=0.02)
    return model


def adapter_prompts(model: LlamaForCausalLM, visual_queries: torch.Tensor, cfg: LLMConfig) -> tuple[torch.Tensor, ...]:
    """Each adapter layer's prompt plus the visual queries (B, adapter_len, hidden): one
    (B, adapter_len, hidden) per adapter layer, passed to the LLM's forward / generate as
    ``adapter_prompts``."""
    prompts = model.adapter_query.weight.view(cfg.adapter_layers, cfg.adapter_len, cfg.hidden_size)
    return tuple(prompt[None] + visual_queries for prompt in prompts)


def build_llm(cfg: LLMConfig) -> AdapterLlamaForCausalLM:
    return add_adapter(AdapterLlamaForCausalLM(llama_config(cfg)), cfg)
