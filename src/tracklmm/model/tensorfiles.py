"""Tensor files read by rule: a damaged, truncated or foreign safetensors file is one error that
names it (never the library's traceback), and weights that are not finite (NaN, infinity) are
refused where they enter a model."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator, Mapping
from pathlib import Path

import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import load_file

from tracklmm.errors import InputError

# What the safetensors reader raises for a file that is not one (bad header, truncated data).
_DAMAGED = (SafetensorError, OSError, ValueError, RuntimeError)


@contextlib.contextmanager
def open_safetensors(path: str | Path, *, field: str | None = None, hint: str = "") -> Iterator:
    """safetensors' lazy reader on ``path``; a file it cannot read is an InputError naming it."""
    try:
        handle = safe_open(str(path), framework="pt")
    except FileNotFoundError:
        raise InputError("safetensors file not found", file=path, field=field) from None
    except _DAMAGED as err:
        raise InputError(_unreadable(path, err) + hint, file=path, field=field) from None
    with handle:
        yield handle


def load_safetensors(path: str | Path, *, field: str | None = None, hint: str = "") -> dict[str, torch.Tensor]:
    """Every tensor of a safetensors file; a file it cannot read is an InputError naming it."""
    try:
        return load_file(str(path))
    except FileNotFoundError:
        raise InputError("safetensors file not found", file=path, field=field) from None
    except _DAMAGED as err:
        raise InputError(_unreadable(path, err) + hint, file=path, field=field) from None


def read_tensor(handle, name: str, *, file: str | Path) -> torch.Tensor:
    """One tensor from an open file; its data cut short is an InputError naming the file."""
    try:
        return handle.get_tensor(name)
    except _DAMAGED as err:
        raise InputError(f"tensor {name!r} cannot be read ({_reason(err)})", file=file) from None


def require_finite(tensors: Mapping[str, torch.Tensor], *, file: str | Path, field: str | None = None) -> None:
    """Weights with NaN or infinity would poison every output silently: refuse them by name."""
    bad = [name for name, tensor in tensors.items() if tensor.is_floating_point() and not torch.isfinite(tensor).all()]
    if bad:
        listed = ", ".join(sorted(bad)[:5]) + (" ..." if len(bad) > 5 else "")
        raise InputError(f"{len(bad)} tensor(s) hold NaN or infinite values: {listed}", file=file, field=field)


def _unreadable(path: str | Path, err: BaseException) -> str:
    try:
        with open(path, "rb") as handle:
            start = handle.read(2)
    except OSError:
        start = b""
    if start[:2] == b"PK" or start[:1] == b"\x80":  # a torch zip archive or a raw pickle
        return "a pickled torch file, not safetensors: pickles are refused (save it with safetensors)"
    return f"not a readable safetensors file ({_reason(err)})"


def _reason(err: BaseException) -> str:
    return (str(err).strip().splitlines() or [type(err).__name__])[0][:200]


def listed(names: list[str], limit: int = 8) -> str:
    """The first ``limit`` names, and how many there are in all when that is more."""
    return ", ".join(names[:limit]) + (f" ... ({len(names)} in all)" if len(names) > limit else "")


def misfit(
    expected: Mapping[str, tuple[int, ...]], given: Mapping[str, tuple[int, ...]], *, complete: bool = True
) -> str | None:
    """Why tensors of these shapes (name -> shape) do not fit a model whose tensors are
    ``expected``: "missing: ...; unexpected: ...; wrong shape: ..." (``complete``: every expected
    tensor must be given), or None where they fit. Every place weights enter a model asks this."""
    missing = sorted(set(expected) - set(given)) if complete else []
    unexpected = sorted(set(given) - set(expected))
    wrong = [
        f"{name} {tuple(given[name])} != {tuple(expected[name])}"
        for name in sorted(set(given) & set(expected))
        if tuple(given[name]) != tuple(expected[name])
    ]
    parts = [
        f"{label}: {listed(items)}"
        for label, items in (("missing", missing), ("unexpected", unexpected), ("wrong shape", wrong))
        if items
    ]
    return "; ".join(parts) or None
