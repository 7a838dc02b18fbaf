"""GPU memory as the code holds it (issue 18): frozen weights in bf16, trained ones in fp32, and an
activation estimate that follows our forward, checked against what autograd really keeps
(saved-tensor hooks, at reduced width, bf16 autocast on the CPU)."""

from __future__ import annotations

import sys

import pytest
import torch

from tracklmm.model.checkpoint import assemble
from tracklmm.model.config import load_preset
from tracklmm.model.memory import Batch, activation_bytes, training_memory
from tracklmm.training.loop import keep_trainable_fp32

SMALL = {
    "llm.hidden_size": 128,
    "llm.intermediate_size": 344,
    "llm.num_hidden_layers": 3,
    "llm.num_attention_heads": 4,
    "llm.num_key_value_heads": 4,
    "llm.adapter_layers": 2,
    "llm.vocab_size": 512,
}


def _model(phase: str, variant: str, **sizes):
    cfg = load_preset("tiny").with_changes(variant=variant, **{**SMALL, **sizes})
    model, _ = assemble(cfg, [], dtype=torch.bfloat16, new=(".*",))  # as a GPU worker builds it
    model.set_phase(phase)
    keep_trainable_fp32(model)
    return model.train()


def _batch(model, b: int, seq: int, answers: int) -> dict:
    cfg = model.cfg
    frames = cfg.video_frames if cfg.variant == "video" else 1
    tokens = (cfg.clip.image_size // 16) ** 2 + 1
    ids = torch.randint(3, 500, (b, seq))
    labels = torch.full_like(ids, -100)
    labels[:, -(answers + 1) :] = ids[:, -(answers + 1) :]  # answers + 1 labelled: the shift predicts `answers` of them
    batch = {
        "clip_tokens": torch.randn(b, cfg.views * frames, tokens, cfg.clip.token_dim),
        "input_ids": ids,
        "attention_mask": torch.ones_like(ids),
        "labels": labels,
    }
    if cfg.variant == "tracks":
        batch.update(
            objects=torch.randn(b, cfg.max_objects, cfg.window, 5),
            ego=torch.randn(b, cfg.window, 5),
            object_mask=torch.ones(b, cfg.max_objects, cfg.window, dtype=torch.bool),
            ego_mask=torch.ones(b, cfg.window, dtype=torch.bool),
        )
    return batch


def _saved_bytes(model, batch) -> tuple[int, torch.Tensor]:
    """Bytes of every distinct storage autograd saves for backward, parameters aside."""
    params = {p.untyped_storage().data_ptr() for p in model.parameters()}
    seen: dict[int, int] = {}

    def pack(tensor):
        storage = tensor.untyped_storage()
        if storage.data_ptr() not in params:
            seen.setdefault(storage.data_ptr(), storage.nbytes())
        return tensor

    with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t), torch.autocast("cpu", dtype=torch.bfloat16):
        loss = model(batch)["loss"]
    return sum(seen.values()), loss


@pytest.mark.parametrize(
    "phase, variant, tolerance",
    [
        ("finetuning", "tracks", 0.05),
        ("finetuning", "image", 0.05),
        ("finetuning", "video", 0.05),
        ("pretraining", "tracks", 0.05),
        ("all", "tracks", 0.12),
        ("base", "image", 0.12),
    ],
)
def test_the_activation_estimate_is_what_autograd_keeps(phase, variant, tolerance):
    torch.manual_seed(0)
    for b, seq, answers, sizes in ((2, 48, 3, {}), (3, 96, 5, {"llm.hidden_size": 256, "llm.intermediate_size": 688})):
        model = _model(phase, variant, **sizes)
        measured, _ = _saved_bytes(model, _batch(model, b, seq, answers))
        estimated = sum(activation_bytes(model, phase, Batch(b, seq, answers), device="cpu").values())
        assert abs(estimated / measured - 1) < tolerance, (phase, variant, b, seq, measured, estimated)


def test_frozen_bf16_trainable_fp32_and_a_step_moves_only_the_trained():
    model = _model("finetuning", "tracks")
    trained = set(model.phase_parameter_names("finetuning"))
    assert {p.dtype for n, p in model.named_parameters() if n in trained} == {torch.float32}
    assert {p.dtype for n, p in model.named_parameters() if n not in trained} == {torch.bfloat16}
    before = {n: p.detach().clone() for n, p in model.named_parameters()}
    optimizer = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-2)
    _, loss = _saved_bytes(model, _batch(model, 2, 32, 3))
    loss.backward()
    optimizer.step()
    moved = {n for n, p in model.named_parameters() if not torch.equal(p, before[n])}
    assert torch.isfinite(loss) and moved and moved <= trained

    memory = training_memory(model, "finetuning", Batch(2, 32, 3), device="cpu")
    counted = sum(p.numel() * p.element_size() for n, p in model.named_parameters() if not n.startswith("visual."))
    assert memory["weights"] == counted  # the estimate's weights are the bytes the model holds
    assert memory["grads_and_adamw"] == 12 * sum(p.numel() for n, p in model.named_parameters() if n in trained)


def test_the_gpu_check_runs_its_whole_path_small_on_the_cpu(monkeypatch, capsys):
    """bench/gpu_check.py (run on a GPU at the paper preset) keeps working: same code, tiny, CPU.
    Run as its own __main__ in this process (the interpreter start and torch import saved)."""
    import json
    import runpy

    from conftest import REPO

    script = str(REPO / "bench" / "gpu_check.py")
    argv = [script, "--device", "cpu", "--preset", "tiny", "--images", "4", "--repeats", "1"]
    monkeypatch.setattr("sys.argv", argv)
    monkeypatch.setattr("sys.path", list(sys.path))  # the script puts src/ first
    runpy.run_path(script, run_name="__main__")
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert {f"{v}_batch{b}_s_per_prompt" for v in ("image", "video", "tracks") for b in (1, 8)} <= set(
        result["generation"]
    )
    assert result["finetuning_step"]["step_s"] > 0 and result["clip_cache_fill"]["images"] == 4


def _anon_rss() -> int:
    with open("/proc/self/status") as status:
        return next(int(line.split()[1]) * 1024 for line in status if line.startswith("RssAnon:"))


def test_a_worker_reads_the_clip_cache_lazily_so_its_ram_is_bounded(tmp_path):
    """The cache is 5 x the bound; iterating every batch keeps the process within it: the tokens of
    three batches (the one in use, the one being built, one the allocator has not handed back yet:
    3 x batch x images x tokens x width x 4 B), whatever the size of the data set."""
    import dataclasses

    from safetensors.torch import save_file
    from torch.utils.data import DataLoader

    from tracklmm.inputs.collate import Collator
    from tracklmm.inputs.examples import Example
    from tracklmm.model.clip_encoder import FeatureCache
    from tracklmm.model.tokenizer import train_bpe

    clip = dataclasses.replace(load_preset("tiny").clip, image_size=64)
    tokens, width, images, batch_size = 256, 1024, 6, 4
    cache = FeatureCache(tmp_path / "cache", clip)
    paths = []
    for n in range(432):  # 432 images x 1 MiB
        path = tmp_path / f"{n}.jpg"
        path.write_bytes(n.to_bytes(4, "little"))  # the key hashes the bytes: any distinct bytes will do
        save_file({"tokens": torch.randn(tokens, width)}, str(cache.file(path)))
        paths.append(path)
    features = cache.features({p.name: p for p in paths})
    examples = [
        Example(
            f"q{n}",
            "s",
            "<image>\nWhat is ahead?",
            "A car.",
            tuple(p.name for p in paths[n * images : (n + 1) * images]),
        )
        for n in range(len(paths) // images)
    ]
    tokenizer = train_bpe(["What is ahead? A car."] * 20, 300, tmp_path / "tok")
    collate = Collator(tokenizer, features, None, max_length=64, mix_p=0.0, seed=0, with_tracks=False)
    bound = 3 * batch_size * images * tokens * width * 4
    cache_bytes = sum(f.stat().st_size for f in (tmp_path / "cache").iterdir())
    assert cache_bytes > 5 * bound
    start, peak = _anon_rss(), 0
    for batch in DataLoader(examples, batch_size=batch_size, collate_fn=collate):
        assert batch["clip_tokens"].shape == (batch_size, images, tokens, width)
        peak = max(peak, _anon_rss() - start)
    print(f"peak {peak / 2**20:.1f} MiB, bound {bound / 2**20:.1f} MiB, cache {cache_bytes / 2**20:.0f} MiB")
    assert peak < bound + 16 * 2**20, (peak, bound)  # 16 MiB: Python's and the allocator's own
