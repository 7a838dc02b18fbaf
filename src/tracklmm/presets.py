"""Params presets: a file of only the values that differ from the default, applied onto params.yaml.

``python -m tracklmm.presets params/real-nuscenes.yaml`` sets each of the preset's values in
params.yaml (its comments and order kept), after checking that the result is valid params, and
``inputs.files`` from the paths it names (``--inputs`` alone rewrites only that list);
``git checkout params.yaml`` returns to the default. A preset's sections merge key by key; a value
that is not a params section (a list, ``model_overrides``' free-form map) replaces the default's
whole, so a preset can also empty one.
"""

from __future__ import annotations

import argparse
import io
import sys
from pathlib import Path

from pydantic import BaseModel
from ruamel.yaml import YAML  # DVC's own YAML library: keeps the comments and layout PyYAML drops
from ruamel.yaml.comments import CommentedMap, CommentedSeq

from tracklmm import env
from tracklmm.cli import guarded
from tracklmm.config import Params, Section, parse_params, read_yaml
from tracklmm.errors import InputError
from tracklmm.io import atomic_path
from tracklmm.layout import user_files


def _section_of(model: type[BaseModel], key: str) -> type[Section] | None:
    """The params section the field ``key`` holds, or None for a value (a map replaced whole)."""
    kind = model.model_fields[key].annotation
    return kind if isinstance(kind, type) and issubclass(kind, Section) else None


def preset_values(preset: dict, *, source: str, model: type[BaseModel] = Params, prefix: str = "") -> dict:
    """The preset as ``{dotted key: value}``, each key a field of the params (else the error names it)."""
    if not isinstance(preset, dict):
        raise InputError(f"a {type(preset).__name__}, not a mapping of params keys", file=source, field=prefix or None)
    values = {}
    for key, value in preset.items():
        dotted = f"{prefix}{key}"
        if key not in model.model_fields:
            raise InputError("not a params key", file=source, field=dotted)
        inner = _section_of(model, key)
        if inner is not None:
            values |= preset_values(value, source=source, model=inner, prefix=f"{dotted}.")
        else:
            values[dotted] = value
    return values


def apply_preset(params: dict, preset: dict, *, source: str) -> dict:
    """A copy of the params mapping with the preset's values set."""
    applied = _plain(params)
    for dotted, value in preset_values(preset, source=source).items():
        *sections, last = dotted.split(".")
        node = applied
        for key in sections:
            node = node[key]
        node[last] = _plain(value)
    return applied


def applied(preset_path: str | Path, params_path: str | Path) -> dict:
    """The params file with the preset applied and ``inputs.files`` made from its paths, as a
    plain mapping (neither file is changed)."""
    merged = apply_preset(read_yaml(params_path), read_yaml(preset_path), source=str(preset_path))
    merged["inputs"]["files"] = user_files(parse_params(merged, source=str(preset_path)))
    return merged


def _plain(value):
    if isinstance(value, dict):
        return {key: _plain(item) for key, item in value.items()}
    if isinstance(value, list):
        return [_plain(item) for item in value]
    return value


def apply_to_file(params_path: Path, preset_path: Path | None) -> list[str]:
    """Set the preset's values (none without one) in the params file in place, and
    ``inputs.files`` from the paths the result names, keeping its comments; nothing is written
    unless the result validates. Returns the keys whose value changed."""
    preset = {} if preset_path is None else read_yaml(preset_path)
    source = str(preset_path or params_path)
    values = preset_values(preset, source=source)
    merged = apply_preset(read_yaml(params_path), preset, source=source)
    # a preset for another schema fails here
    params = parse_params(merged, source=f"{params_path} with {preset_path}" if preset_path else str(params_path))
    values["inputs.files"] = user_files(params)

    def flow(value, *, block: bool = False):
        """Lists and maps of values on one line; a map of maps (inputs.files) one key a line."""
        if isinstance(value, list):
            seq = CommentedSeq(flow(item) for item in value)
            seq.fa.set_flow_style()
            return seq
        if isinstance(value, dict):
            block = block or any(isinstance(item, dict) for item in value.values())
            mapping = CommentedMap((key, flow(item, block=block)) for key, item in value.items())
            if not block:
                mapping.fa.set_flow_style()
            return mapping
        return value

    yaml = YAML()  # round-trip
    yaml.width = 120
    yaml.preserve_quotes = True
    yaml.representer.add_representer(  # null as params.yaml writes it, not an empty value
        type(None), lambda representer, _: representer.represent_scalar("tag:yaml.org,2002:null", "null")
    )
    document = yaml.load(params_path.read_text(encoding="utf-8"))
    changed = []
    for dotted, value in values.items():
        *sections, last = dotted.split(".")
        node = document
        for key in sections:
            node = node[key]
        if node[last] != value:
            node[last] = flow(value)
            changed.append(dotted)
    text = io.StringIO()
    yaml.dump(document, text)
    with atomic_path(params_path) as staged:
        staged.write_text(text.getvalue(), encoding="utf-8")
    return changed


def main(argv: list[str] | None = None) -> int:
    env.configure()
    parser = argparse.ArgumentParser(prog="python -m tracklmm.presets", description=__doc__.splitlines()[0])
    parser.add_argument("preset", nargs="?", help="a preset file, e.g. params/real-nuscenes.yaml")
    parser.add_argument("--params", default="params.yaml", help="the params file to set them in (default params.yaml)")
    parser.add_argument(
        "--inputs", action="store_true", help="no preset: only rewrite inputs.files from the paths the params name"
    )
    args = parser.parse_args(argv)
    if (args.preset is None) != args.inputs:
        parser.error("give a preset file, or --inputs alone")

    def body():
        changed = apply_to_file(Path(args.params), Path(args.preset) if args.preset else None)
        origin = args.preset or "its paths"
        print(f"{args.params}: {len(changed)} values set from {origin} (git checkout {args.params} undoes it)")
        for key in changed:
            print(f"  {key}")

    return guarded("presets", body)


if __name__ == "__main__":
    sys.exit(main())
