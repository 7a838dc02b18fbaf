"""Atomic outputs: a stage either leaves a complete output or none at all."""

from __future__ import annotations

import contextlib
import errno
import json
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from tracklmm.errors import InputError


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary sibling of ``path`` (file or directory); rename it into place on success.

    The temporary lives in the same directory so the final ``os.replace`` is a rename on one file
    system. On any exception the temporary is removed and ``path`` is left as it was. Nothing at
    ``path`` is ever deleted: a file is replaced by the rename, a directory in the way makes it
    fail. Stage outputs that replace a previous run's go through ``tracklmm.outputs``.
    """
    final = Path(path)
    final.parent.mkdir(parents=True, exist_ok=True)
    if final.is_symlink() or (final.is_dir() and any(final.iterdir())):
        raise FileExistsError(errno.EEXIST, "something is in the way (atomic_path never deletes it)", str(final))
    tmp = Path(tempfile.mkdtemp(prefix=f".{final.name}.", suffix=".tmp", dir=final.parent))
    staged = tmp / final.name
    try:
        yield staged
        if not staged.exists():
            raise RuntimeError(f"atomic_path: nothing was written to {staged}")
        os.replace(staged, final)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def write_json(path: str | Path, obj: Any, *, indent: int | None = None) -> None:
    """Write JSON atomically; ``allow_nan=False`` because NaN is not JSON and breaks readers."""
    with atomic_path(path) as staged:
        with open(staged, "w", encoding="utf-8") as handle:
            json.dump(obj, handle, indent=indent, allow_nan=False)
            handle.write("\n")


# The largest JSON a stage reads (nuScenes trainval's sample_data.json is ~1 GB): beyond it, a
# file is refused by its size before any parsing (memory grows ~10x the text while parsing).
MAX_JSON_BYTES = 4 << 30


def read_json(path: str | Path, *, what: str = "JSON file", max_bytes: int = MAX_JSON_BYTES) -> Any:
    """Read JSON, turning a missing, oversized or malformed file into one clear InputError."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{what} not found", file=path)
    size = path.stat().st_size
    if size > max_bytes:
        raise InputError(f"{size:,} bytes, more than a {what} can be ({max_bytes:,})", file=path)
    try:
        with open(path, encoding="utf-8") as handle:
            return json.load(handle, object_pairs_hook=_unique_keys)
    except json.JSONDecodeError as err:
        raise InputError(f"not valid JSON (line {err.lineno}, column {err.colno}: {err.msg})", file=path) from None
    except UnicodeDecodeError:
        raise InputError("not UTF-8 text", file=path) from None
    except RecursionError:
        raise InputError("nested too deeply to be a data file", file=path) from None
    except _DuplicateKey as err:
        raise InputError(
            "the same key twice in one object (JSON readers would keep only the last)", file=path, field=str(err)
        ) from None


class _DuplicateKey(ValueError):
    pass


def _unique_keys(pairs: list[tuple[str, Any]]) -> dict:
    out: dict = {}
    for key, value in pairs:
        if key in out:
            raise _DuplicateKey(key)
        out[key] = value
    return out
