"""dvc.yaml cannot drift from the code (issue 21): every module a stage's script imports, directly
or through other modules (imports inside functions included), is among the stage's deps, and
every path that params.yaml also names is written once, as ``${key}``; every params key a stage
reads while it runs (on the micro world) is among the stage's ``params``."""

from __future__ import annotations

import re
from pathlib import Path

import yaml
from conftest import REPO
from imports import import_statements
from params_reads import READS

SOURCE = REPO / "src"


def module_file(module: str) -> Path | None:
    base = SOURCE.joinpath(*module.split("."))
    for candidate in (base.with_suffix(".py"), base / "__init__.py"):
        if candidate.is_file():
            return candidate
    return None


def imported_modules(path: Path) -> set[str]:
    """The tracklmm modules one file imports (``from a import b`` counts a.b when b is a module)."""
    found = set()
    for _, module, names in import_statements(path):
        found |= {module, *(f"{module}.{name}" for name in names)}
    return {name for name in found if name.split(".")[0] == "tracklmm" and module_file(name)}


def closure(script: Path) -> set[Path]:
    """Every tracklmm source file the script can run, with the packages' __init__ files on the way."""
    files, todo = set(), list(imported_modules(script))
    while todo:
        module = todo.pop()
        parts = module.split(".")
        for depth in range(1, len(parts) + 1):  # importing a.b.c runs a/__init__ and a/b/__init__ too
            path = module_file(".".join(parts[:depth]))
            if path is not None and path not in files:
                files.add(path)
                todo.extend(imported_modules(path))
    return files


def stages() -> dict[str, dict]:
    return yaml.safe_load((REPO / "dvc.yaml").read_text())["stages"]


def script_of(stage: dict) -> Path:
    return REPO / re.search(r"python (\S+\.py)", stage["cmd"]).group(1)


def covered(path: Path, deps: list[str]) -> bool:
    relative = path.relative_to(REPO)
    return any(relative == Path(dep) or Path(dep) in relative.parents for dep in deps)


def test_closure_follows_imports_inside_functions():
    files = {p.relative_to(SOURCE).as_posix() for p in closure(REPO / "stages" / "evaluation.py")}
    assert (
        "tracklmm/evaluation/run.py" in files and "tracklmm/runs/registry.py" in files
    )  # the latter imported in a function
    assert "tracklmm/__init__.py" in files and "tracklmm/annotation/generate.py" not in files


def test_every_stage_depends_on_every_module_it_runs():
    missing = {}
    for name, stage in stages().items():
        script = script_of(stage)
        deps = [dep for dep in stage["deps"] if "${" not in dep]
        assert covered(script, deps), f"{name}: its script {script.relative_to(REPO)} is not a dep"
        lost = sorted(str(p.relative_to(REPO)) for p in closure(script) if not covered(p, deps))
        if lost:
            missing[name] = lost
    assert not missing, "dvc.yaml deps miss modules the stage runs: " + yaml.safe_dump(missing)


def _string_params(node, prefix="") -> dict[str, str]:
    out = {}
    for key, value in node.items():
        if isinstance(value, dict):
            out |= _string_params(value, f"{prefix}{key}.")
        elif isinstance(value, str):
            out[f"{prefix}{key}"] = value
    return out


def test_paths_named_in_params_are_templated_in_dvc_yaml():
    """A path in both files would drift: dvc.yaml writes it as ${key}, so params.yaml is its only home."""
    params = _string_params(yaml.safe_load((REPO / "params.yaml").read_text()))
    by_value = {}
    for key, value in params.items():
        by_value.setdefault(value.rstrip("/"), key)
    written_twice = []
    for name, stage in stages().items():
        for section in ("deps", "outs", "metrics", "plots"):
            for entry in stage.get(section, []):
                path = next(iter(entry)) if isinstance(entry, dict) else entry
                if path.rstrip("/") in by_value:
                    written_twice.append(f"{name}.{section}: {path} (params: {by_value[path.rstrip('/')]})")
    assert not written_twice, "\n".join(written_twice)


# Read to check a request, not to make an output: fine-tuning checks that its variant is listed.
CHECKS_ONLY = {"finetuning": {"training.finetuning.variants"}}
# Content-addressed caches and Ray's scratch space: where they are changes no output.
CACHES = {"training.feature_cache", "training.runs_dir"}


def stage_paths(stage: dict, params: dict) -> list[Path]:
    """The stage's deps and outputs with ``${key}`` resolved from params.yaml."""

    known = _string_params(params)  # a matrix's ${item.*} stays as written

    def resolve(text: str) -> str:
        return re.sub(r"\$\{([^}]+)\}", lambda m: known.get(m.group(1), m.group(0)), text)

    entries = [e for section in ("deps", "outs", "metrics", "plots") for e in stage.get(section, [])]
    return [Path(resolve(next(iter(e)) if isinstance(e, dict) else e)) for e in entries]


def test_every_stage_declares_the_params_it_reads(micro_trained):
    """The keys each stage read while the fixtures ran it (tests/params_reads.py) against dvc.yaml:
    a key is covered by its own or a parent section's entry in the stage's ``params``, or, for a
    path, by a dep or output that holds it."""
    params = yaml.safe_load((REPO / "params.yaml").read_text())
    paths = _string_params(params)
    assert {"prepare", "annotation", "drivelm", "tracking", "base", "pretraining", "finetuning"} <= READS.keys()
    declared_stages, missing = stages(), []
    for name, keys in sorted(READS.items()):
        stage = declared_stages[name]
        declared, held = stage["params"], stage_paths(stage, params)
        for key in sorted(keys - CHECKS_ONLY.get(name, set()) - CACHES):
            if any(key == p or key.startswith(f"{p}.") for p in declared):
                continue
            if key in paths and any(Path(paths[key]) == d or d in Path(paths[key]).parents for d in held):
                continue
            missing.append(f"{name}: {key}")
    assert all(READS.values()) and not missing, "\n".join(missing)
