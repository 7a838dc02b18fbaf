"""The base by conversion (issue 18): stand-ins of the user's files in their public layouts ->
every tensor of the assembled model checked against the stand-ins by this file's own account of
the layouts; each way a checkpoint can fail to fit is one error that lists the tensors."""

from __future__ import annotations

import dataclasses

import pytest
import torch
from safetensors.torch import load_file

from tracklmm.errors import InputError
from tracklmm.model.checkpoint import assemble, load_model, model_tensors, save_checkpoint
from tracklmm.model.config import PRESET_DIR, load_preset
from tracklmm.model.convert import convert_base
from tracklmm.rehearsal import weights
from tracklmm.rehearsal.standins import rehearsal_model

PRESET = rehearsal_model()
LLM, QF = PRESET.llm, PRESET.query_former
CLIP_CFG = PRESET_DIR / PRESET.clip.config_file


def _adapter_state(**changes):
    sizes = dict(
        hidden_size=LLM.hidden_size,
        intermediate_size=LLM.intermediate_size,
        layers=LLM.num_hidden_layers,
        heads=LLM.num_attention_heads,
        adapter_len=LLM.adapter_len,
        adapter_layers=LLM.adapter_layers,
        v_dim=QF.dim,
        v_depth=QF.depth,
        clip_dim=PRESET.clip.token_dim,
        n_query=QF.n_query,
        seed=3,
    )
    return weights.adapter_state(**{**sizes, **changes})


@pytest.fixture(scope="module")
def standins(tmp_path_factory):
    root = tmp_path_factory.mktemp("standins")
    llama = weights.write_hf_llama(
        root / "llama",
        vocab_size=LLM.vocab_size,
        hidden_size=LLM.hidden_size,
        intermediate_size=LLM.intermediate_size,
        layers=LLM.num_hidden_layers,
        heads=LLM.num_attention_heads,
        max_positions=LLM.max_position_embeddings,
        tokenizer_corpus=["the car ahead is stopped", "going straight at 5.2 m/s"] * 40,
        seed=1,
    )
    clip = weights.clip_model_state(PRESET.clip.model_name, CLIP_CFG, seed=2)
    state = _adapter_state()
    import json

    model_cfg = json.loads(CLIP_CFG.read_text())
    return {
        "root": root,
        "llama": llama,
        "state": state,
        "clip": clip,
        "adapter": weights.write_adapter_checkpoint(root / "BIAS-7B.pth", state),
        "adapter_with_clip": weights.write_adapter_checkpoint(
            root / "with_clip" / "BIAS-7B.pth", state, clip_state=clip
        ),
        "open_clip": weights.write_open_clip(root / "clip" / "open_clip_model.safetensors", clip, model_cfg),
    }


def _expected(standins) -> dict[str, torch.Tensor]:
    return weights.expected_base_tensors(standins["llama"], standins["state"], standins["clip"], LLM)


def _convert(standins, tmp_path, *, clip_from: str = "open_clip", cfg=PRESET):
    converted = convert_base(
        cfg,
        llm_path=standins["llama"],
        adapter_path=standins["adapter_with_clip" if clip_from == "adapter" else "adapter"],
        clip_path=standins["open_clip"] if clip_from == "open_clip" else None,
    )
    return save_checkpoint(
        tmp_path / "base",
        converted.cfg,
        converted.tensors,
        phase="converted",
        extra={"parents": [], "sources": converted.sources},
    ), converted


@pytest.mark.parametrize("clip_from", ["open_clip", "adapter"])
def test_every_converted_tensor_equals_the_standins(clip_from, standins, tmp_path):
    base, converted = _convert(standins, tmp_path, clip_from=clip_from)
    stored = load_file(str(base / "model.safetensors"))
    assert not any(
        name.startswith(("llm.model.embed", "llm.lm_head", "visual."))
        or name.endswith("proj.weight")
        and name.startswith("llm.")
        for name in stored
    )  # the base holds no copy of the Llama or of CLIP
    model = load_model(base, with_clip=True)
    expected = _expected(standins)
    params = dict(model.named_parameters())
    assert set(params) == set(expected)
    different = [name for name, tensor in expected.items() if not torch.equal(params[name], tensor)]
    assert different == []
    assert converted.report["ignored"][
        str(standins["adapter"] if clip_from == "open_clip" else standins["adapter_with_clip"])
    ] == {
        "gates of the first 1 layer(s), which have no adapter prompt": 1,
        **(
            {"CLIP text tower: never used": sum(1 for n in standins["clip"] if not n.startswith("visual."))}
            if clip_from == "adapter"
            else {}
        ),
    }


def test_a_converted_model_answers_like_hf_plus_adapter_math(standins, tmp_path):
    """With the gates closed and the biases zero the converted LLM is the stand-in Llama itself."""
    from transformers import LlamaForCausalLM

    base, _ = _convert(standins, tmp_path)
    model = load_model(base)
    reference = LlamaForCausalLM.from_pretrained(str(standins["llama"]), local_files_only=True).eval()
    with torch.no_grad():
        for name, param in model.llm.named_parameters():
            if name.endswith(".bias") or name.endswith(".gate"):
                param.zero_()
            if "norm" in name:
                param.copy_(dict(reference.named_parameters())[name])
        ids = torch.randint(3, LLM.vocab_size, (2, 9))
        assert torch.allclose(model.llm(input_ids=ids).logits, reference(input_ids=ids).logits, atol=1e-5)


def _write_state(path, state):
    return weights.write_adapter_checkpoint(path, state)


@pytest.mark.parametrize(
    "case, words",
    [
        ("lora", "lora_wq_l1"),
        ("deeper_query_former", "visual_blocks.2."),
        ("shallower_query_former", "missing: "),
        ("more_llm_layers", "llama.layers.4."),
        ("missing_tensor", "llm.adapter_query.weight"),
        ("wrong_width", "wrong shape"),
    ],
)
def test_a_checkpoint_that_does_not_fit_is_one_error_listing_the_tensors(case, words, standins, tmp_path):
    state = dict(standins["state"])
    if case == "lora":
        path = weights.write_adapter_checkpoint(tmp_path / "LORA-BIAS.pth", state, lora_rank=4)
    else:
        if case == "deeper_query_former":
            state = _adapter_state(v_depth=QF.depth + 1)
        elif case == "shallower_query_former":
            state = _adapter_state(v_depth=QF.depth - 1)
        elif case == "more_llm_layers":
            state = _adapter_state(layers=LLM.num_hidden_layers + 1)
        elif case == "missing_tensor":
            state.pop("adapter_query.weight")
        elif case == "wrong_width":
            state = _adapter_state(n_query=QF.n_query + 1)
        path = _write_state(tmp_path / "BIAS.pth", state)
    with pytest.raises(InputError) as err:
        convert_base(PRESET, llm_path=standins["llama"], adapter_path=path, clip_path=standins["open_clip"])
    assert words in str(err.value), str(err.value)


@pytest.mark.parametrize("field, value", [("rope_theta", 500000.0), ("rms_norm_eps", 1e-6), ("hidden_size", 256)])
def test_the_presets_llm_must_be_the_checkpoints(field, value, standins, tmp_path):
    cfg = PRESET.with_changes(**{f"llm.{field}": value})
    with pytest.raises(InputError, match=rf"llm\.{field}: the model config says {value!r}, config\.json says"):
        convert_base(cfg, llm_path=standins["llama"], adapter_path=standins["adapter"], clip_path=standins["open_clip"])


def test_clip_can_no_longer_be_random_or_the_wrong_activation(standins, tmp_path):
    from tracklmm.model.clip_encoder import build_visual

    with pytest.raises(InputError, match="no CLIP weights for ViT-L-14-quickgelu"):
        build_visual(load_preset("paper").clip)  # the paper preset without weights
    with pytest.raises(InputError, match="no CLIP weights: this LLaMA-Adapter checkpoint has no clip.visual"):
        convert_base(PRESET, llm_path=standins["llama"], adapter_path=standins["adapter"], clip_path=None)
    import open_clip

    gelu = dataclasses.replace(PRESET.clip, model_name="openclip-tiny-vit", config_file="openclip-tiny-vit.json")
    open_clip.add_model_config(PRESET_DIR / gelu.config_file)
    with pytest.raises(InputError, match="trained with QuickGELU"):
        convert_base(
            PRESET.with_changes(clip=dataclasses.asdict(gelu)),
            llm_path=standins["llama"],
            adapter_path=standins["adapter_with_clip"],
            clip_path=None,
        )
    with pytest.raises(InputError, match="quick_gelu=True"):  # the open_clip file's own config says QuickGELU
        convert_base(
            PRESET.with_changes(clip=dataclasses.asdict(gelu)),
            llm_path=standins["llama"],
            adapter_path=standins["adapter"],
            clip_path=standins["open_clip"],
        )


def test_a_checkpoint_of_trainable_tensors_only_cannot_pass_for_a_whole_model(tmp_path):
    model, _ = assemble(load_preset("tiny").with_changes(variant="image"), [], new=(".*",))
    model.set_phase("finetuning")
    partial = save_checkpoint(tmp_path / "hand-made", model.cfg, model_tensors(model), phase="finetuning")
    with pytest.raises(InputError, match=r"tensor\(s\) of the model come from no checkpoint and would stay random"):
        load_model(partial)


def _base_from_a_copy(standins, tmp_path):
    """(the user's Llama folder, a base converted from it): a copy of the stand-in to change or move."""
    import shutil

    llama = tmp_path / "llama"
    shutil.copytree(standins["llama"], llama)
    converted = convert_base(PRESET, llm_path=llama, adapter_path=standins["adapter"], clip_path=standins["open_clip"])
    extra = {"parents": [], "sources": converted.sources}
    return llama, save_checkpoint(tmp_path / "base", converted.cfg, converted.tensors, phase="converted", extra=extra)


def test_a_changed_user_file_is_noticed(standins, tmp_path):
    llama, base = _base_from_a_copy(standins, tmp_path)
    load_model(base)
    tensors = load_file(str(llama / "model.safetensors"))
    tensors["lm_head.weight"] = tensors["lm_head.weight"] + 1
    from safetensors.torch import save_file

    save_file(tensors, str(llama / "model.safetensors"), metadata={"format": "pt"})
    with pytest.raises(InputError, match="changed since the model was converted"):
        load_model(base)


def test_a_converted_model_finds_its_users_files_where_they_were_moved(standins, tmp_path, monkeypatch):
    """A converted base names the user's files by path and hash: moved (another machine), it says
    how to map their folder, and with TRACKLMM_USER_FILES set loads the same tensors from there."""
    from tracklmm.model.sources import USER_FILES

    llama, base = _base_from_a_copy(standins, tmp_path)
    before = {name: p.detach().clone() for name, p in load_model(base).named_parameters()}
    moved = tmp_path / "elsewhere" / "llama-7b"
    moved.parent.mkdir()
    llama.rename(moved)
    with pytest.raises(InputError, match=f"gone .*{USER_FILES}=<recorded folder>=<folder here>"):
        load_model(base)
    monkeypatch.setenv(USER_FILES, f"{tmp_path / 'nowhere'}=/x:{llama}={moved}")
    after = dict(load_model(base).named_parameters())
    assert before.keys() == after.keys() and all(torch.equal(before[n], after[n]) for n in before)


def _sharded(standins, tmp_path):
    """The stand-in Llama as the hub ships a large one: two shards and their index."""
    import json
    import shutil

    from safetensors.torch import save_file

    llama = tmp_path / "llama-sharded"
    shutil.copytree(standins["llama"], llama)
    tensors = load_file(str(llama / "model.safetensors"))
    (llama / "model.safetensors").unlink()
    names = sorted(tensors)
    shards = {"model-00001-of-00002.safetensors": names[::2], "model-00002-of-00002.safetensors": names[1::2]}
    for shard, chosen in shards.items():
        save_file({n: tensors[n] for n in chosen}, str(llama / shard), metadata={"format": "pt"})
    weight_map = {n: shard for shard, chosen in shards.items() for n in chosen}
    (llama / "model.safetensors.index.json").write_text(json.dumps({"metadata": {}, "weight_map": weight_map}))
    return llama, tensors


def test_a_sharded_llama_is_read_through_its_index_and_a_stray_file_is_never_read(standins, tmp_path):
    from safetensors.torch import save_file

    llama, tensors = _sharded(standins, tmp_path)
    stray = {n: torch.zeros_like(t) for n, t in tensors.items()}  # e.g. a leftover export beside the shards
    save_file(stray, str(llama / "model.safetensors"), metadata={"format": "pt"})
    converted = convert_base(PRESET, llm_path=llama, adapter_path=standins["adapter"], clip_path=standins["open_clip"])
    assert converted.report["ignored"][str(llama)] == {"not a shard of model.safetensors.index.json: never read": 1}
    assert sorted(converted.sources["llm"]["files"]) == sorted(
        str(llama / n) for n in ("config.json", "model-00001-of-00002.safetensors", "model-00002-of-00002.safetensors")
    )
    base = save_checkpoint(
        tmp_path / "base",
        converted.cfg,
        converted.tensors,
        phase="converted",
        extra={"parents": [], "sources": converted.sources},
    )
    q_proj = "llm.model.layers.0.self_attn.q_proj.weight"
    assert torch.equal(dict(load_model(base).named_parameters())[q_proj], tensors[q_proj.removeprefix("llm.")])
    (llama / "model.safetensors.index.json").unlink()  # two files and no index: which is the model?
    with pytest.raises(InputError, match="no model.safetensors.index.json saying which hold the model"):
        convert_base(PRESET, llm_path=llama, adapter_path=standins["adapter"], clip_path=standins["open_clip"])


def test_weights_that_are_not_finite_are_refused(standins, tmp_path):
    state = dict(standins["state"])
    name = next(n for n in state if n.endswith("attention.wq.bias"))
    state[name] = torch.full_like(state[name], float("nan"))
    path = _write_state(tmp_path / "BIAS-7B.pth", state)
    with pytest.raises(InputError, match=r"1 tensor\(s\) hold NaN or infinite values"):
        convert_base(PRESET, llm_path=standins["llama"], adapter_path=path, clip_path=standins["open_clip"])


@pytest.mark.parametrize(
    "field, value, words",
    [
        ("hidden_size", "4096", "must be a whole number > 0"),
        ("num_attention_heads", 0, "must be a whole number > 0"),
        ("rms_norm_eps", -1e-5, "must be a number > 0"),
        ("num_attention_heads", 7, "does not divide hidden_size"),
        ("vocab_size", True, "must be a whole number > 0"),
    ],
)
def test_a_llama_config_with_bad_values_is_one_error_naming_the_field(field, value, words, standins, tmp_path):
    import json
    import shutil

    from tracklmm.model.sources import read_hf_config

    llama = tmp_path / "llama"
    shutil.copytree(standins["llama"], llama)
    config = json.loads((llama / "config.json").read_text())
    (llama / "config.json").write_text(json.dumps({**config, field: value}))
    with pytest.raises(InputError) as err:
        read_hf_config(llama)
    assert err.value.field == field and words in err.value.message, err.value.render()


def test_clip_loaded_with_its_weights_logs_no_random_init_and_a_misfit_names_the_settings(standins, caplog):
    import logging

    from tracklmm.model.clip_encoder import build_visual

    cfg = dataclasses.replace(
        PRESET.clip, checkpoint=str(standins["open_clip"]), checkpoint_format="open_clip", random_init=False
    )
    with caplog.at_level(logging.INFO):
        build_visual(cfg)
    assert not [r for r in caplog.records if "initialized randomly" in r.getMessage()]  # the weights follow
    from safetensors.torch import save_file

    misfit = {name: tensor for name, tensor in standins["clip"].items()}
    misfit["visual.proj"] = torch.zeros(3, 5)  # another width than the tower's
    path = standins["root"] / "misfit" / "clip.safetensors"
    path.parent.mkdir()
    save_file(misfit, str(path))
    with pytest.raises(InputError) as err:
        build_visual(dataclasses.replace(cfg, checkpoint=str(path)))
    assert "wrong shape" in err.value.message
    assert all(key in err.value.message for key in ("clip.model_name", "clip.config_file", "clip.token_dim"))
