"""The data stages' bytes on a small synthetic world, as tests/data/data_manifest.json holds them.

`python tools/data_manifest.py` runs prepare, annotation, drivelm and tracking on the manifest's
world (the embedded default's params otherwise) in a temporary folder and writes the sha256 of
every file they write; `--check` compares instead and names each file that differs. The
whole-pipeline test (tests/test_dvc.py) holds its clone's outputs to the manifest, so a machine
whose CPU takes other code paths (BLAS kernels, SIMD, libm variants) fails it by file name.
Rewrite the manifest only for a change meant to alter the outputs, and say so in the commit."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import yaml

from tracklmm.outputs import sha256

REPO = Path(__file__).resolve().parents[1]
MANIFEST = REPO / "tests" / "data" / "data_manifest.json"
DATA_STAGES = ("prepare", "annotation", "drivelm", "tracking")


def data_outs(params: dict) -> list[str]:
    """What the data stages write (dvc.yaml's outs and metrics of prepare ... tracking)."""
    return [
        params["prepare"]["out_dir"],
        params["annotation"]["out"],
        params["annotation"]["stats"],
        params["drivelm"]["out_dir"],
        params["drivelm"]["stats"],
        params["tracking"]["out_dir"],
        params["tracking"]["metrics"],
    ]


def file_digests(root: Path, outs: list[str]) -> dict[str, str]:
    """sha256 of every file at or under each out, by its path relative to ``root``."""
    digests = {}
    for out in outs:
        path = root / out
        files = sorted(p for p in path.rglob("*") if p.is_file()) if path.is_dir() else [path]
        for file in files:
            if file.is_file():
                digests[file.relative_to(root).as_posix()] = sha256(file)
    return dict(sorted(digests.items()))


def differences(expected: dict[str, str], found: dict[str, str]) -> list[str]:
    """One line per file that differs, is missing or is not in the manifest."""
    lines = [f"differs: {name}" for name in expected if name in found and found[name] != expected[name]]
    lines += [f"missing: {name}" for name in expected if name not in found]
    lines += [f"not in the manifest: {name}" for name in found if name not in expected]
    return lines


def run_stages(root: Path, params: dict, stages: list[list[str]], env: dict[str, str] | None = None) -> None:
    """Each stage script (name, then its arguments) with ``params`` as ``root``/params.yaml, in
    ``root``, one after another; a failing one ends the run with its stderr."""
    (root / "params.yaml").write_text(yaml.safe_dump(params))
    for stage, *args in stages:
        done = subprocess.run(
            [sys.executable, str(REPO / "stages" / f"{stage}.py"), "--params", "params.yaml", *args],
            cwd=root,
            env=env,
            capture_output=True,
            text=True,
        )
        if done.returncode != 0:
            raise SystemExit(f"{stage} failed:\n{done.stderr[-3000:]}")


def run_data_stages(world: dict) -> dict[str, str]:
    """The data stages on ``world`` in a temporary folder (MLflow off: it writes no data output)."""
    params = yaml.safe_load((REPO / "params.yaml").read_text())
    params["prepare"]["synthetic"].update(world)
    params["mlflow"]["enabled"] = False
    with tempfile.TemporaryDirectory(prefix="tracklmm-manifest-") as tmp:
        run_stages(Path(tmp), params, [[stage] for stage in DATA_STAGES])
        return file_digests(Path(tmp), data_outs(params))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="compare with the manifest, write nothing")
    args = parser.parse_args()
    manifest = json.loads(MANIFEST.read_text())
    found = run_data_stages(manifest["world"])
    if args.check:
        lines = differences(manifest["files"], found)
        print("\n".join(lines) or f"all {len(found)} files as in {MANIFEST.relative_to(REPO)}")
        return 1 if lines else 0
    manifest["files"] = found
    MANIFEST.write_text(json.dumps(manifest, indent=1) + "\n")
    print(f"{len(found)} files -> {MANIFEST.relative_to(REPO)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
