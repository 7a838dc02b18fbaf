"""The model at the tiny preset (CPU), the paper preset on the meta device, checkpoints, converters."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from tracklmm.errors import InputError
from tracklmm.model.adapter import adapter_prompts, llama_config
from tracklmm.model.checkpoint import load_model, model_tensors, save_checkpoint
from tracklmm.model.config import load_preset
from tracklmm.model.lmm import TrackLMM, parameter_counts
from tracklmm.model.sources import permute_rotary

TINY = load_preset("tiny")


def make(variant="tracks", seed=0, **changes) -> TrackLMM:
    torch.manual_seed(seed)
    return TrackLMM(TINY.with_changes(variant=variant, **changes)).eval()


def batch_for(model: TrackLMM, b=2, length=12, seed=1) -> dict:
    cfg = model.cfg
    g = torch.Generator().manual_seed(seed)
    views = cfg.views * (cfg.video_frames if cfg.variant == "video" else 1)
    ids = torch.randint(4, cfg.llm.vocab_size, (b, length), generator=g)
    mask = torch.ones(b, cfg.max_objects, cfg.window, dtype=torch.bool)
    mask[:, 4:] = False  # two padded object slots
    return {
        "images": torch.randn(b, views, 3, cfg.clip.image_size, cfg.clip.image_size, generator=g),
        "objects": torch.randn(b, cfg.max_objects, cfg.window, 5, generator=g) * 10 * mask[..., None],
        "object_mask": mask,
        "ego": torch.randn(b, cfg.window, 5, generator=g),
        "ego_mask": torch.ones(b, cfg.window, dtype=torch.bool),
        "input_ids": ids,
        "attention_mask": torch.ones_like(ids),
        "labels": ids.clone(),
    }


@pytest.mark.parametrize("variant", ["image", "video", "tracks"])
def test_forward_backward_generate(variant):
    model = make(variant)
    model.set_phase("all")
    model.train()
    out = model(batch_for(model))
    out["loss"].backward()
    grads = [p.grad for n, p in model.named_parameters() if p.requires_grad]
    assert torch.isfinite(out["loss"]) and all(g is not None for g in grads)
    assert all(p.grad is None for n, p in model.named_parameters() if n.startswith("visual."))
    model.eval()
    new = model.generate(batch_for(model), max_new_tokens=5, eos_token_id=None, pad_token_id=0)
    assert new.shape == (2, 5)


def test_answer_only_head_gives_the_causal_lm_loss():
    """forward() runs the LM head only where labels are set: the loss must equal transformers' own
    LlamaForCausalLM loss over the full logits."""
    model = make("tracks")
    with torch.no_grad():
        model.llm.model.layers[-1].self_attn.gate.fill_(0.5)  # the adapter path must be on in both
    batch = batch_for(model, length=16)
    batch["labels"][:, :9] = -100  # a prompt without loss
    batch["labels"][1, 14:] = -100  # and right padding in one row
    with torch.no_grad():
        reference = model.llm(
            input_ids=batch["input_ids"],
            attention_mask=batch["attention_mask"],
            labels=batch["labels"],
            adapter_prompts=adapter_prompts(model.llm, model.visual_queries(batch), model.cfg.llm),
        ).loss
        out = model(batch)
    assert torch.allclose(out["loss"], reference, atol=1e-5)
    assert out["logits"].shape == (7 + 5, model.cfg.llm.vocab_size)  # labels 9..15 and 9..13 are predicted


def test_zero_initialised_tracks_start_as_a_no_op():
    """With zero track projections (tiny preset) a fresh tracks model ignores its tracks until trained."""
    assert TINY.query_former.zero_init_tracks
    model = make("tracks")
    batch = batch_for(model)
    with torch.no_grad():
        reference = model.visual_queries(batch)
        batch["objects"] = batch["objects"] + 5.0
        batch["ego"] = batch["ego"] * 3
        assert torch.equal(model.visual_queries(batch), reference)
    model.set_phase("pretraining")
    model.train()
    model(batch_for(model))["loss"].backward()
    assert model.query_former.traj_proj.weight.grad.abs().sum() > 0  # the projections still learn


@pytest.mark.parametrize("norm, rms", [("l2", TINY.trajectory.out_dim**-0.5), ("rms", 1.0)])
def test_track_embedding_scale_matches_the_clip_tokens_only_with_rms(norm, rms):
    """The query former adds the track embedding to LayerNormed CLIP tokens (RMS 1 per component):
    "l2" hands it a unit vector (the released code), "rms" one of RMS 1."""
    from tracklmm.model.trajectory_encoder import TrajectoryEncoder

    encoder = TrajectoryEncoder(dataclasses.replace(TINY.trajectory, output_norm=norm), 5, 3).eval()
    with torch.no_grad():
        out = encoder(torch.randn(4, 3, 5, 5), torch.ones(4, 3, 5, dtype=torch.bool))
    assert torch.allclose(out.pow(2).mean(-1).sqrt(), torch.full((4,), rms), rtol=1e-5)


@pytest.mark.parametrize("readout, sees_first_slot", [("cls", False), ("cls_first", True)])
def test_without_blocks_only_cls_first_reads_the_named_object(readout, sees_first_slot):
    """With no blocks the class token never meets a track: the "cls" head (the released code) then
    gives one vector whatever the tracks, and "cls_first" still reads the first slot (the object
    the question names), and only that slot."""
    from tracklmm.model.trajectory_encoder import TrajectoryEncoder

    torch.manual_seed(0)
    encoder = TrajectoryEncoder(dataclasses.replace(TINY.trajectory, depth=0, readout=readout), 5, 3).eval()
    tracks, mask = torch.randn(2, 3, 5, 5), torch.ones(2, 3, 5, dtype=torch.bool)
    first_changed, others_changed = tracks.clone(), tracks.clone()
    first_changed[:, 0] += 1.0
    others_changed[:, 1:] += 1.0
    with torch.no_grad():
        out, out_first, out_others = (encoder(t, mask) for t in (tracks, first_changed, others_changed))
    assert ((out - out_first).abs().max() > 1e-3) == sees_first_slot
    assert (out - out_others).abs().max() < 1e-6


def test_track_embedding_sees_speed_only_with_the_embed_bias():
    """Linear without bias -> LayerNorm (the released code) cannot tell a straight track at v from
    one at 2 v; with the bias (our default) it can."""
    from tracklmm.model.trajectory_encoder import TrajectoryEncoder

    track = torch.zeros(1, 1, 5, 5)
    for k in range(5):
        track[0, 0, k] = torch.tensor([-(4 - k) * 0.1, 0.0, 0.0, 0.5, 0.0])  # straight ahead at constant speed
    mask = torch.ones(1, 1, 5, dtype=torch.bool)
    gaps = {}
    for bias in (False, True):
        torch.manual_seed(0)
        cfg = dataclasses.replace(TINY.trajectory, embed_bias=bias)
        encoder = TrajectoryEncoder(cfg, 5, 1).eval()
        with torch.no_grad():
            gaps[bias] = (encoder(track, mask) - encoder(2 * track, mask)).abs().max().item()
    assert gaps[False] < 1e-4 and gaps[True] > 1e-3


def test_padded_objects_do_not_change_the_output():
    model = make("tracks", **{"query_former.zero_init_tracks": False})
    batch = batch_for(model)
    with torch.no_grad():
        reference = model.visual_queries(batch)
        batch["objects"][:, 4:] = torch.randn_like(batch["objects"][:, 4:]) * 100  # garbage in the padded slots
        assert torch.allclose(model.visual_queries(batch), reference, atol=1e-6)
        batch["objects"][:, 0] += 5.0  # a real object moved: the output must change
        assert not torch.allclose(model.visual_queries(batch), reference, atol=1e-4)


def test_ego_and_object_encoders_are_distinct():
    model = make("tracks")
    ego, obj = set(map(id, model.ego_encoder.parameters())), set(map(id, model.object_encoder.parameters()))
    assert ego and obj and not ego & obj
    shared = make("tracks", share_encoders=True)
    assert shared.ego_encoder is None and parameter_counts(shared)["ego_encoder"] == 0
    with torch.no_grad():
        assert shared.visual_queries(batch_for(shared)).shape == (2, TINY.query_former.n_query, TINY.llm.hidden_size)


def test_fusion_tokens_mode_runs_and_differs():
    add = make("tracks", **{"query_former.zero_init_tracks": False})
    tokens = make("tracks", **{"query_former.fusion": "tokens", "query_former.zero_init_tracks": False})
    batch = batch_for(add)
    with torch.no_grad():
        assert not torch.allclose(add.visual_queries(batch), tokens.visual_queries(batch))


def test_zero_gates_and_biases_reproduce_plain_llama():
    from transformers import LlamaForCausalLM

    model = make("tracks", **{"llm.gate_init": 0.0})
    plain = LlamaForCausalLM(llama_config(TINY.llm)).eval()
    plain.load_state_dict({k: v for k, v in model.llm.state_dict().items() if k in plain.state_dict()})
    ids = batch_for(model)["input_ids"]
    prompts = adapter_prompts(model.llm, torch.randn(2, TINY.llm.adapter_len, TINY.llm.hidden_size), TINY.llm)
    with torch.no_grad():
        assert torch.equal(model.llm(ids, adapter_prompts=prompts).logits, plain(ids).logits)
        model.llm.model.layers[-1].self_attn.gate.fill_(0.3)
        assert not torch.allclose(model.llm(ids, adapter_prompts=prompts).logits, plain(ids).logits)
        assert torch.equal(model.llm(ids).logits, plain(ids).logits)  # no prompts passed: the plain Llama


def test_trainable_sets_per_phase():
    model = make("tracks")
    pre = model.set_phase("pretraining")
    assert pre and all(
        n.startswith(("object_encoder.", "ego_encoder.", "query_former.traj_proj", "query_former.ego_proj"))
        for n in pre
    )
    fine = set(model.set_phase("finetuning"))
    assert set(pre) < fine and "llm.model.norm.weight" in fine and "llm.model.layers.0.self_attn.q_proj.bias" in fine
    assert not any(
        n.endswith("self_attn.gate") or "adapter_query" in n or n.startswith("query_former.blocks.") for n in fine
    )
    base = set(model.set_phase("base"))
    assert "llm.adapter_query.weight" in base and "llm.model.layers.3.self_attn.gate" in base
    assert not any(n.startswith(("object_encoder", "visual.")) for n in base)
    everything = model.set_phase("all")
    assert not any(n.startswith("visual.") for n in everything)
    assert not any(p.requires_grad for n, p in model.named_parameters() if n.startswith("visual."))


def test_paper_preset_counts_and_flops():
    from tracklmm.model.flops import build_on_meta, prompt_flops

    paper = load_preset("paper")
    model = build_on_meta(paper)
    counts = parameter_counts(model)
    assert 6.6e9 < counts["llm"] < 6.8e9
    assert 18e6 < counts["object_encoder"] < 21e6 and 18e6 < counts["ego_encoder"] < 21e6
    assert 3.0e8 < counts["clip"] < 3.1e8  # ViT-L/14's vision tower
    sizes = {name: p.numel() for name, p in model.named_parameters()}
    trainable = {
        phase: sum(sizes[name] for name in model.phase_parameter_names(phase))
        for phase in ("pretraining", "finetuning", "base")
    }
    assert trainable["pretraining"] < trainable["finetuning"] < 1e8
    flops = {
        v: prompt_flops(paper.with_changes(variant=v), prompt_tokens=128)["total"] for v in ("image", "video", "tracks")
    }
    assert 1.0 < flops["tracks"] / flops["image"] < 1.01
    assert flops["video"] / flops["image"] > 2.0


def test_checkpoint_round_trip(tmp_path):
    model = make("tracks")
    names = [n for n, _ in model.named_parameters() if not n.startswith("visual.")]  # CLIP: random by declaration
    with torch.no_grad():
        for name, param in model.named_parameters():
            if name in names:
                param.add_(torch.randn_like(param) * 0.01)
    save_checkpoint(tmp_path / "ckpt", model.cfg, model_tensors(model, names), phase="finetuning")
    other = load_model(tmp_path / "ckpt", with_clip=True)
    batch = batch_for(model)
    with torch.no_grad():
        assert torch.equal(other(batch)["logits"], model(batch)["logits"])


def test_bad_checkpoints_are_refused(tmp_path):
    import json

    from safetensors.torch import load_file, save_file

    model = make("tracks")
    good = save_checkpoint(
        tmp_path / "good",
        model.cfg,
        model_tensors(model, [n for n, _ in model.named_parameters() if not n.startswith("visual.")]),
        phase="all",
    )
    tensors = load_file(str(good / "model.safetensors"))
    name = sorted(tensors)[0]

    def variant(dirname, edit, declared=None):
        target = tmp_path / dirname
        target.mkdir()
        meta = json.loads((good / "config.json").read_text())
        if declared is not None:
            meta["tensors"] = declared
        (target / "config.json").write_text(json.dumps(meta))
        changed = dict(tensors)
        edit(changed)
        save_file(changed, str(target / "model.safetensors"))
        return target

    missing = variant("missing", lambda t: t.pop(name))
    with pytest.raises(InputError, match=f"declared but absent: {name}"):
        load_model(missing)
    undeclared = variant("undeclared", lambda t: t.pop(name), declared=sorted(set(tensors) - {name}))
    with pytest.raises(InputError, match=f"would stay random: {name}"):
        load_model(undeclared)
    shaped = variant("shape", lambda t: t.__setitem__(name, torch.zeros(3, 3)))
    with pytest.raises(InputError, match="wrong shape"):
        load_model(shaped)
    extra = variant("extra", lambda t: t.__setitem__("llm.not_a_param", torch.zeros(1)))
    with pytest.raises(InputError, match="unexpected: llm.not_a_param"):
        load_model(extra)
    loop = variant("loop", lambda t: None)
    meta = json.loads((loop / "config.json").read_text())
    (loop / "config.json").write_text(json.dumps({**meta, "parents": ["."]}))  # its own parent
    with pytest.raises(InputError, match="parents loop back"):
        load_model(loop)
    (loop / "config.json").write_text(json.dumps({"phase": "all"}))
    with pytest.raises(InputError, match="needs a 'model' object"):
        load_model(loop)
    pickled = tmp_path / "pickled"
    pickled.mkdir()
    (pickled / "config.json").write_text((good / "config.json").read_text())
    torch.save({"x": torch.zeros(2)}, pickled / "model.safetensors")  # a torch pickle under the safetensors name
    with pytest.raises(InputError, match="pickles are refused"):
        load_model(pickled)


@pytest.mark.parametrize("layout", ["ours", "identity", "reversed pairs", "random"])
def test_rotary_permutation_is_hfs_layout(layout):
    """Rotating Meta's interleaved pairs (2i, 2i+1) equals HF's rotate_half on the permuted rows,
    and no other row order does (the check is not one any permutation passes)."""
    from transformers.models.llama.modeling_llama import apply_rotary_pos_emb

    heads, head_dim, positions = 2, 8, 5
    order = {
        "identity": torch.arange(heads * head_dim),
        "reversed pairs": torch.arange(heads * head_dim).view(-1, 2).flip(-1).flatten(),
        "random": torch.randperm(heads * head_dim, generator=torch.Generator().manual_seed(0)),
    }

    def permute(vector, n_heads):
        return permute_rotary(vector, n_heads) if layout == "ours" else vector[order[layout]]

    x = torch.randn(positions, heads * head_dim)
    inv_freq = 1.0 / (10000 ** (torch.arange(0, head_dim, 2).float() / head_dim))
    angles = torch.arange(positions).float()[:, None] * inv_freq[None]  # (positions, head_dim / 2)
    meta = torch.view_as_real(
        torch.view_as_complex(x.view(positions, heads, head_dim // 2, 2).contiguous())
        * torch.polar(torch.ones_like(angles), angles)[:, None]
    ).reshape(positions, -1)
    cos = torch.cat([angles.cos(), angles.cos()], -1)[None]
    sin = torch.cat([angles.sin(), angles.sin()], -1)[None]
    hf_x = permute(x.T, heads).T.reshape(1, positions, heads, head_dim).transpose(1, 2)
    hf, _ = apply_rotary_pos_emb(hf_x, hf_x, cos, sin)
    same = torch.allclose(hf.transpose(1, 2).reshape(positions, -1), permute(meta.T, heads).T, atol=1e-5)
    assert same is (layout == "ours")


def test_one_record_is_encoded_as_the_released_training_code_encodes_it(tmp_path):
    """LLaMA-Adapter V2's dataset (which DriveLM fine-tunes with): the template byte for byte with
    the human turn as given ("<image>\n" kept), ``encode(prompt + answer)`` with BOS and EOS, the
    labels masked over ``len(encode(prompt))`` (BOS included)."""
    from tracklmm.model.prompt import IGNORE, encode_for_training
    from tracklmm.model.tokenizer import train_bpe

    record = {
        "id": "s_f_0",
        "conversations": [
            {"from": "human", "value": "<image>\nWhat is the moving status of object <c1,CAM_FRONT,1088.3,497.5>?"},
            {"from": "gpt", "value": "Going ahead."},
        ],
    }
    question, answer = (turn["value"] for turn in record["conversations"])
    released = (
        "Below is an instruction that describes a task. Write a response that appropriately completes the request."
        "\n\n### Instruction:\n" + question + "\n\n### Response:"
    )
    assert released.startswith("Below is") and "<image>\nWhat is" in released
    tokenizer = train_bpe([released + answer] * 30, vocab_size=320, directory=tmp_path / "tok")
    ids, labels = encode_for_training(tokenizer, question, answer, max_length=512)
    expected = [tokenizer.bos_token_id, *tokenizer.encode(released + answer, add_special_tokens=False)]
    expected.append(tokenizer.eos_token_id)
    prompt_length = 1 + len(tokenizer.encode(released, add_special_tokens=False))
    assert ids == expected
    assert labels == [IGNORE] * prompt_length + expected[prompt_length:]
    assert tokenizer.decode(ids[prompt_length:-1]) == "Going ahead."  # no separator before the answer


def test_tokenizer_training_and_answer_only_labels(tmp_path):
    from tracklmm.model.prompt import IGNORE, encode_for_training, encode_prompts, format_prompt
    from tracklmm.model.tokenizer import load_tokenizer, train_bpe

    corpus = [format_prompt("What is the moving status of object <c1,CAM_FRONT,800.0,450.0>?") + "Going ahead."] * 50
    tokenizer = train_bpe(corpus, vocab_size=300, directory=tmp_path / "tok")
    assert (tokenizer.pad_token_id, tokenizer.bos_token_id, tokenizer.eos_token_id) == (0, 1, 2)
    ids, labels = encode_for_training(tokenizer, "<image>\nWhat is the moving status?", "Going ahead.", max_length=64)
    answer = [i for i, label in zip(ids, labels) if label != IGNORE]
    assert tokenizer.decode(answer[:-1]).strip() == "Going ahead." and answer[-1] == tokenizer.eos_token_id
    assert ids[0] == tokenizer.bos_token_id and len(ids) == len(labels)
    short_ids, short_labels = encode_for_training(tokenizer, "word " * 200, "Going ahead.", max_length=32)
    assert (
        len(short_ids) <= 32 and [label for label in short_labels if label != IGNORE] == answer
    )  # the prompt is cut, not the answer
    batch, mask = encode_prompts(tokenizer, ["Short?", "A much longer question than the first one?"], max_length=512)
    assert mask[0, 0] == 0 and mask[0, -1] == 1 and batch[0, -1] != tokenizer.pad_token_id  # left padding

    tokenizer.save_pretrained(tmp_path / "hf")  # a Hugging Face tokenizer directory, as Llama-2 ships
    again = load_tokenizer(tmp_path / "hf")
    assert again.encode("Going ahead.", add_special_tokens=False) == tokenizer.encode(
        "Going ahead.", add_special_tokens=False
    )


def test_feature_cache_hits_and_keys(tmp_path):
    from PIL import Image

    from tracklmm.model.clip_encoder import FeatureCache, cache_key

    model = make("image")
    paths = []
    for n, colour in enumerate(((200, 30, 30), (30, 30, 200))):
        path = tmp_path / f"{n}.jpg"
        Image.new("RGB", (160, 90), colour).save(path)
        paths.append(path)
    cache = FeatureCache(tmp_path / "cache", model.cfg.clip, model.visual)
    first = cache.tokens(paths)
    second = cache.tokens(paths)
    assert cache.misses == 2 and cache.hits == 2 and torch.equal(first, second)
    assert first.shape == (2, (64 // 16) ** 2 + 1, 64) and not torch.allclose(first[0], first[1])
    other = model.cfg.clip.__class__(**{**model.cfg.clip.__dict__, "image_size": 32})
    assert cache_key(paths[0], other) != cache_key(paths[0], model.cfg.clip)
    (tmp_path / "bad.jpg").write_text("not an image")
    with pytest.raises(InputError, match="not a readable image"):
        cache.tokens([tmp_path / "bad.jpg"])


def _drivelm_transform(size: int):
    """DriveLM's training and demo transform (dataset.py, demo.py), written with torchvision."""
    from torchvision import transforms

    return transforms.Compose(
        [
            transforms.Resize((size, size), interpolation=transforms.InterpolationMode.BICUBIC),
            transforms.ToTensor(),
            transforms.Normalize((0.48145466, 0.4578275, 0.40821073), (0.26862954, 0.26130258, 0.27577711)),
        ]
    )


def test_the_whole_camera_frame_reaches_clip(tmp_path):
    """A 1600 x 900 frame whose only object is near its left edge: the object is in what CLIP sees
    (a centre crop of the short side would keep x ~ 345-1248 only)."""
    import numpy as np
    from PIL import Image

    from tracklmm.model.clip_encoder import image_transform, load_image

    frame = np.zeros((900, 1600, 3), dtype=np.uint8)
    frame[400:500, 20:120] = 255  # the object: x 20-120
    path = tmp_path / "CAM_FRONT.png"
    Image.fromarray(frame).save(path)
    cfg = load_preset("paper").clip
    image = load_image(path, image_transform(cfg))
    assert image.shape == (3, cfg.image_size, cfg.image_size)
    column = int(70 / 1600 * cfg.image_size)  # the object's centre, squashed to the square input
    row = int(450 / 900 * cfg.image_size)
    assert image[:, row, column].min() > 1.5 and image[:, 0, column].max() < -1.0  # white there, black above


def test_clip_tokens_are_open_clips_own(tmp_path):
    """The tokens are the tower's own outputs on open_clip's own transform: the class token is
    open_clip's image embedding, the patches its last block's output through ln_post and proj."""
    import numpy as np
    from PIL import Image

    from tracklmm.model.clip_encoder import encode_tokens, image_transform, load_image

    visual = make("image").visual
    path = tmp_path / "view.jpg"
    Image.fromarray(np.random.default_rng(0).integers(0, 255, (90, 160, 3), dtype=np.uint8)).save(path)
    image = load_image(path, image_transform(make("image").cfg.clip))
    reference = _drivelm_transform(64)  # DriveLM's baseline: the whole frame resized, no crop
    torch.testing.assert_close(image, reference(Image.open(path).convert("RGB")), atol=1e-5, rtol=0)
    with torch.no_grad():
        tokens = encode_tokens(visual, image[None])
        parts = visual.forward_intermediates(image[None], indices=1, output_fmt="NLC", output_extra_tokens=True)
    last = torch.cat([parts["image_intermediates_prefix"][-1], parts["image_intermediates"][-1]], 1)
    assert tokens.shape == (1, (64 // 16) ** 2 + 1, 64)
    torch.testing.assert_close(tokens[:, 0], parts["image_features"])
    torch.testing.assert_close(tokens, visual.ln_post(last) @ visual.proj)


def _wake_biases_and_gates(model: TrackLMM, std: float) -> None:
    """The LLM's tuned biases and adapter gates away from their no-op init, so they count."""
    with torch.no_grad():
        for layer in model.llm.model.layers:
            for name, p in layer.named_parameters():
                if name.endswith("bias") or name.endswith("gate"):
                    p.normal_(0, std)


def test_kv_cached_generation_equals_recomputing_every_step():
    """Greedy generation with the KV cache (what evaluation runs) gives the tokens and logits a
    full forward over the whole sequence gives at every step, padded rows included."""
    model = make("tracks", **{"query_former.zero_init_tracks": False})
    _wake_biases_and_gates(model, 0.3)
    batch = batch_for(model, b=2, length=10)
    batch["attention_mask"][1, :3] = 0  # row 1 left-padded, as evaluation batches are
    batch.pop("labels")
    new = 6
    cached = model.generate(batch, max_new_tokens=new, eos_token_id=None, pad_token_id=0)
    assert cached.shape == (2, new)
    ids, mask = batch["input_ids"], batch["attention_mask"]
    with torch.no_grad():
        prompts = adapter_prompts(model.llm, model.visual_queries(batch), model.cfg.llm)
        scores = model.llm.generate(
            input_ids=ids,
            attention_mask=mask,
            adapter_prompts=prompts,
            max_new_tokens=new,
            do_sample=False,
            eos_token_id=None,
            pad_token_id=0,
            output_scores=True,
            return_dict_in_generate=True,
        ).scores
        for step in range(new):
            positions = (mask.cumsum(-1) - 1).clamp(min=0)
            logits = model.llm(
                input_ids=ids, attention_mask=mask, position_ids=positions, use_cache=False, adapter_prompts=prompts
            ).logits
            token = logits[:, -1].argmax(-1)
            assert torch.equal(token, cached[:, step]), step
            assert torch.allclose(scores[step], logits[:, -1], atol=1e-4), step  # left-padded row included
            ids = torch.cat([ids, token[:, None]], 1)
            mask = torch.cat([mask, torch.ones_like(mask[:, :1])], 1)


def test_one_adapter_layer_against_the_llama_adapter_v2_equations():
    """One layer's attention written out from the paper's equations, independently of transformers:
    softmax(Q K^T / sqrt(d) + causal) V  +  tanh(g) * softmax(Q Kp^T / sqrt(d)) Vp, both through
    W_o, with Q, K rotated (half-split RoPE) and the prompt's Kp, Vp = W_k P, W_v P unrotated."""
    model = make("image")
    _wake_biases_and_gates(model, 0.5)
    cfg = model.cfg.llm
    layer = model.llm.model.layers[-1]
    attention = layer.self_attn
    b, s, hidden, heads = 2, 7, cfg.hidden_size, cfg.num_attention_heads
    d = hidden // heads
    x = torch.randn(b, s, hidden)
    prompt = torch.randn(b, cfg.adapter_len, hidden)
    positions = torch.arange(s)

    inv_freq = 1.0 / cfg.rope_theta ** (torch.arange(0, d, 2).float() / d)
    angles = positions[:, None].float() * inv_freq[None]  # (S, d / 2)
    cos, sin = torch.cat([angles.cos()] * 2, -1), torch.cat([angles.sin()] * 2, -1)  # (S, d)

    def rope(t):  # (B, heads, S, d): pairs (i, i + d/2) rotated by position * freq_i
        first, second = t[..., : d // 2], t[..., d // 2 :]
        return t * cos + torch.cat([-second, first], -1) * sin

    def split(t):  # (B, T, hidden) -> (B, heads, T, d)
        return t.view(b, t.shape[1], heads, d).transpose(1, 2)

    q = rope(split(x @ attention.q_proj.weight.T + attention.q_proj.bias))
    k = rope(split(x @ attention.k_proj.weight.T))
    v = split(x @ attention.v_proj.weight.T)
    causal = torch.full((s, s), float("-inf")).triu(1)
    plain = torch.softmax(q @ k.transpose(-1, -2) / d**0.5 + causal, -1) @ v
    kp, vp = split(prompt @ attention.k_proj.weight.T), split(prompt @ attention.v_proj.weight.T)
    gated = torch.tanh(attention.gate) * torch.softmax(q @ kp.transpose(-1, -2) / d**0.5, -1) @ vp
    expected = (plain + gated).transpose(1, 2).reshape(b, s, hidden) @ attention.o_proj.weight.T
    expected = expected + attention.o_proj.bias

    rotary = model.llm.model.rotary_emb(x, positions[None].expand(b, -1))
    prompts = [None] * cfg.adapter_layers
    prompts[attention.prompt_index] = prompt
    with torch.no_grad():
        got, _ = attention(x, rotary, attention_mask=None, adapter_prompts=tuple(prompts))
    assert torch.allclose(got, expected, atol=1e-4), (got - expected).abs().max()


def test_fusion_late_adds_the_track_projections_after_the_query_former():
    """late: the visual queries are the image-only query former's output plus traj_proj(traj) and
    ego_proj(ego), the same vector on every query, at the LLM's width."""
    model = make("tracks", **{"query_former.fusion": "late", "query_former.zero_init_tracks": False})
    former = model.query_former
    assert former.traj_proj.out_features == model.cfg.llm.hidden_size
    batch = batch_for(model)
    with torch.no_grad():
        traj, ego = model.track_embeddings(batch)
        tokens = model.clip_tokens(batch).flatten(1, 2)
        image_only = former(tokens)
        expected = image_only + former.traj_proj(traj)[:, None] + former.ego_proj(ego)[:, None]
        assert torch.allclose(model.visual_queries(batch), expected, atol=1e-6)
        assert not torch.allclose(expected, image_only, atol=1e-3)


def test_split_digits_tokenizes_numbers_digit_by_digit(tmp_path):
    from tracklmm.model.tokenizer import train_bpe

    corpus = ["What is the moving status of object <c1,CAM_FRONT,452.3,710.0>? Going ahead."] * 50
    whole = train_bpe(corpus, vocab_size=300, directory=tmp_path / "whole")
    split = train_bpe(corpus, vocab_size=300, directory=tmp_path / "split", split_digits=True)
    assert "452" in whole.convert_ids_to_tokens(whole.encode("452.3", add_special_tokens=False))
    pieces = split.convert_ids_to_tokens(split.encode("<c1,CAM_FRONT,452.3,710.0>", add_special_tokens=False))
    assert [p for p in pieces if any(ch.isdigit() for ch in p)] == list("145237100")
    text = "object <c1,CAM_FRONT,452.3,710.0> at 12.5 m/s."
    assert split.decode(split.encode(text, add_special_tokens=False)) == text
