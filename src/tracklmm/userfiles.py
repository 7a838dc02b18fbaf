"""The user's files as DVC sees them: each file or folder the real route reads is the dep of an
``input@<name>`` stage of its own (``inputs.files``, a foreach in dvc.yaml), which records its
content; the stage that reads the file depends on the folder of its records. So a file edited in
place reruns its record and, through the record, the stage that reads it. (DVC takes no variable
list of paths as one stage's deps; a stage per file, over a list the params hold, it does.)"""

from __future__ import annotations

import hashlib
from pathlib import Path

from tracklmm.config import UserInputs
from tracklmm.errors import InputError
from tracklmm.io import write_json
from tracklmm.layout import stage_name
from tracklmm.outputs import Output, StageOutputs

CHUNK = 1 << 20


def content_record(path: Path) -> dict:
    """What the file or folder holds: its kind, file count, bytes, and one sha256 over each
    file's path (relative to it) and content, in path order."""
    files = [path] if path.is_file() else sorted(p for p in path.rglob("*") if p.is_file())
    digest, total = hashlib.sha256(), 0
    for file in files:
        digest.update(str(file.relative_to(path) if file != path else file.name).encode() + b"\0")
        with open(file, "rb") as handle:
            while chunk := handle.read(CHUNK):
                digest.update(chunk)
                total += len(chunk)
        digest.update(b"\0")
    return {
        "path": str(path),
        "kind": "file" if path.is_file() else "directory",
        "files": len(files),
        "bytes": total,
        "sha256": digest.hexdigest(),
    }


def run_input(inputs: UserInputs, name: str) -> dict:
    """Write the record of the user file ``inputs.files[name]`` (``<records_dir>/<reader>/<name>.json``)."""
    if name not in inputs.files:
        raise InputError(f"no such entry (it lists {sorted(inputs.files) or 'none'})", field=f"inputs.files.{name}")
    entry = inputs.files[name]
    path = Path(entry.path)
    if not path.exists():
        raise InputError("does not exist", file=path, field=f"inputs.files.{name}.path")
    record = content_record(path)
    output = Output(f"inputs.files.{name}", Path(inputs.records_dir) / entry.reader / f"{name}.json")
    with StageOutputs(stage_name("input", name), {"record": output}) as outputs:
        write_json(outputs["record"], record, indent=1)
    return record
