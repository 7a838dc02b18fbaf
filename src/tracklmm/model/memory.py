"""Training memory per GPU, from the model the code builds and the tensors its backward keeps.

Weights as the train loop holds them on a GPU: frozen ones in bf16 (2 B), trainable ones in fp32
(4 B) with their fp32 gradient and AdamW's two fp32 moments (12 B more). Activations: what
autograd saves for the backward of one batch under bf16 autocast, worked out op by op from our
forward (``tests/test_memory.py`` checks the sum against saved-tensor hooks at reduced width):

- a Llama layer saves, once gradients flow through it: each RMSNorm its fp32 input and the
  rsqrt (and its bf16 output if a weight that reads it trains); attention its rotated q, k, v,
  the output and the logsumexp (a fused SDPA kernel, no s x s matrix); the adapter its own
  rotated q, the fp32 prompt softmax and the gated scores; the MLP the gate output, SiLU output
  and up output; inputs of the projections only where their weights train;
- gradients flow through every layer when an LLM tensor trains (norms, biases), else only from
  the first layer with an adapter prompt (the visual queries enter there);
- the query former, when gradients pass it (tracks fused in, or its own tensors train): per
  timm block both LayerNorm inputs (fp32 under CUDA autocast, bf16 under CPU autocast), the
  packed q/k/v, the attention output, the logsumexp and the fc1 output;
- the answer positions' logits and log-softmax, the trajectory encoders (small), and the bf16
  copies autocast makes of trainable fp32 matrices.
"""

from __future__ import annotations

from dataclasses import dataclass

from tracklmm.model.clip_encoder import tokens_per_image
from tracklmm.model.config import ModelConfig

GB = 1e9


@dataclass(frozen=True)
class Batch:
    size: int  # examples per GPU
    seq: int  # prompt + answer tokens
    answer_tokens: int  # per example: the positions the LM head runs on


def _llm_bytes(cfg: ModelConfig, trainable: set[str], prompt_grad: bool, b: int, s: int) -> float:
    """The Llama layers, op by op: what each saves depends on which of its inputs need a gradient."""
    llm = cfg.llm
    h, f, a, p = llm.hidden_size, llm.intermediate_size, llm.num_attention_heads, llm.adapter_len
    bsh, bsf, basp = b * s * h, b * s * f, b * a * s * p
    first_adapter = llm.num_hidden_layers - llm.adapter_layers

    def trains(layer: int, pattern: str) -> bool:
        return any(n.startswith(f"llm.model.layers.{layer}.") and pattern in n for n in trainable)

    # A trained (fp32) embedding keeps the residual stream in fp32: every projection that trains
    # then saves its own bf16 cast of its input; from a frozen bf16 embedding they share one.
    embed = "llm.model.embed_tokens.weight" in trainable
    stream = 4 if embed else 2

    def rms_norm(x_grad: bool, weight_grad: bool) -> tuple[float, bool]:
        saved = (4 * bsh + 4 * b * s if x_grad else 0) + (stream * bsh if weight_grad else 0)
        return saved, x_grad or weight_grad

    def inputs(count: int, normed: bool, width: int) -> float:  # saved inputs of ``count`` trained projections
        return count * 2 * width if embed else (0 if normed else 2 * width)

    total, x_grad, rotary = 0.0, embed, False
    for layer in range(llm.num_hidden_layers):
        weights, biases = trains(layer, "_proj.weight"), trains(layer, "_proj.bias")
        saved, normed = rms_norm(x_grad, trains(layer, "input_layernorm"))
        q_grad, kv_grad = normed or weights or biases, normed or weights
        if q_grad or kv_grad:
            saved += 8 * bsh + 4 * b * a * s  # SDPA: q, k, v, output, logsumexp
            rotary = True
        if weights:
            saved += inputs(3, trains(layer, "input_layernorm"), bsh) + 2 * bsh  # q/k/v inputs, the o_proj input
        mid = x_grad or q_grad or kv_grad
        if layer >= first_adapter:
            prompt_kv_grad = prompt_grad or weights
            scores_grad = q_grad or prompt_kv_grad
            saved += (2 * bsh if prompt_kv_grad else 0) + (4 * basp if scores_grad else 0)  # q copy, fp32 softmax
            saved += 2 * basp if prompt_kv_grad or trains(layer, "self_attn.gate") else 0  # the gated scores
            saved += 2 * bsh if weights else 0  # the adapter output, into o_proj
            mid = mid or scores_grad
        norm_saved, normed = rms_norm(mid, trains(layer, "post_attention_layernorm"))
        saved += norm_saved
        mlp_grad = normed or weights or biases
        saved += 6 * bsf if mlp_grad else 0  # gate, SiLU and up outputs
        if weights:
            saved += inputs(2, trains(layer, "post_attention_layernorm"), bsh) + 2 * bsf  # gate/up inputs, down input
        total += saved
        x_grad = mid or mlp_grad
    head_dim = h // a
    return total + (4 * s * head_dim if rotary else 0)  # cos and sin, shared by every layer


def activation_bytes(model, phase: str, batch: Batch, *, device: str = "cuda") -> dict[str, float]:
    """Bytes autograd keeps for one training batch of ``model`` (a TrackLMM, meta device is fine)."""
    cfg: ModelConfig = model.cfg
    trainable = set(model.phase_parameter_names(phase)) - {
        n for n, _ in model.named_parameters() if n.startswith("visual.")
    }
    llm, qf = cfg.llm, cfg.query_former
    b, s, h = batch.size, batch.seq, llm.hidden_size
    tracks = cfg.variant == "tracks"
    qf_weights = any(n.startswith("query_former.blocks") for n in trainable)
    prompt_grad = tracks or qf_weights or "llm.adapter_query.weight" in trainable
    out = {"llm_layers": _llm_bytes(cfg, trainable, prompt_grad, b, s)}
    n_answers = b * batch.answer_tokens
    final_norm = "llm.model.norm.weight" in trainable
    out["lm_head"] = (
        4 * b * s * h
        + 4 * b * s
        + (2 * b * s * h if final_norm else 0)  # the final RMSNorm
        + 4 * n_answers * llm.vocab_size
        + 8 * n_answers
    )  # fp32 log-softmax of the answer logits
    if tracks or qf_weights:
        frames = cfg.video_frames if cfg.variant == "video" else 1
        clip_tokens = tokens_per_image(cfg.clip)
        t = qf.n_query + cfg.views * frames * clip_tokens + (2 if tracks and qf.fusion == "tokens" else 0)
        btd = b * t * qf.dim
        ln = 4 if device == "cuda" else 2  # a LayerNorm's saved input: fp32 under CUDA autocast, bf16 under CPU's
        block = (2 * ln + 16) * btd + 4 * b * qf.heads * t + 4 * b * t  # norms, packed q/k/v, output, lse, fc1 out
        if qf_weights:
            block += 14 * btd  # the inputs of qkv, proj, fc1, fc2
        out["query_former"] = qf.depth * block + ln * b * qf.n_query * h + (4 * b * t * qf.dim if qf_weights else 0)
    else:
        out["query_former"] = 0.0
    if tracks:
        traj = cfg.trajectory
        tokens = cfg.max_objects + 1 + 2  # objects + class token, the ego encoder's 1 + 1
        out["trajectory_encoders"] = traj.depth * b * tokens * traj.dim * (24 + 2 * 4 * traj.mlp_ratio)
    # autocast's bf16 copies of the trainable fp32 matrices (one per forward, kept for backward)
    params = dict(model.named_parameters())
    out["autocast_copies"] = 2 * sum(params[n].numel() for n in trainable if params[n].dim() >= 2)
    return out


def training_memory(model, phase: str, batch: Batch, *, device: str = "cuda") -> dict[str, float]:
    """Per GPU in bytes: weights (frozen bf16, trainable fp32), gradients + AdamW, activations."""
    trainable = set(model.phase_parameter_names(phase))
    counts = {"frozen": 0, "trainable": 0}
    for name, param in model.named_parameters():
        if not name.startswith("visual."):  # CLIP runs on cached features: not in the training model
            counts["trainable" if name in trainable else "frozen"] += param.numel()
    activations = activation_bytes(model, phase, batch, device=device)
    memory = {
        "trainable_params": counts["trainable"],
        "weights": 2 * counts["frozen"] + 4 * counts["trainable"],
        "grads_and_adamw": 12 * counts["trainable"],
        "activations": sum(activations.values()),
        "activation_parts": activations,
    }
    memory["total"] = memory["weights"] + memory["grads_and_adamw"] + memory["activations"]
    return memory
