"""Checkpoints and the one way to load a model.

A checkpoint directory holds ``model.safetensors`` (the tensors one stage trained or converted)
and ``config.json`` (the model config, the phase, the list of tensor names, the parents it was
trained from, the tokenizer; for a converted base also its ``sources``: the user's weight files
by path and content hash). A model is the checkpoint's lineage (base -> pretrained ->
fine-tuned) assembled by ``assemble``: the base's user files first, then each checkpoint's own
tensors. Loading is strict both ways: every tensor of every file lands somewhere (or is ignored
by a named rule, see model/sources.py), and every tensor of the model comes from a named place,
or is declared new (``new``: the trajectory encoders a stage starts afresh). Nothing is random
by accident. Never a pickle.
"""

from __future__ import annotations

import contextlib
import json
import re
from pathlib import Path

import torch
from safetensors.torch import save_file

from tracklmm.errors import InputError
from tracklmm.io import atomic_path, read_json
from tracklmm.model.config import ModelConfig
from tracklmm.model.sources import hf_llama_tensors, relocated, verify
from tracklmm.model.tensorfiles import listed, load_safetensors, misfit, require_finite

WEIGHTS = "model.safetensors"
CONFIG = "config.json"
EVERYTHING = (r".*",)


def model_tensors(model, names: list[str] | None = None) -> dict[str, torch.Tensor]:
    """The named parameters (default: those that require grad), on the CPU, for a checkpoint."""
    params = dict(model.named_parameters())
    names = names if names is not None else [n for n, p in params.items() if p.requires_grad]
    return {name: params[name].detach().to("cpu").contiguous() for name in sorted(names)}


def save_checkpoint(
    directory: str | Path, cfg: ModelConfig, tensors: dict[str, torch.Tensor], *, phase: str, extra: dict | None = None
) -> Path:
    """Write ``tensors`` and the config atomically into directory (never a pickle)."""
    with atomic_path(directory) as staged:
        staged.mkdir()
        save_file({k: v.contiguous() for k, v in tensors.items()}, str(staged / WEIGHTS))
        meta = {"model": cfg.to_dict(), "phase": phase, "tensors": sorted(tensors), **(extra or {})}
        (staged / CONFIG).write_text(json.dumps(meta, indent=1))
    return Path(directory)


def read_checkpoint(directory: str | Path) -> tuple[dict, dict[str, torch.Tensor]]:
    directory = Path(directory)
    config_path, weights_path = directory / CONFIG, directory / WEIGHTS
    if not config_path.is_file() or not weights_path.is_file():
        raise InputError(f"a checkpoint directory holds {CONFIG} and {WEIGHTS}", file=directory)
    meta = _meta(config_path)
    tensors = load_safetensors(weights_path)
    require_finite(tensors, file=weights_path)
    declared = meta.get("tensors", sorted(tensors))
    absent = sorted(set(declared) - set(tensors))
    if absent:  # config.json lists tensors the weights file lacks: never load random weights silently
        raise InputError(
            f"checkpoint does not fit its config (declared but absent: {listed(absent)})", file=weights_path
        )
    return meta, tensors


def _meta(path: Path) -> dict:
    """A checkpoint's config.json, its fields checked (model config, tensor names, parents, tokenizer)."""

    if not path.is_file():
        raise InputError(f"not a checkpoint directory (no {CONFIG})", file=path.parent)
    meta = read_json(path, what="checkpoint config")
    if not isinstance(meta, dict) or not isinstance(meta.get("model"), dict):
        raise InputError("needs a 'model' object (the model config)", file=path, field="model")
    for key in ("tensors", "parents"):
        if key in meta and not (isinstance(meta[key], list) and all(isinstance(v, str) for v in meta[key])):
            raise InputError("must be a list of strings", file=path, field=key)
    if "tokenizer" in meta and not isinstance(meta["tokenizer"], str):
        raise InputError("must be a path (string)", file=path, field="tokenizer")
    sources = meta.get("sources", {})
    if not isinstance(sources, dict) or any(
        not isinstance(r, dict)
        or not isinstance(r.get("path"), str)
        or not isinstance(r.get("files"), dict)
        or any(not isinstance(f, dict) or not {"size", "mtime_ns", "sha256"} <= set(f) for f in r["files"].values())
        for r in sources.values()
    ):
        raise InputError(
            "each source needs 'path' and 'files' {path: {size, mtime_ns, sha256}}", file=path, field="sources"
        )
    return meta


def checkpoint_config(directory: str | Path) -> ModelConfig:
    path = Path(directory) / CONFIG
    return ModelConfig.from_dict(_meta(path)["model"], source=str(path))


def lineage(*directories: str | Path) -> list[Path]:
    """The checkpoints and the ones they were trained from, oldest first (config.json 'parents',
    relative to each checkpoint), each once."""
    chain: list[Path] = []
    for directory in directories:
        todo = [Path(directory).resolve()]
        steps: list[Path] = []
        while todo:
            current = todo.pop()
            steps.insert(0, current)
            if len(steps) > 64:  # a real lineage has three steps: base, pretrained, fine-tuned
                raise InputError(
                    "more than 64 ancestors: the parents loop back", file=current / CONFIG, field="parents"
                )
            meta = _meta(current / CONFIG)
            todo.extend((current / p).resolve() for p in meta.get("parents", [])[::-1])
        chain += steps
    return list(dict.fromkeys(chain))


@contextlib.contextmanager
def default_dtype(dtype: torch.dtype | None):
    """Build parameters directly in ``dtype`` (a 7B model never exists in fp32 first)."""
    if dtype is None:
        yield
        return
    previous = torch.get_default_dtype()
    torch.set_default_dtype(dtype)
    try:
        yield
    finally:
        torch.set_default_dtype(previous)


def _load_user_files(model, sources: dict, step: Path, params: dict, provided: dict) -> None:
    """A converted base's weights that live in the user's files (the Hugging Face Llama)."""

    for role, record in sources.items():
        verify(record["files"], where=str(step / CONFIG))
        if role != "llm":
            continue  # the adapter's tensors were converted into the base; CLIP: model.clip.checkpoint
        mapped = hf_llama_tensors(relocated(record["path"]))
        mapped.refuse_unknown()
        shapes = {name: tuple(p.shape) for name, p in params.items()}
        if problem := misfit(shapes, {n: mapped.shapes[n] for n in mapped.tensors}, complete=False):
            raise InputError(f"the Llama weights do not fit the model ({problem})", file=record["path"])
        with torch.no_grad():
            for name, load in mapped.tensors.items():
                params[name].copy_(load().to(params[name].dtype))
                provided[name] = f"{record['path']} (Hugging Face Llama)"


def assemble(
    cfg: ModelConfig,
    chain: list[Path],
    *,
    with_clip: bool = False,
    device: str | torch.device | None = None,
    dtype: torch.dtype | None = None,
    new: tuple[str, ...] = (),
):
    """The model ``cfg`` describes, filled from ``chain`` (oldest first); returns (model, where
    each tensor came from). Tensors matching a ``new`` pattern may stay as initialised; any other
    tensor no step provides is an error, as is a step's tensor the model does not have."""
    # the model (transformers, ~3 s to import) only where one is built: readers of a checkpoint's
    # config and the stages' input checks stay fast
    from tracklmm.model.lmm import TrackLMM

    with default_dtype(dtype), torch.device(device or "cpu"):
        model = TrackLMM(cfg, with_clip=with_clip)
    params = dict(model.named_parameters())
    provided: dict[str, str] = {}
    if with_clip:
        where = cfg.clip.checkpoint or "random by declaration (model.clip.random_init)"
        provided.update({name: f"CLIP: {where}" for name in params if name.startswith("visual.")})
    for step in chain:
        meta, tensors = read_checkpoint(step)
        if meta.get("sources"):
            _load_user_files(model, meta["sources"], step, params, provided)
        shapes = {name: tuple(p.shape) for name, p in params.items()}
        if problem := misfit(shapes, {n: tuple(t.shape) for n, t in tensors.items()}, complete=False):
            raise InputError(f"checkpoint does not fit the model ({problem})", file=step / WEIGHTS)
        with torch.no_grad():
            for name, value in tensors.items():
                params[name].copy_(value.to(params[name].dtype))
                provided[name] = str(step)
    patterns = [re.compile(p) for p in new]
    unset = sorted(n for n in params if n not in provided and not any(p.fullmatch(n) for p in patterns))
    if unset:
        raise InputError(
            f"{len(unset)} tensor(s) of the model come from no checkpoint and would stay random: {listed(unset)}",
            file=chain[-1] / WEIGHTS if chain else None,
        )
    return model, provided


def load_model(
    directory: str | Path,
    *,
    with_clip: bool = False,
    device: str | torch.device | None = None,
    dtype: torch.dtype | None = None,
):
    """The model a checkpoint describes, with its whole lineage, every tensor accounted for:
    the loader of every stage, evaluation, ``ask`` and serving."""
    model, _ = assemble(
        checkpoint_config(directory), lineage(directory), with_clip=with_clip, device=device, dtype=dtype
    )
    return model.eval()


def inference_device() -> tuple[torch.device, torch.dtype | None]:
    """A GPU in bf16 when there is one, else the CPU in fp32."""
    if torch.cuda.is_available():
        return torch.device("cuda"), torch.bfloat16
    return torch.device("cpu"), None
