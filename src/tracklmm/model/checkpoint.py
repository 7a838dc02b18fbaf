"""Checkpoints: the trainable parameters as safetensors plus a JSON config; never a pickle.

``<dir>/model.safetensors`` holds the parameters a phase trained; ``<dir>/config.json`` the
model config, the phase and the list of tensor names, so that loading can tell a missing tensor
from one that was never meant to be there. Loading is strict: missing, unexpected and wrongly
shaped tensors are listed in one error.
"""

from __future__ import annotations

import json
from pathlib import Path

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from tracklmm.errors import InputError
from tracklmm.io import atomic_path
from tracklmm.model.config import ModelConfig

WEIGHTS = "model.safetensors"
CONFIG = "config.json"


def save_checkpoint(model, directory: str | Path, *, phase: str, names: list[str] | None = None,
                    extra: dict | None = None) -> Path:
    """Write the named parameters (default: those that require grad) atomically into directory."""
    params = dict(model.named_parameters())
    names = sorted(names if names is not None else [n for n, p in params.items() if p.requires_grad])
    tensors = {name: params[name].detach().to("cpu").contiguous() for name in names}
    with atomic_path(directory) as staged:
        staged.mkdir()
        save_file(tensors, str(staged / WEIGHTS))
        meta = {"model": model.cfg.to_dict(), "phase": phase, "tensors": names, **(extra or {})}
        (staged / CONFIG).write_text(json.dumps(meta, indent=1))
    return Path(directory)


def read_checkpoint(directory: str | Path) -> tuple[dict, dict[str, torch.Tensor]]:
    directory = Path(directory)
    config_path, weights_path = directory / CONFIG, directory / WEIGHTS
    if not config_path.is_file() or not weights_path.is_file():
        raise InputError(f"a checkpoint directory holds {CONFIG} and {WEIGHTS}", file=directory)
    try:
        meta = json.loads(config_path.read_text())
    except json.JSONDecodeError as err:
        raise InputError(f"not valid JSON ({err.msg})", file=config_path) from None
    try:
        tensors = load_file(str(weights_path))
    except (SafetensorError, OSError, ValueError) as err:
        raise InputError(f"not a safetensors file (pickles are refused): {err}", file=weights_path) from None
    return meta, tensors


def _declared_but_absent(meta: dict, tensors: dict[str, torch.Tensor]) -> list[str]:
    """Tensors config.json lists that the weights file lacks."""
    return sorted(set(meta.get("tensors", tensors)) - set(tensors))


def load_checkpoint(model, directory: str | Path) -> dict:
    """Load a checkpoint into model in place, strictly; returns its metadata."""
    meta, tensors = read_checkpoint(directory)
    params = dict(model.named_parameters())
    missing = _declared_but_absent(meta, tensors)
    unexpected = sorted(set(tensors) - set(params))
    wrong = sorted(f"{n} {tuple(tensors[n].shape)} != {tuple(params[n].shape)}" for n in set(tensors) & set(params)
                   if tensors[n].shape != params[n].shape)
    if missing or unexpected or wrong:
        parts = [f"{label}: {', '.join(items[:8])}{' ...' if len(items) > 8 else ''}"
                 for label, items in (("missing", missing), ("unexpected", unexpected), ("wrong shape", wrong)) if items]
        raise InputError("checkpoint does not fit the model (" + "; ".join(parts) + ")", file=Path(directory) / WEIGHTS)
    with torch.no_grad():
        for name, value in tensors.items():
            params[name].copy_(value.to(params[name].dtype))
    return meta


def checkpoint_config(directory: str | Path) -> ModelConfig:
    meta, _ = read_checkpoint(directory)
    return ModelConfig.from_dict(meta["model"], source=str(Path(directory) / CONFIG))


def lineage(directory: str | Path) -> list[Path]:
    """The checkpoint and the ones it was trained from, oldest first (config.json 'parents')."""
    chain: list[Path] = []
    todo = [Path(directory)]
    while todo:
        current = todo.pop()
        chain.insert(0, current)
        meta, _ = read_checkpoint(current)
        todo.extend((current / p).resolve() for p in meta.get("parents", [])[::-1])  # relative to the checkpoint
    return list(dict.fromkeys(chain))


def load_model(directory: str | Path, *, with_clip: bool = False):
    """A TrackLMM built from a checkpoint's config with its whole lineage loaded (base first)."""
    from tracklmm.model.lmm import TrackLMM

    model = TrackLMM(checkpoint_config(directory), with_clip=with_clip)
    for step in lineage(directory):
        load_partial(model, step)
    return model.eval()


def load_partial(model, directory: str | Path) -> dict:
    """Like load_checkpoint, but a parent's tensors the model does not have are skipped (a base
    checkpoint trained as `image` carries nothing the `tracks` model lacks, the reverse is fine)."""
    meta, tensors = read_checkpoint(directory)
    params = dict(model.named_parameters())
    missing = _declared_but_absent(meta, tensors)
    if missing:  # never load random weights silently
        raise InputError(f"checkpoint does not fit the model (missing: {', '.join(missing[:8])})",
                         file=Path(directory) / WEIGHTS)
    wrong = [n for n in tensors if n in params and tensors[n].shape != params[n].shape]
    if wrong:
        raise InputError(f"checkpoint does not fit the model (wrong shape: {', '.join(wrong[:8])})",
                         file=Path(directory) / WEIGHTS)
    with torch.no_grad():
        for name, value in tensors.items():
            if name in params:
                params[name].copy_(value.to(params[name].dtype))
    return meta
