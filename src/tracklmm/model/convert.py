"""The base by conversion: a Hugging Face Llama-2 directory + the LLaMA-Adapter-V2 checkpoint +
CLIP -> a base checkpoint that records the user's files by reference and holds only what the
conversion produces (adapter prompts, gates, biases, norms, the query former).

Checked before anything is written: the LLM sizes of the model config agree with the Llama's
``config.json``; every tensor of the assembled image model comes from the Llama, the adapter
checkpoint or CLIP, with the right shape; every tensor of every file is used or ignored by a
named rule (model/sources.py); the CLIP architecture is the one its weights were trained with.
"""

from __future__ import annotations

import dataclasses
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import torch

from tracklmm.errors import InputError
from tracklmm.model.clip_encoder import build_visual
from tracklmm.model.config import ModelConfig
from tracklmm.model.lmm import TrackLMM
from tracklmm.model.sources import (
    LLM_ARCHITECTURE,
    Mapped,
    fingerprint,
    hf_llama_tensors,
    hf_weight_files,
    map_adapter,
    read_adapter,
    read_hf_config,
)
from tracklmm.model.tensorfiles import misfit, require_finite


@dataclass
class Converted:
    cfg: ModelConfig  # the image model's config: the Llama's sizes, CLIP's weights named
    tensors: dict[str, torch.Tensor]  # what the base checkpoint stores (the adapter's, converted)
    sources: dict  # the user's files by path and content hash, and what each gives
    report: dict  # per source: tensors used, ignored (by rule), for the metrics file


def llm_config_from(cfg: ModelConfig, llm_path: Path) -> ModelConfig:
    """The preset's LLM must be the checkpoint's: every disagreement listed, nothing replaced."""
    found = read_hf_config(llm_path)
    wrong = [
        f"llm.{key}: the model config says {getattr(cfg.llm, key)!r}, config.json says {found[key]!r}"
        for key in LLM_ARCHITECTURE
        if getattr(cfg.llm, key) != found[key]
    ]
    if wrong:
        raise InputError(
            "the model preset's LLM is not this checkpoint's (" + "; ".join(wrong) + "): choose the "
            "preset that matches or set training.model_overrides",
            file=Path(llm_path) / "config.json",
        )
    return cfg


def _check_against_model(expected: dict[str, tuple], mapped: list[Mapped]) -> dict[str, str]:
    """Every model tensor from some source with its shape; every source tensor in the model.
    Returns where each tensor comes from."""
    for source in mapped:
        if problem := misfit(expected, source.shapes, complete=False):
            raise InputError(
                f"the weights do not fit the configured model ({problem})", file=source.source, field="training.base"
            )
    provided = {name: source.source for source in mapped for name in source.shapes}
    if problem := misfit(expected, {name: expected[name] for name in provided}):
        raise InputError(
            f"the weights do not assemble into the configured model, no file gives them ({problem})",
            field="training.base",
        )
    return provided


def convert_base(
    cfg: ModelConfig, *, llm_path: str | Path, adapter_path: str | Path, clip_path: str | Path | None = None
) -> Converted:
    """Check the three sources against ``cfg`` (an image model) and convert the adapter's tensors."""

    llm_path, adapter_path = Path(llm_path).resolve(), Path(adapter_path).resolve()
    cfg = llm_config_from(cfg.with_changes(variant="image"), llm_path)
    adapter_config, state = read_adapter(adapter_path)
    in_adapter = any(name.startswith("clip.visual.") for name in state)
    if clip_path is not None:
        clip_file, clip_format = Path(clip_path).resolve(), "open_clip"
    elif in_adapter:
        clip_file, clip_format = adapter_path, "llama_adapter"
    else:
        raise InputError(
            "no CLIP weights: this LLaMA-Adapter checkpoint has no clip.visual.* tensors (BIAS-7B ships "
            "none); set training.base.clip_checkpoint to an open_clip file of the CLIP it was trained with "
            "(OpenAI ViT-L/14)",
            file=adapter_path,
            field="training.base.clip_checkpoint",
        )
    clip_record = fingerprint([clip_file])
    cfg = cfg.with_changes(
        clip=dataclasses.asdict(
            dataclasses.replace(
                cfg.clip,
                checkpoint=str(clip_file),
                checkpoint_format=clip_format,
                random_init=False,
                checkpoint_sha256=clip_record[str(clip_file)]["sha256"],
            )
        )
    )
    build_visual(cfg.clip)  # loads and checks every CLIP tensor, the activation included

    llm = cfg.llm
    adapter = map_adapter(
        state,
        str(adapter_path),
        n_layers=llm.num_hidden_layers,
        adapter_layers=llm.adapter_layers,
        n_heads=llm.num_attention_heads,
        depth=cfg.query_former.depth,
        clip_from_adapter=clip_format == "llama_adapter",
    )
    adapter.refuse_unknown()
    hf = hf_llama_tensors(llm_path)
    hf.refuse_unknown()
    with torch.device("meta"):
        model = TrackLMM(cfg, with_clip=False)
    expected = {name: tuple(p.shape) for name, p in model.named_parameters()}
    provided = _check_against_model(expected, [hf, adapter])
    tensors = {name: load().to(torch.float32).contiguous() for name, load in adapter.tensors.items()}
    require_finite(tensors, file=adapter_path, field="training.base.adapter_checkpoint")
    sources = {
        "llm": {
            "kind": "hf_llama",
            "path": str(llm_path),
            "files": fingerprint([llm_path / "config.json", *hf_weight_files(llm_path)]),
        },
        "adapter": {
            "kind": "llama_adapter",
            "path": str(adapter_path),
            "config": adapter_config,
            "files": fingerprint([adapter_path]),
        },
        "clip": {"kind": clip_format, "path": str(clip_file), "files": clip_record},
    }
    report = {
        "tensors": len(expected),
        "from_llm": sum(1 for s in provided.values() if s == hf.source),
        "from_adapter": len(adapter.tensors),
        "clip": clip_format,
        "ignored": {
            source.source: dict(Counter(source.ignored.values())) for source in (hf, adapter) if source.ignored
        },
    }
    return Converted(cfg, tensors, sources, report)
